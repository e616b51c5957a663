"""The main flow: one configured run, its steps cached, its results in one MLflow run.

The body reads like the pipeline it runs: generate the data set and log its card, then
run the configured framework of Table I (:func:`framework`: the Integration Algorithm
with that framework's components). Every step is cached on its inputs and code, so a
second framework that shares the same data, MM config and seed reuses the trained MM.
"""

# No ``from __future__ import annotations`` here: Prefect builds the flow's parameter model
# from ace_run's signature (a deployment validates it), which needs real annotations.
import contextlib
import dataclasses
import logging
import os
from typing import Any

import yaml
from prefect import flow, get_run_logger
from prefect.context import FlowRunContext
from prefect.states import Completed

from ace_tasks import grid as roadmap_grid
from ace_tasks.compute import resolve_precision
from ace_tasks.datasets import subsample_name
from configs.schema import FRAMEWORKS, ExperimentConfig
from flows import execution, refs, tasks, tracking
from flows.artifacts import ArtifactRef, ArtifactStore
from flows.ledger import cell_scope
from flows.plan import active_plan
from sim.task import get_task
from storage import settings
from storage.slots import StepBusy, deferring


def on_this_machine(cfg: ExperimentConfig) -> ExperimentConfig:
    """The config with ``compute.precision: auto`` resolved for this machine (fp32 or bf16), and
    ``compute.channels_last`` off under bf16 (which always trains channels-last: one setting, one key).

    Every key (step cache keys, MLflow run and sweep keys) and every logged param is taken from
    the resolved config, so two machines that would compute different floats never share a
    cached result or a run. Idempotent.
    """
    precision = resolve_precision(cfg.compute.precision)
    channels_last = cfg.compute.channels_last and precision != "bf16"
    if (precision, channels_last) == (cfg.compute.precision, cfg.compute.channels_last):
        return cfg
    return cfg.model_copy(update={"compute": cfg.compute.model_copy(update={"precision": precision,
                                                                              "channels_last": channels_last})})


def run_name(cfg: ExperimentConfig) -> str:
    if cfg.framework == "dataset":
        return f"dataset__data{cfg.dataset.seed}"
    return f"{cfg.framework}__{subsample_name(cfg.ratio)}__seed{cfg.seed}"


def differs_from_profile(cfg: ExperimentConfig) -> list[str]:
    """``key=value`` for every setting where this config departs from its profile (its framework,
    ratio and seed aside): what a run's name says beyond its cell. Empty if the profile is unknown."""
    from configs.loader import ConfigError, load_config

    try:
        base = load_config(cfg.name)
    except ConfigError:
        return []
    cell = ("framework", "ratio", "seed", "name")
    ours = tracking.flatten(on_this_machine(cfg).model_dump(mode="json"))
    theirs = tracking.flatten(on_this_machine(base).model_dump(mode="json"))
    return [f"{k}={v}" for k, v in sorted(ours.items()) if k not in cell and not k.startswith("mlflow.")
            and theirs.get(k) != v]


def mlflow_run_name(cfg: ExperimentConfig) -> str:
    """The run's name in the MLflow UI: its cell, then what differs from its profile (at most three)."""
    diff = differs_from_profile(cfg)
    if not diff:
        return run_name(cfg)
    return f"{run_name(cfg)} [{', '.join(diff[:3])}{', ...' if len(diff) > 3 else ''}]"


def cell_tags(cfg: ExperimentConfig) -> dict[str, str]:
    tags = {"profile": cfg.name, "framework": cfg.framework}
    if cfg.framework != "dataset":
        tags.update(ratio=str(cfg.ratio), subset=subsample_name(cfg.ratio), seed=str(cfg.seed))
    return tags


def _identity(cfg: ExperimentConfig) -> dict[str, Any]:
    return {k: v for k, v in on_this_machine(cfg).model_dump(mode="json").items() if k not in ("mlflow", "name")}


def run_key(cfg: ExperimentConfig, parent_run_id: str | None = None) -> str:
    """The MLflow key tag of this config's run (standalone, or as a cell of a sweep's parent run)."""
    identity = _identity(cfg)
    return tracking.run_key("run", {"config": identity, "parent": parent_run_id} if parent_run_id else identity)


def open_run(cfg: ExperimentConfig, parent_run_id: str | None = None, sweep: str | None = None) -> str:
    """Get or create this config's MLflow run (in the flow's main thread).

    Standalone runs are keyed by the config; a sweep's cell also by its parent run, so each
    sweep has its own child runs (grouped under it in the UI, tagged ``ace.sweep``) while
    sharing the computation.
    """
    resolved = on_this_machine(cfg).model_dump(mode="json")
    identity = _identity(cfg)
    exp_id = tracking.experiment_id(cfg.mlflow.experiment)
    tags = {**cell_tags(cfg), **tracking.code_version_tags()}
    if parent_run_id:
        tags["mlflow.parentRunId"] = parent_run_id
    if sweep:
        tags["ace.sweep"] = sweep
    run_id, created = tracking.get_or_create_run(
        exp_id,
        run_key(cfg, parent_run_id),
        mlflow_run_name(cfg),
        tags=tags,
        params=tracking.flatten(identity),
    )
    if created:
        tracking.client().log_text(run_id, yaml.safe_dump(resolved, sort_keys=False), "config.yaml")
    else:
        tracking.set_tags(run_id, tracking.code_version_tags())  # the code that ran last
    return run_id


DEFERRED = "Deferred"  # the state name of a cell that ended at a busy step (ace_run's ``defer``)
DEFERRED_PREFIX = "waits for the step lock "  # its message, then the lock's name


class RuntimeMismatch(RuntimeError):
    """A worker's Python, torch or project code differs from the sweep's client's."""


def runtime() -> dict[str, str]:
    """What must be the same on a sweep's client and the workers running its cells: the Python
    minor version, torch's version and the project's code (:func:`flows.keys.project_fingerprint`)."""
    import platform

    from flows.keys import project_fingerprint

    return {"python": ".".join(platform.python_version_tuple()[:2]),
            "torch": tracking.package_versions()["torch"], "code": project_fingerprint()}


def refuse_other_runtime(client: dict[str, str]) -> None:
    """Raise :class:`RuntimeMismatch`, naming each difference, unless this process runs what ``client`` does."""
    mine = runtime()
    diffs = [f"{k} {mine.get(k)} here, {v} on the client" for k, v in sorted(client.items()) if mine.get(k) != v]
    if diffs:
        raise RuntimeMismatch(f"worker {tracking.HOST} refuses the cell: {'; '.join(diffs)} (install the client's "
                              "versions and code here, or run the cell on another worker)")


@flow(name="ace-run", flow_run_name="{config.name}-{config.framework}", log_prints=True)
def ace_run(config: ExperimentConfig, parent_run_id: str | None = None, cell: str | None = None,
            attempt: str | None = None, client: dict[str, str] | None = None, defer: bool = False,
            resubmitter: str | None = None) -> Any:
    """Run one configured experiment and return a summary (MLflow run id, artifacts).

    ``parent_run_id``, ``cell`` and ``attempt`` are set by a sweep: the MLflow parent run, the
    cell's label and the sweep run's id (its steps are counted and explained under them, also
    on a stack worker). ``client``: the sweep client's :func:`runtime`, which a worker must share.
    ``defer`` (a cell on a work pool whose sweep has other cells to run): at a step another
    cell is computing, end at once in a Completed state named ``Deferred`` whose message names
    the step's lock, the MLflow run left running, so the worker takes another cell meanwhile;
    only where the step locks are a service every host shares (``ACE_LOCK_URL``: the sweep waits
    on the same lock). ``resubmitter``: the ``host:pid`` of the sweep process that submits the cell
    again; the deferred run is tagged with it, so that if that process dies the run is closed as
    one it left (ops/session.py's ``crash_stale_runs``).
    """
    tracking.cell_started()  # a sweep's cell: its Prefect runs exist now (a stop waited for them)
    if client is not None:
        refuse_other_runtime(client)  # before anything is created
    logger = get_run_logger()
    run_id = open_run(config, parent_run_id, cell.split("/")[0] if cell else None)
    # A sweep's cells are listed in its end table; a standalone run says where its run is.
    (logger.debug if cell else logger.info)("MLflow run %s at %s", run_id, tracking.client().tracking_uri)
    if worker := os.environ.get("ACE_WORKER_NAME"):
        tracking.set_tags(run_id, {"ace.worker": worker})
    ok: bool | None = False
    try:
        with cell_scope(cell, attempt) if cell else contextlib.nullcontext(), \
                deferring() if defer and settings.lock_url() else contextlib.nullcontext():
            summary = pipeline(config, run_id)
        ok = True
    except StepBusy as busy:
        ok = None  # neither finished nor failed: the cell goes on in its next submission
        # held by the sweep that submits it again until then (ops/session.py closes it if that one dies)
        tracking.set_tags(run_id, {tracking.PROCESS_TAG: resubmitter or DEFERRED})
        logger.info("%s; deferred: the sweep submits this cell again once it is free", busy)
        return Completed(name=DEFERRED, message=f"{DEFERRED_PREFIX}{busy.lock}")
    finally:
        if ok is not None:
            tracking.finish_run(run_id, "FINISHED" if ok else "FAILED")
    return summary


def pipeline(config: ExperimentConfig, run_id: str) -> dict[str, Any]:
    """The steps of one run: the dataset and its card, then the framework (if any).

    Plain Python over cached steps, so :func:`flows.plan.planning` can walk it too.
    """
    config = on_this_machine(config)
    summary: dict[str, Any] = {"mlflow_run_id": run_id}
    data = tasks.generate_dataset(config.sim, config.dataset, config.task)
    card = tasks.describe_dataset(data)
    tasks.log_dataset_card(run_id, card)
    summary.update(dataset=data.model_dump(mode="json"), card=card.model_dump(mode="json"))
    if config.framework != "dataset":
        summary["eval"] = framework(config, data, run_id)
    return summary


def framework(cfg: ExperimentConfig, data: refs.DatasetRefs, run_id: str) -> dict[str, float]:
    """One framework of Table I on one subsample and seed: the Integration Algorithm (paper
    Algorithm 4) with the framework's components; returns the headline and component scores.

    eps-LSR: train the MM, encode, build and score the LSR at every w. On top of it:
    build the SM and LPM; Augment (ACE or A_b) and update the models on the augmented data
    (the MM retrained or its training continued, ``ace.update``);
    Explore (ACE or E_b) and add the new pairs (encoded by the current MM, as Algorithm 4,
    which does not retrain after exploring); build the LSR and, for Connect, add shortcuts.
    Every step is cached, so frameworks that share a step (the first MM, SM, LPM, the
    unaugmented roadmap, the A-augmented MM) compute it once.
    """
    comp = cfg.components
    state = _Models(train=refs.TrainingSet(pairs=data.pairs, subsamples=data.subsamples,
                                           subset=subsample_name(cfg.ratio), task=data.task))
    state.mm = tasks.train_mm(state.train, cfg.sim.image_size, cfg.vae, cfg.seed, cfg.compute)
    state.latents = tasks.encode_latents(state.train, data.holdout, state.mm, cfg.compute)
    grid = tasks.evaluate_roadmaps(state.train, data.holdout, state.latents, cfg.roadmap, cfg.eval)
    extends_lsr = comp != FRAMEWORKS["eps-lsr"]
    if comp.augment == "ace" or comp.explore == "ace" or comp.connect:
        build_sm_and_lpm(cfg, data, state)
    if comp.augment != "none":
        augment(cfg, data, state, grid, comp.augment)
    if comp.explore != "none":
        explore(cfg, data, state, comp.explore)
    if extends_lsr:
        connect = (refs.ConnectModels(mm=state.mm, sm=state.sm, lpm=state.lpm, compute=cfg.compute)
                   if comp.connect else None)
        grid = tasks.evaluate_roadmaps(state.train, data.holdout, state.latents, cfg.roadmap, cfg.eval, connect,
                                       cfg.ace.lpm.reliability_factor)
    plans = tasks.draw_plans(data.holdout, state.mm, grid, cfg.compute)
    tasks.log_lsr(run_id, state.mm, grid, plans, cfg.task)
    executed = execution.execute_plans(data.holdout, state.mm, grid, cfg.sim, cfg.eval, cfg.execution, cfg.compute,
                                       cfg.task)
    if cfg.execution.n_pairs or get_task(cfg.task, None).goal_protocol(cfg.execution.pairs) is not None:
        execution.log_execution(run_id, executed, cfg.task)
    if extends_lsr:  # (not ``if scores``: while planning, a component's stats are still placeholders)
        tasks.log_components(run_id, state.scores, grid, state.augmented, state.explored)
    if active_plan() is not None:
        return {}
    return {**roadmap_grid.headline_metrics(ArtifactStore().load_json(grid.results)), **state.scores,
            **execution.metrics(executed)}


@dataclasses.dataclass
class _Models:
    """What the Integration Algorithm carries from one component to the next: the training set
    (T_o, then T_o-bar), the MM and the latents of that set, the SM and the LPM, and the scores."""

    train: refs.TrainingSet
    mm: refs.MMRefs = None  # type: ignore[assignment]  # set right after construction
    latents: ArtifactRef = None  # type: ignore[assignment]
    sm: refs.SMRefs | None = None
    lpm: refs.LPMRefs | None = None
    augmented: refs.AugmentRefs | None = None
    explored: refs.ExploreRefs | None = None
    scores: dict[str, float] = dataclasses.field(default_factory=dict)


def build_sm_and_lpm(cfg: ExperimentConfig, data: refs.DatasetRefs, state: _Models) -> None:
    """The Suggestion Module (on the action pairs' records) and the LPM (on the current latents),
    and the SM's suggestions scored against the truly valid actions."""
    state.sm = tasks.train_sm(state.train.action_part(), cfg.ace.sm, cfg.seed, cfg.compute)
    state.lpm = tasks.train_lpm(state.train, state.latents, cfg.ace.lpm, cfg.seed)
    sm_scores = tasks.evaluate_sm(state.sm, data.holdout, cfg.compute, cfg.task)
    state.scores.update(_prefixed("sm/", {**state.sm.stats, **sm_scores}))
    state.scores["lpm/final_l1"] = state.lpm.final_l1


def augment(cfg: ExperimentConfig, data: refs.DatasetRefs, state: _Models, grid: refs.GridRefs, mode: str) -> None:
    """Augment (Algorithm 1, or A_b): new similar pairs join the training set; the MM is updated on it
    (retrained, or its training continued), the data encoded again and the LPM fitted to the new
    latents. The SM is kept: Augment adds no action pair, so its records are the same."""
    ace = cfg.ace
    state.augmented = tasks.augment_data(state.train, state.latents, grid, mode, ace.augment, ace.lpm, cfg.compute,
                                         state.sm, state.lpm)
    state.scores.update(_prefixed("augment/", state.augmented.stats))
    _say("Augment (%s): %d new similar pairs, %s truly similar", mode, state.augmented.stats.get("n_pairs", 0),
         f"{state.augmented.stats['pct_pairs']:.1f} %" if "pct_pairs" in state.augmented.stats else "none")
    state.train = state.train.plus(state.augmented.pairs, has_actions=False)
    if ace.update.mm == "retrain":  # update models on T_o-bar
        state.mm = tasks.train_mm(state.train, cfg.sim.image_size, cfg.vae, cfg.seed, cfg.compute)
    else:
        state.mm = tasks.update_mm(state.train, cfg.sim.image_size, cfg.vae, state.mm, ace.update, cfg.seed,
                                   cfg.compute)
    state.latents = tasks.encode_latents(state.train, data.holdout, state.mm, cfg.compute)
    if state.lpm is not None:
        state.lpm = tasks.train_lpm(state.train, state.latents, ace.lpm, cfg.seed)


def explore(cfg: ExperimentConfig, data: refs.DatasetRefs, state: _Models, mode: str) -> None:
    """Explore (Algorithm 3, or E_b) in the simulator; the new action pairs join the training set,
    encoded by the current MM (Algorithm 4 does not retrain after exploring)."""
    state.explored = tasks.explore_data(state.latents, state.mm, mode, cfg.sim, cfg.task, cfg.ace.explore, cfg.seed,
                                        state.sm, state.lpm)
    state.scores.update(_prefixed("explore/", state.explored.stats))
    _say("Explore (%s): %.1f%% of %d actions valid", mode, state.explored.stats.get("pct_valid", 0.0),
         state.explored.stats.get("n_attempts", 0))
    state.train = state.train.plus(state.explored.pairs, has_actions=True)
    state.latents = tasks.encode_latents(state.train, data.holdout, state.mm, cfg.compute)


def _say(message: str, *args: Any) -> None:
    """Log a component's outcome to the run (not while planning: its stats are placeholders then)."""
    if active_plan() is None:
        (get_run_logger() if FlowRunContext.get() else logging.getLogger(__name__)).info(message, *args)


def _prefixed(prefix: str, d: dict[str, float]) -> dict[str, float]:
    return {f"{prefix}{k}": v for k, v in d.items()}
