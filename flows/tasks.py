"""Prefect steps: load inputs by reference, call one ``ace_tasks`` function, store, return refs.

No algorithm lives here. Each step is declared with :func:`flows.caching.step`, which
makes it a cached Prefect task keyed by its inputs and code (see that module).
Logging steps take the MLflow run id as an input, so each run gets its points exactly once.
"""

from __future__ import annotations

import contextvars
import math
import sys
import time
from typing import Literal

import numpy as np

from ace_tasks import augment, datasets, explore, generation, lpm, plots, scoring, suggestion, vae, vae_training
from ace_tasks import grid as roadmap_grid
from ace_tasks.compute import torch_threads
from ace_tasks.connect import shortcut_finder
from ace_tasks.progress import Progress
from ace_tasks.roadmap import interleave, points_of, roadmap_arrays, similar_pair_stats
from configs.schema import (
    AugmentConfig,
    ComputeConfig,
    DatasetConfig,
    EvalConfig,
    ExploreConfig,
    LPMConfig,
    RoadmapConfig,
    SimConfig,
    SMConfig,
    TaskConfig,
    UpdateConfig,
    VAEConfig,
)
from flows import tracking
from flows.artifacts import ArtifactRef, ArtifactStore
from flows.caching import step
from flows.checkpoints import Checkpoint
from flows.ledger import current_cell
from flows.refs import (
    AugmentRefs,
    CardRefs,
    ConnectModels,
    DatasetRefs,
    ExploreRefs,
    GridRefs,
    LPMRefs,
    MMRefs,
    SMRefs,
    TrainingSet,
)
from sim.task import get_task


@step(version="1", ignore=["progress"])
def generate_dataset(sim: SimConfig, dataset: DatasetConfig, task: TaskConfig, progress: bool = True) -> DatasetRefs:
    """Render T_100 and the holdout of the task and draw the nested subsamples."""
    store = ArtifactStore()
    data = generation.build_dataset(sim, dataset, get_task(task, sim), progress=_progress(progress))
    return DatasetRefs(
        pairs=store.save_npz("pairs.npz", data.pairs.arrays()),
        holdout=store.save_npz("holdout.npz", data.holdout.arrays()),
        subsamples=store.save_npz("subsamples.npz", data.subsamples),
        redone_drops=data.redone_drops,
        task=task,
    )


@step(version="1")
def describe_dataset(data: DatasetRefs) -> CardRefs:
    """The dataset card (counts per state and action, transition coverage) and sample pairs."""
    store = ArtifactStore()
    pairs = datasets.load_pairs(store.open(data.pairs))
    holdout = datasets.load_holdout(store.open(data.holdout))
    subsamples = datasets.load_npz(store.open(data.subsamples))
    task = get_task(data.task, None)
    card = generation.describe_dataset(pairs, holdout, subsamples, task)
    card["redone_drops"] = data.redone_drops
    return CardRefs(
        card=store.save_json("dataset_card.json", card),
        markdown=store.save_text("dataset_card.md", generation.card_markdown(card, task)),
        samples=store.save_bytes("sample_pairs.png", plots.pair_grid_png(pairs, task)),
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


@step(version="1", ignore=["progress"])
def train_mm(train: TrainingSet, image_size: int, vae_cfg: VAEConfig, seed: int, compute: ComputeConfig,
             progress: bool = True) -> MMRefs:
    """Train the VAE on a training set; resumes from its checkpoint after an interruption."""
    store = ArtifactStore()
    pairs = train.load(store)
    checkpoint = Checkpoint("train_mm", train=train, image_size=image_size, vae=vae_cfg, seed=seed,
                              compute=compute)
    started = time.time()
    with torch_threads(compute.threads):
        result = vae_training.train_vae(_pair_tensors(pairs), image_size, vae_cfg, seed, checkpoint=checkpoint.path,
                                        on_checkpoint=checkpoint.saved, precision=_precision(compute),
                                        channels_last=compute.channels_last, progress=_progress(progress))
    return _save_mm(store, result, image_size, vae_cfg, checkpoint, started)


@step(version="1", ignore=["progress"])
def update_mm(train: TrainingSet, image_size: int, vae_cfg: VAEConfig, mm: MMRefs, update: UpdateConfig,
              seed: int, compute: ComputeConfig, progress: bool = True) -> MMRefs:
    """Update the MM on an augmented set by continuing its training for ``update.mm_epochs``
    epochs (Algorithm 4, ``ace.update.mm: continue``); resumes after an interruption."""
    store = ArtifactStore()
    pairs = train.load(store)
    init = vae_training.WarmStart(vae.load_vae(store.open(mm.weights)).state_dict(), epoch=mm.end_epoch, dm=mm.dm)
    end = mm.end_epoch + update.mm_epochs
    cfg = vae_cfg.model_copy(update={"min_epochs": end, "max_epochs": end})  # exactly mm_epochs more
    checkpoint = Checkpoint("update_mm", train=train, image_size=image_size, vae=vae_cfg, mm=mm,
                              update=update, seed=seed, compute=compute)
    started = time.time()
    with torch_threads(compute.threads):
        result = vae_training.train_vae(_pair_tensors(pairs), image_size, cfg, seed, checkpoint=checkpoint.path,
                                        on_checkpoint=checkpoint.saved, init=init, precision=_precision(compute),
                                        channels_last=compute.channels_last, progress=_progress(progress))
    return _save_mm(store, result, image_size, vae_cfg, checkpoint, started)


SHOW_BARS: contextvars.ContextVar[bool] = contextvars.ContextVar("show_bars", default=True)  # off: a live display


def _progress(progress: bool) -> Progress:
    """A step's bar: none without a terminal (no escape codes in piped logs) or under a sweep's live
    display (:func:`flows.sweep.live_display`), else named after its cell in a sweep."""
    if not progress or not sys.stderr.isatty() or not SHOW_BARS.get():
        return False
    return current_cell() or True


def _pair_tensors(pairs: datasets.PairDataset) -> vae_training.PairTensors:
    return vae_training.PairTensors.from_arrays(pairs.img1, pairs.img2, pairs.is_action)


def _precision(compute: ComputeConfig) -> str:
    if compute.precision == "auto":  # the key would not say which floats the step computes
        raise ValueError("compute.precision 'auto' reached a step unresolved; flows resolve it first "
                         "(flows.ace_flow.on_this_machine)")
    return compute.precision


def _save_mm(store: ArtifactStore, result: vae_training.TrainResult, image_size: int, vae_cfg: VAEConfig,
             checkpoint: Checkpoint, started: float) -> MMRefs:
    weights = store.write("mm.pt", lambda p: vae.save_vae(result.model, p, image_size, vae_cfg))
    history = store.save_json("mm_history.json", result.history)
    checkpoint.discard()
    return MMRefs(weights=weights, history=history, epochs=len(result.history), stop_reason=result.stop_reason,
                  seconds=round(time.time() - started, 2), end_epoch=result.end_epoch, dm=result.dm)


@step(version="1")
def encode_latents(train: TrainingSet, holdout: ArtifactRef, mm: MMRefs, compute: ComputeConfig) -> ArtifactRef:
    """Encoder means (eval mode) of both images of every training pair and of the holdout."""
    store = ArtifactStore()
    pairs = train.load(store)
    model = vae.load_vae(store.open(mm.weights))
    hold = datasets.load_holdout(store.open(holdout))
    with torch_threads(compute.threads):
        z = {"z1": vae.encode_images(model, pairs.img1), "z2": vae.encode_images(model, pairs.img2),
             "holdout": vae.encode_images(model, hold.images)}
    return store.save_npz("latents.npz", z)


def _connect_fn(store: ArtifactStore, connect: ConnectModels | None, reliability_factor: float):
    """Algorithm 2 as a function of a roadmap, from the stored models (None: no Connect)."""
    if connect is None:
        return None
    return shortcut_finder(vae.load_vae(store.open(connect.mm.weights)),
                           suggestion.load_sm(store.open(connect.sm.weights)),
                           lpm.load_lpm(store.open(connect.lpm.weights)), connect.compute.threads,
                           reliability_factor)


@step(version="1")
def evaluate_roadmaps(
    train: TrainingSet, holdout: ArtifactRef, latents: ArtifactRef, roadmap: RoadmapConfig, evaluation: EvalConfig,
    connect: ConnectModels | None = None, reliability_factor: float = 1.0,
) -> GridRefs:
    """Build and score the LSR at every w of the method's grid (with Connect's shortcuts if asked, their
    match radius ``reliability_factor`` x epsilon: ``ace.lpm.reliability_factor``); choose w."""
    store = ArtifactStore()
    connect_fn = _connect_fn(store, connect, reliability_factor)

    pairs = train.load(store)
    hold = datasets.load_holdout(store.open(holdout))
    z = datasets.load_npz(store.open(latents))
    mu0, sigma0 = similar_pair_stats(z["z1"], z["z2"], pairs.is_action)
    eval_pairs = scoring.sample_eval_pairs(len(hold), evaluation.n_test_pairs, evaluation.n_val_pairs,
                                           evaluation.seed)
    states = scoring.point_states(pairs.state1, pairs.state2)
    res = roadmap_grid.evaluate_grid(
        points_of(z["z1"], z["z2"]), states, pairs.is_action, pairs.action, mu0, sigma0, z["holdout"], hold.states,
        eval_pairs, roadmap, evaluation.max_paths, connect=connect_fn, keep_plans=evaluation.n_plan_images,
        keep_roadmap=True, task=get_task(train.task, None),
    )
    res.update(mu0=mu0, sigma0=sigma0)
    chosen = res.pop("roadmap", None)
    rm = store.save_npz("roadmap.npz", roadmap_arrays(chosen)) if chosen is not None else None
    return GridRefs(results=store.save_json("w_grid.json", res), roadmap=rm)


@step(version="1")
def draw_plans(holdout: ArtifactRef, mm: MMRefs, grid: GridRefs, compute: ComputeConfig) -> ArtifactRef:
    """The images of the grid's example test plans (at the headline, label-free w): start, goal and
    the path's nodes decoded by the MM (``start{i}``, ``goal{i}``, ``nodes{i}``); :func:`log_lsr`
    draws them, titled with the run's name."""
    store = ArtifactStore()
    hold = datasets.load_holdout(store.open(holdout))
    model = vae.load_vae(store.open(mm.weights))
    arrays: dict[str, np.ndarray] = {}
    for i, case in enumerate(store.load_json(grid.results)["plans"]):
        with torch_threads(compute.threads):
            nodes = vae.decode_latents(model, np.array(case["path"])) if case["path"] else None
        size = hold.images.shape[1:]
        arrays.update({f"start{i}": hold.images[case["start"]], f"goal{i}": hold.images[case["goal"]],
                       f"nodes{i}": np.asarray(nodes) if nodes is not None else np.zeros((0, *size), np.uint8)})
    return store.save_npz("plan_images.npz", arrays)


def _plan_cases(store: ArtifactStore, images: ArtifactRef, plans: list[dict]) -> list[dict]:
    """The example plans with their images, as :func:`ace_tasks.plots.plans_png` draws them."""
    arrays = datasets.load_npz(store.open(images))
    return [{"start": arrays[f"start{i}"], "goal": arrays[f"goal{i}"], "nodes": list(arrays[f"nodes{i}"]),
             "actions": [tuple(a) if a is not None else None for a in case["actions"]], "correct": case["correct"]}
            for i, case in enumerate(plans)]


# --- ACE: the models (SM, LPM), Augment, Explore (Connect runs inside evaluate_roadmaps) ---


@step(version="1")
def train_lpm(train: TrainingSet, latents: ArtifactRef, lpm_cfg: LPMConfig, seed: int) -> LPMRefs:
    """Fit the LPM on the training set's action pairs (encoder means of the given MM)."""
    store = ArtifactStore()
    pairs = train.load(store)
    z = datasets.load_npz(store.open(latents))
    act = pairs.is_action
    started = time.time()
    result = lpm.train_lpm(z["z1"][act], z["z2"][act], pairs.action_id[act], lpm_cfg, seed,
                             task=get_task(train.task, None))
    return LPMRefs(weights=store.write("lpm.pt", lambda p: lpm.save_lpm(result.model, p)),
                   final_l1=round(result.history[-1], 6), seconds=round(time.time() - started, 2))


@step(version="1", ignore=["progress"])
def train_sm(train: TrainingSet, sm_cfg: SMConfig, seed: int, compute: ComputeConfig, progress: bool = True) -> SMRefs:
    """Train the Siamese network on the action records, cluster with HDBSCAN, label the clusters."""
    store = ArtifactStore()
    pairs = train.load(store)
    started = time.time()
    with torch_threads(compute.threads):
        sm = suggestion.train_sm(pairs.img1, pairs.img2, pairs.is_action, pairs.action_id, sm_cfg, seed,
                                 precision=_precision(compute), channels_last=compute.channels_last,
                                 progress=_progress(progress),
                                 task=get_task(train.task, None))
    return SMRefs(weights=store.write("sm.pt", lambda p: suggestion.save_sm(sm, p)), stats=sm.stats(),
                  seconds=round(time.time() - started, 2))


@step(version="1")
def evaluate_sm(sm: SMRefs, holdout: ArtifactRef, compute: ComputeConfig, task: TaskConfig) -> dict[str, float]:
    """SM suggestions on the holdout images against the truly valid actions (scoring only)."""
    store = ArtifactStore()
    hold = datasets.load_holdout(store.open(holdout))
    model = suggestion.load_sm(store.open(sm.weights))
    with torch_threads(compute.threads):
        suggested = model.suggest(hold.images)
    return scoring.score_suggestions(suggested, hold.states, scoring.Truth.of(get_task(task, None)))


@step(version="1")
def augment_data(
    train: TrainingSet, latents: ArtifactRef, grid: GridRefs, mode: str, augment_cfg: AugmentConfig,
    lpm_cfg: LPMConfig, compute: ComputeConfig, sm: SMRefs | None = None, lpm_refs: LPMRefs | None = None,
) -> AugmentRefs:
    """New similar pairs: Algorithm 1 (``mode="ace"``) or A_b (``mode="baseline"``), at the unaugmented
    roadmap's label-free w (its distance scale, either method: :func:`ace_tasks.augment.augment_points`)."""
    store = ArtifactStore()
    pairs = train.load(store)
    z = datasets.load_npz(store.open(latents))
    res = store.load_json(grid.results)
    suggested = model = None
    if mode == "ace" and sm is not None and lpm_refs is not None:
        with torch_threads(compute.threads):
            suggested = suggestion.load_sm(store.open(sm.weights)).suggest(interleave(pairs.img1, pairs.img2))
        model = lpm.load_lpm(store.open(lpm_refs.weights))
    found, stats = augment.augment_points(mode, points_of(z["z1"], z["z2"]), res["mu0"], res["sigma0"],
                                          res["choices"]["label_free"], augment_cfg, lpm_cfg.reliability_factor,
                                          suggested, model)
    new = datasets.similar_pairs_from_points(pairs, found)
    stats.update(scoring.score_new_pairs(new.state1, new.state2))
    return AugmentRefs(pairs=store.save_npz("augmented_pairs.npz", new.arrays()), stats=stats)


@step(version="1", ignore=["progress"])
def explore_data(
    latents: ArtifactRef, mm: MMRefs, mode: Literal["ace", "baseline"], sim: SimConfig, task: TaskConfig,
    explore_cfg: ExploreConfig, seed: int, sm: SMRefs | None = None, lpm_refs: LPMRefs | None = None,
    progress: bool = True,
) -> ExploreRefs:
    """Explore n_e steps in the simulator (Algorithm 3 or E_b); the new action pairs join the data."""
    store = ArtifactStore()
    z = datasets.load_npz(store.open(latents))
    result = explore.explore(
        mode, vae.load_vae(store.open(mm.weights)),
        suggestion.load_sm(store.open(sm.weights)) if sm is not None else None,
        lpm.load_lpm(store.open(lpm_refs.weights)) if lpm_refs is not None else None,
        points_of(z["z1"], z["z2"]), sim, explore_cfg, seed, progress=_progress(progress), task=get_task(task, sim),
    )
    return ExploreRefs(pairs=store.save_npz("explored_pairs.npz", result.pairs.arrays()), stats=result.stats())


@step(version="1")
def log_components(run_id: str, metrics: dict[str, float], grid: GridRefs, augmented: AugmentRefs | None = None,
                   explored: ExploreRefs | None = None) -> int:
    """Log the ACE component scores (augment/*, explore/*, sm/*, lpm/*) to a run, and pictures of
    what the components did: new similar pairs, the roadmap with Connect's shortcuts, explored moves."""
    store = ArtifactStore()
    tracking.log_metrics(run_id, {k: v for k, v in metrics.items() if _finite(v)})
    name = tracking.client().get_run(run_id).info.run_name
    if augmented is not None:
        new = datasets.load_pairs(store.open(augmented.pairs))
        k = min(8, len(new))
        captions = ["same state" if a == b else "different states" for a, b in zip(new.state1[:k], new.state2[:k])]
        tracking.log_bytes(run_id, plots.pairs_png(new.img1[:k], new.img2[:k], captions,
                                                   f"Augment: new similar pairs ({len(new)} found): {name}"),
                           "augment_pairs.png", "ace")
    res = store.load_json(grid.results)
    if res.get("projection", {}).get("shortcuts"):
        pic = res["projection"]
        tracking.log_bytes(run_id, plots.roadmap_projection_png(
            pic["xy"], pic["edges"], pic["shortcuts"],
            f"Connect: {len(pic['shortcuts'])} shortcut edges at the headline w: {name}"), "connect_roadmap.png", "ace")
    if explored is not None:
        moves = datasets.load_pairs(store.open(explored.pairs))
        k = min(8, len(moves))
        captions = [f"({a[0]},{a[1]})->({a[2]},{a[3]})" for a in moves.action[:k]]
        tracking.log_bytes(run_id, plots.pairs_png(moves.img1[:k], moves.img2[:k], captions,
                                                   f"Explore: executed moves, first {k} of {len(moves)}: {name}",
                                                   arrow="->"), "explore_moves.png", "ace")
    return len(metrics)


@step(version="1")
def log_lsr(run_id: str, mm: MMRefs, grid: GridRefs, plans: ArtifactRef, task: TaskConfig) -> int:
    """Log the MM curves, the headline scores, the w-grid curves and the pictures to a run."""
    store = ArtifactStore()
    history = store.load_json(mm.history)
    first = mm.end_epoch - mm.epochs  # 0, or where a continued MM's training went on from
    tracking.log_metric_history(run_id, [(epoch, {f"mm/{k}": v for k, v in metrics.items() if _finite(v)})
                                         for epoch, metrics in enumerate(history, start=first)])
    res = store.load_json(grid.results)
    headline = roadmap_grid.headline_metrics(res)
    headline.update({"mm/epochs": mm.epochs, "mm/train_seconds": mm.seconds, "lsr/mu0": res["mu0"],
                     "lsr/sigma0": res["sigma0"]})
    tracking.log_metrics(run_id, headline)
    tracking.log_metric_history(run_id, [(i, {f"grid/{k}": v for k, v in row.items() if _finite(v)})
                                         for i, row in enumerate(r for r in res["rows"] if "skipped" not in r)])
    tracking.set_tags(run_id, {"mm.stop_reason": mm.stop_reason})
    tracking.log_artifact_as(run_id, store.open(grid.results), "w_grid.json", "lsr")
    name = tracking.client().get_run(run_id).info.run_name  # the run's pictures say whose they are
    tracking.log_bytes(run_id, plots.w_grid_png(res["rows"], res["choices"], res.get("method", "epsilon"), name),
                       "w_grid.png", "lsr")
    tracking.log_bytes(run_id, plots.plans_png(_plan_cases(store, plans, res["plans"]), get_task(task, None), name),
                       "plans.png", "lsr")
    tracking.log_bytes(run_id, plots.training_curves_png(history, name, first), "mm_curves.png", "mm")
    return len(headline)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
