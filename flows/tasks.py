"""Prefect steps: load inputs by reference, call one ``ace_tasks`` function, store, return refs.

No algorithm lives here. Each step is declared with :func:`flows.caching.step`, which
makes it a cached Prefect task keyed by its inputs and code (see that module).
Logging steps take the MLflow run id as an input, so each run gets its points exactly once.
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict

from ace_tasks import datasets, plots, scoring, vae
from ace_tasks.planning import nearest_nodes
from ace_tasks.roadmap import LinkageTree, build_roadmap, points_of, similar_pair_stats
from configs.schema import DatasetConfig, EvalConfig, RoadmapConfig, SimConfig, VAEConfig
from flows import tracking
from flows.artifacts import ArtifactRef, ArtifactStore
from flows.caching import scratch_path, step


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


# --- eps-LSR: train the MM, encode, build and score the roadmaps, draw plans ----------


class TrainingSet(BaseModel):
    """A subsample of T_100, by reference: the pairs, the subsample indices and its name."""

    model_config = ConfigDict(frozen=True)

    pairs: ArtifactRef
    subsamples: ArtifactRef
    subset: str  # "T50"

    def load(self, store: ArtifactStore) -> datasets.PairDataset:
        idx = datasets.load_npz(store.open(self.subsamples))[self.subset]
        return datasets.load_pairs(store.open(self.pairs)).subset(idx)


class MMRefs(BaseModel):
    """A trained Mapping Module: weights, per-epoch history, how training ended."""

    model_config = ConfigDict(frozen=True)

    weights: ArtifactRef
    history: ArtifactRef
    epochs: int
    stop_reason: str
    seconds: float


class GridRefs(BaseModel):
    """Scores of the roadmap at every w, the three choices of w, and their picture."""

    model_config = ConfigDict(frozen=True)

    results: ArtifactRef
    plot: ArtifactRef


@step(version="1", code=["ace_tasks.vae"], ignore=["progress"])
def train_mm(train: TrainingSet, image_size: int, vae_cfg: VAEConfig, seed: int, progress: bool = True) -> MMRefs:
    """Train the VAE on a training set; resumes from its checkpoint after an interruption."""
    import time

    store = ArtifactStore()
    pairs = train.load(store)
    checkpoint = scratch_path("train_mm", train=train, image_size=image_size, vae=vae_cfg, seed=seed)
    started = time.time()
    result = vae.train_vae(vae.PairTensors.from_arrays(pairs.img1, pairs.img2, pairs.is_action), image_size,
                           vae_cfg, seed, checkpoint=checkpoint, progress=progress)
    weights = store.write("mm.pt", lambda p: vae.save_vae(result.model, p, image_size, vae_cfg))
    history = store.save_json("mm_history.json", result.history)
    checkpoint.unlink(missing_ok=True)
    return MMRefs(weights=weights, history=history, epochs=len(result.history), stop_reason=result.stop_reason,
                  seconds=round(time.time() - started, 2))


@step(version="1", code=["ace_tasks.vae"])
def encode_latents(train: TrainingSet, holdout: ArtifactRef, mm: MMRefs) -> ArtifactRef:
    """Encoder means (eval mode) of both images of every training pair and of the holdout."""
    store = ArtifactStore()
    pairs = train.load(store)
    model = vae.load_vae(store.open(mm.weights))
    hold = datasets.load_holdout(store.open(holdout))
    return store.save_npz("latents.npz", {
        "z1": vae.encode_images(model, pairs.img1),
        "z2": vae.encode_images(model, pairs.img2),
        "holdout": vae.encode_images(model, hold.images),
    })


@step(version="1", code=["ace_tasks.roadmap", "ace_tasks.scoring", "ace_tasks.planning"])
def evaluate_roadmaps(
    train: TrainingSet, holdout: ArtifactRef, latents: ArtifactRef, roadmap: RoadmapConfig, evaluation: EvalConfig
) -> GridRefs:
    """Build and score the eps-LSR at every w of the grid; choose w three ways."""
    store = ArtifactStore()
    pairs = train.load(store)
    hold = datasets.load_holdout(store.open(holdout))
    z = datasets.load_npz(store.open(latents))
    mu0, sigma0 = similar_pair_stats(z["z1"], z["z2"], pairs.is_action)
    eval_pairs = scoring.sample_eval_pairs(len(hold), evaluation.n_test_pairs, evaluation.n_val_pairs,
                                           evaluation.seed)
    states = scoring.point_states(pairs.state1, pairs.state2)
    res = scoring.evaluate_w_grid(
        points_of(z["z1"], z["z2"]), states, pairs.is_action, pairs.action, mu0, sigma0, roadmap.w_grid.values,
        z["holdout"], hold.states, eval_pairs, evaluation.max_paths, roadmap.max_components, roadmap.directed,
    )
    res.update(mu0=mu0, sigma0=sigma0)
    return GridRefs(results=store.save_json("w_grid.json", res),
                    plot=store.save_bytes("w_grid.png", plots.w_grid_png(res["rows"], res["choices"])))


@step(version="1", code=["ace_tasks.roadmap", "ace_tasks.planning", "ace_tasks.scoring", "ace_tasks.plots",
                         "ace_tasks.vae"])
def draw_plans(
    train: TrainingSet, holdout: ArtifactRef, latents: ArtifactRef, mm: MMRefs, grid: GridRefs,
    roadmap: RoadmapConfig, evaluation: EvalConfig,
) -> ArtifactRef:
    """A picture of a few test plans on the roadmap at the headline (label-free) w."""
    store = ArtifactStore()
    pairs = train.load(store)
    hold = datasets.load_holdout(store.open(holdout))
    z = datasets.load_npz(store.open(latents))
    res = store.load_json(grid.results)
    w = res["choices"]["label_free"]
    cases = []
    if w is not None:
        eps = res["mu0"] + w * res["sigma0"]
        pts = points_of(z["z1"], z["z2"])
        rm = build_roadmap(pts, LinkageTree(pts).cut(eps), pairs.is_action, pairs.action, eps, roadmap.directed)
        states = scoring.point_states(pairs.state1, pairs.state2)
        node_state, _ = scoring.node_states(rm.labels, states, rm.n_components)
        model = vae.load_vae(store.open(mm.weights))
        ep = scoring.sample_eval_pairs(len(hold), evaluation.n_test_pairs, 0, evaluation.seed)
        s_idx, g_idx = ep.test_start[: evaluation.n_plan_images], ep.test_goal[: evaluation.n_plan_images]
        _, kept = scoring.score_cases(rm, node_state, nearest_nodes(rm, z["holdout"][s_idx]),
                                      nearest_nodes(rm, z["holdout"][g_idx]), hold.states[s_idx],
                                      hold.states[g_idx], evaluation.max_paths, keep_cases=len(s_idx))
        for s, g, case in zip(s_idx, g_idx, kept):
            path = case["paths"][0] if case["paths"] else []
            cases.append({"start": hold.images[s], "goal": hold.images[g],
                          "nodes": list(vae.decode_latents(model, rm.centroids[path])) if path else [],
                          "actions": case["actions"][0] if path else [],
                          "correct": case["correct"][0] if path else None})
    return store.save_bytes("plans.png", plots.plans_png(cases))


HEADLINE = ("pct_any", "pct_all", "pct_trans", "pct_trans_strict", "plans_per_case", "plans_per_case_std",
            "no_path_cases", "truncated_cases")


def headline_metrics(res: dict) -> dict[str, float]:
    """``eval/*`` at the label-free w (headline), ``eval_val/*`` and ``eval_testbest/*`` beside it."""
    rows = {r["w"]: r for r in res["rows"] if "skipped" not in r}
    out: dict[str, float] = {}
    for prefix, choice in (("eval", "label_free"), ("eval_val", "validation"), ("eval_testbest", "test_best")):
        w = res["choices"][choice]
        if w is None:
            continue
        row = rows[w]
        out[f"{prefix}/w"] = w
        out[f"{prefix}/epsilon"] = row["epsilon"]
        for k in HEADLINE:
            out[f"{prefix}/{k}"] = row[f"test_{k}"]
        for k in ("n_nodes", "n_edges", "node_purity", "states_covered", "true_transitions_covered",
                  "collapsed_pairs", "n_graph_components"):
            out[f"{prefix}/lsr_{k}"] = row[k]
    return out


@step(version="1")
def log_eps_lsr(run_id: str, mm: MMRefs, grid: GridRefs, plans: ArtifactRef) -> int:
    """Log the MM curves, the headline scores, the w-grid curves and the pictures to a run."""
    store = ArtifactStore()
    history = store.load_json(mm.history)
    for epoch, metrics in enumerate(history):
        tracking.log_metrics(run_id, {f"mm/{k}": v for k, v in metrics.items() if _finite(v)}, step=epoch)
    res = store.load_json(grid.results)
    headline = headline_metrics(res)
    headline.update({"mm/epochs": mm.epochs, "mm/train_seconds": mm.seconds, "lsr/mu0": res["mu0"],
                     "lsr/sigma0": res["sigma0"]})
    tracking.log_metrics(run_id, headline)
    for i, row in enumerate(r for r in res["rows"] if "skipped" not in r):
        tracking.log_metrics(run_id, {f"grid/{k}": v for k, v in row.items() if _finite(v)}, step=i)
    tracking.set_tags(run_id, {"mm.stop_reason": mm.stop_reason})
    tracking.log_artifact_as(run_id, store.open(grid.results), "w_grid.json", "lsr")
    tracking.log_artifact_as(run_id, store.open(grid.plot), "w_grid.png", "lsr")
    tracking.log_artifact_as(run_id, store.open(plans), "plans.png", "lsr")
    tracking.log_bytes(run_id, plots.training_curves_png(history), "mm_curves.png", "mm")
    return len(headline)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
