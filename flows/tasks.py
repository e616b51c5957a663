"""Prefect steps: load inputs by reference, call one ``ace_tasks`` function, store, return refs.

No algorithm lives here. Each step is declared with :func:`flows.caching.step`, which
makes it a cached Prefect task keyed by its inputs and code (see that module).
Logging steps take the MLflow run id as an input, so each run gets its points exactly once.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

from ace_tasks import datasets, plots
from configs.schema import DatasetConfig, SimConfig
from flows import tracking
from flows.artifacts import ArtifactRef, ArtifactStore
from flows.caching import step


class DatasetRefs(BaseModel):
    """The generated data: T_100, the holdout and the nested subsample indices."""

    model_config = ConfigDict(frozen=True)

    pairs: ArtifactRef
    holdout: ArtifactRef
    subsamples: ArtifactRef
    redone_drops: int


class CardRefs(BaseModel):
    """The dataset card as JSON and Markdown, and a picture of sample pairs."""

    model_config = ConfigDict(frozen=True)

    card: ArtifactRef
    markdown: ArtifactRef
    samples: ArtifactRef


@step(version="1", code=["sim", "ace_tasks.datasets"], ignore=["progress"])
def generate_dataset(sim: SimConfig, dataset: DatasetConfig, progress: bool = True) -> DatasetRefs:
    """Render T_100 and the holdout and draw the nested subsamples."""
    store = ArtifactStore()
    pairs, redone_pairs = datasets.generate_pairs(sim, dataset, progress=progress)
    holdout, redone_holdout = datasets.generate_holdout(sim, dataset, progress=progress)
    subsamples = datasets.draw_subsamples(dataset.n_pairs, dataset.ratios, dataset.subsample_seed)
    return DatasetRefs(
        pairs=store.save_npz("pairs.npz", pairs.arrays()),
        holdout=store.save_npz("holdout.npz", holdout.arrays()),
        subsamples=store.save_npz("subsamples.npz", subsamples),
        redone_drops=redone_pairs + redone_holdout,
    )


@step(version="1", code=["ace_tasks.datasets", "ace_tasks.plots"])
def describe_dataset(data: DatasetRefs) -> CardRefs:
    """The dataset card (counts per state and action, transition coverage) and sample pairs."""
    store = ArtifactStore()
    pairs = datasets.load_pairs(store.open(data.pairs))
    holdout = datasets.load_holdout(store.open(data.holdout))
    subsamples = datasets.load_npz(store.open(data.subsamples))
    card = datasets.describe_dataset(pairs, holdout, subsamples)
    card["redone_drops"] = data.redone_drops
    return CardRefs(
        card=store.save_json("dataset_card.json", card),
        markdown=store.save_text("dataset_card.md", datasets.card_markdown(card)),
        samples=store.save_bytes("sample_pairs.png", plots.pair_grid_png(pairs)),
    )


@step(version="1")
def log_dataset_card(run_id: str, card: CardRefs) -> int:
    """Log the card's headline numbers and files to an MLflow run; returns the metric count."""
    store = ArtifactStore()
    doc = store.load_json(card.card)
    metrics = {"dataset/redone_drops": doc["redone_drops"]}
    for name, c in doc["subsets"].items():
        metrics[f"dataset/{name}/n_pairs"] = c["n_pairs"]
        metrics[f"dataset/{name}/states_covered"] = c["states_covered"]
        metrics[f"dataset/{name}/transition_coverage"] = c["transition_coverage"]
    tracking.log_metrics(run_id, metrics)
    for ref in (card.card, card.markdown, card.samples):
        tracking.log_artifact_as(run_id, store.open(ref), ref.name, "dataset")
    return len(metrics)
