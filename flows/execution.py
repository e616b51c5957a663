"""Prefect steps of closed-loop execution: the headline roadmap's plans carried out in the simulator.

``execute_plans`` runs :mod:`ace_tasks.closed_loop` with a :class:`~ace_tasks.closed_loop.RoadmapPlanner`
(the MM's encoder, the roadmap at the label-free w with Connect's shortcuts). Box stacking: the
first ``execution.n_pairs`` test pairs; each trial starts from a fresh observation of the test
start state and plans to the test pair's goal image. Folding: the paper's protocol, from the flat
shirt to each of the five goal folds (:data:`sim.folding.GOAL_FOLDS`), ``execution.fold_trials``
trials each, every trial with a fresh observation of the start and of the goal; ``exec/success_fold{k}``
per fold. ``log_execution`` puts ``exec/*`` beside the headline in the run.
"""

from __future__ import annotations

import numpy as np

from ace_tasks import closed_loop, datasets, scoring, vae
from ace_tasks.compute import torch_threads
from ace_tasks.roadmap import roadmap_from_arrays
from configs.schema import ComputeConfig, EvalConfig, SimConfig
from configs.task_schema import ExecConfig, TaskConfig
from flows import tracking
from flows.artifacts import ArtifactRef, ArtifactStore
from flows.caching import step
from flows.refs import GridRefs, MMRefs
from sim.task import get_task


@step(version="1")
def execute_plans(holdout: ArtifactRef, mm: MMRefs, grid: GridRefs, sim: SimConfig, evaluation: EvalConfig,
                  execution: ExecConfig, compute: ComputeConfig, task: TaskConfig) -> ArtifactRef:
    """``execution.json``: ``metrics`` (``exec/pct_success``, how the trials stopped) and every
    ``trial`` (start, goal, final state, actions, stop) on the first test pairs, in closed loop."""
    store = ArtifactStore()
    if grid.roadmap is None or (execution.n_pairs == 0 and task.name == "box_stacking"):
        return store.save_json("execution.json", {"metrics": {}, "trials": []})
    hold = datasets.load_holdout(store.open(holdout))
    model = vae.load_vae(store.open(mm.weights))
    roadmap = roadmap_from_arrays(datasets.load_npz(store.open(grid.roadmap)))
    simulator = get_task(task, sim)
    if task.name == "folding":
        goals = simulator.goal_states()  # type: ignore[attr-defined]
        rng = np.random.default_rng([evaluation.seed, 17])
        cases = [(0, g, simulator.observe(g, rng)) for g in goals for _ in range(execution.fold_trials)]
    else:
        pairs = scoring.sample_eval_pairs(len(hold), evaluation.n_test_pairs, evaluation.n_val_pairs, evaluation.seed)
        n = min(execution.n_pairs, len(pairs.test_start))
        cases = [(int(hold.states[s]), int(hold.states[g]), hold.images[g])
                 for s, g in zip(pairs.test_start[:n], pairs.test_goal[:n])]

    def encode(images):
        with torch_threads(compute.threads):
            return vae.encode_images(model, images)

    planner = closed_loop.RoadmapPlanner(roadmap, encode, simulator.action_of_code)
    trials = closed_loop.run_trials(simulator.make_env, planner, cases, execution.max_steps, evaluation.seed)
    out = {"exec/pct_success": round(closed_loop.success_rate(trials), 4), "exec/n_trials": float(len(trials))}
    out.update({f"exec/stop_{k.replace(' ', '_')}": float(v) for k, v in closed_loop.stop_counts(trials).items()})
    if task.name == "folding":
        k = execution.fold_trials
        out.update({f"exec/success_fold{i + 1}": round(closed_loop.success_rate(trials[i * k:(i + 1) * k]), 4)
                    for i in range(len(goals))})
    out["exec/mean_actions"] = round(sum(len(t.actions) for t in trials) / max(len(trials), 1), 4)
    out["exec/pct_invalid_actions"] = round(100.0 * sum(not v for t in trials for v in t.valid)
                                            / max(sum(len(t.valid) for t in trials), 1), 4)
    records = [{"start": t.start, "goal": t.goal, "final": t.final, "actions": list(t.actions), "stop": t.stop}
               for t in trials]
    return store.save_json("execution.json", {"metrics": out, "trials": records})


def metrics(executed: ArtifactRef) -> dict[str, float]:
    """The ``exec/*`` scores of an :func:`execute_plans` result."""
    return ArtifactStore().load_json(executed)["metrics"]


@step(version="1")
def log_execution(run_id: str, executed: ArtifactRef) -> int:
    """Log the closed-loop scores to a run, and the trials as ``exec/execution.json``."""
    store = ArtifactStore()
    scores = metrics(executed)
    tracking.log_metrics(run_id, scores)
    tracking.log_artifact_as(run_id, store.open(executed), "execution.json", "exec")
    return len(scores)
