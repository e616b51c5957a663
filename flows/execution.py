"""Prefect steps of closed-loop execution: the headline roadmap's plans carried out in the simulator.

``execute_plans`` runs :mod:`ace_tasks.closed_loop` with a :class:`~ace_tasks.closed_loop.RoadmapPlanner`
(the MM's encoder, the roadmap at the label-free w with Connect's shortcuts; ``execution.replan``).
A task without a fixed protocol (box stacking, toy): the first ``execution.n_pairs`` test pairs
(validation pairs with ``execution.pairs: validation``); each trial starts from a fresh observation
of the pair's start state and plans to its goal image. A task with one
(:meth:`sim.task.Task.goal_protocol`; folding: the paper's, from the flat shirt to each of the five
goal folds): ``execution.fold_trials`` trials a goal, every trial with a fresh observation of the
start and of the goal; ``exec/success_fold{k}``
per fold. Beside success, how the trials went (:func:`ace_tasks.closed_loop.diagnostics`):
``exec/success_path_weighted`` (SPL), ``exec/pct_left_goal``, ``exec/pct_revisit``,
``exec/pct_reachable``, ``exec/mean_extra_actions``, and success against the actions allowed
(``budget`` in ``execution.json``, ``exec/success_by_budget.png``). ``log_execution`` puts
``exec/*`` beside the headline in the run.
"""

from __future__ import annotations

import numpy as np

from ace_tasks import closed_loop, datasets, plots, vae
from ace_tasks.compute import torch_threads
from ace_tasks.roadmap import roadmap_from_arrays
from configs.schema import ComputeConfig, EvalConfig, ExecConfig, SimConfig, TaskConfig
from flows import tracking
from flows.artifacts import ArtifactRef, ArtifactStore
from flows.caching import step
from flows.refs import GridRefs, MMRefs
from sim.task import Task, get_task


@step(version="1")
def execute_plans(holdout: ArtifactRef, mm: MMRefs, grid: GridRefs, sim: SimConfig, evaluation: EvalConfig,
                  execution: ExecConfig, compute: ComputeConfig, task: TaskConfig) -> ArtifactRef:
    """``execution.json``: ``metrics`` (``exec/pct_success``, how the trials stopped) and every
    ``trial`` (start, goal, final state, actions, stop), in closed loop."""
    store = ArtifactStore()
    simulator = get_task(task, sim)
    protocol = simulator.goal_protocol(execution.pairs)
    if grid.roadmap is None or (protocol is None and execution.n_pairs == 0):
        return store.save_json("execution.json", {"metrics": {}, "trials": []})
    model = vae.load_vae(store.open(mm.weights))
    roadmap = roadmap_from_arrays(datasets.load_npz(store.open(grid.roadmap)))
    if protocol is not None:
        cases = closed_loop.goal_cases(simulator, protocol, execution.fold_trials, evaluation.seed)
    else:
        cases = closed_loop.pair_cases(datasets.load_holdout(store.open(holdout)), evaluation, execution)

    def encode(images):
        with torch_threads(compute.threads):
            return vae.encode_images(model, images)

    planner = closed_loop.RoadmapPlanner(roadmap, encode, simulator.action_of_code, execution.replan,
                                         execution.at_goal)
    trials = closed_loop.run_trials(simulator.make_env, planner, cases, execution.max_steps, evaluation.seed)
    out = closed_loop.trial_metrics(trials, simulator.transition_table(), execution.max_steps)
    budget = {"planner": out.pop("curve"), "optimal": out.pop("optimal_curve")}
    pictures: dict[str, np.ndarray] = {}
    if protocol is not None:
        k = execution.fold_trials
        goals = protocol[1]
        out.update({f"exec/success_fold{i + 1}": round(closed_loop.success_rate(trials[i * k:(i + 1) * k]), 4)
                    for i in range(len(goals))})
        pictures = goal_plan_pictures(simulator, planner, model, roadmap, cases, protocol, k, evaluation.seed,
                                      compute)
    records = [{"start": t.start, "goal": t.goal, "final": t.final, "actions": list(t.actions), "stop": t.stop,
                "states": list(t.states)} for t in trials]
    images = store.save_npz("execution_plans.npz", pictures) if pictures else None
    return store.save_json("execution.json", {"metrics": out, "budget": budget, "trials": records,
                                              "plans": images.model_dump(mode="json") if images else None})


def goal_plan_pictures(simulator: Task, planner: closed_loop.RoadmapPlanner, model, roadmap,
                       cases: list[closed_loop.Case],
                       protocol: tuple[int, tuple[int, ...]], trials: int, seed: int, compute: ComputeConfig
                       ) -> dict[str, np.ndarray]:
    """The first trial's first plan to each goal, as a visual plan (start, decoded nodes, actions, goal)."""
    start, goals = protocol
    pictures: dict[str, np.ndarray] = {}
    for i in range(len(goals)):
        start_obs = simulator.make_env().reset(seed=seed + i * trials, options={"state": start})[0]
        path = planner.path(start_obs, cases[i * trials][2])
        with torch_threads(compute.threads):
            nodes = vae.decode_latents(model, roadmap.centroids[path]) if path else np.zeros((0, *start_obs.shape))
        steps = [roadmap.edge_action(a, b) or (-1,) * 4 for a, b in zip(path, path[1:])]
        pictures.update({f"start{i}": start_obs, f"goal{i}": cases[i * trials][2],
                         f"nodes{i}": np.asarray(nodes, np.uint8),
                         f"actions{i}": np.array(steps, np.int64).reshape(-1, 4)})
    return pictures


def metrics(executed: ArtifactRef) -> dict[str, float]:
    """The ``exec/*`` scores of an :func:`execute_plans` result."""
    return ArtifactStore().load_json(executed)["metrics"]


@step(version="1")
def log_execution(run_id: str, executed: ArtifactRef, task: TaskConfig) -> int:
    """Log the closed-loop scores to a run, the trials as ``exec/execution.json`` and, for folding,
    the visual plan from the flat shirt to each goal fold (``exec/fold_plans.png``)."""
    store = ArtifactStore()
    doc = store.load_json(executed)
    tracking.log_metrics(run_id, doc["metrics"])
    tracking.log_artifact_as(run_id, store.open(executed), "execution.json", "exec")
    if doc.get("budget") and doc["trials"]:
        name = tracking.client().get_run(run_id).info.run_name
        picture = plots.budget_curve_png(doc["budget"], f"closed-loop success by actions allowed: {name}")
        tracking.log_bytes(run_id, picture, "success_by_budget.png", "exec")
    if doc.get("plans"):
        arrays = datasets.load_npz(store.open(ArtifactRef.model_validate(doc["plans"])))
        n = len([k for k in arrays if k.startswith("start")])
        cases = [{"start": arrays[f"start{i}"], "goal": arrays[f"goal{i}"], "nodes": list(arrays[f"nodes{i}"]),
                  "actions": [None if a[0] < 0 else tuple(int(v) for v in a) for a in arrays[f"actions{i}"]],
                  "correct": f"fold {i + 1}, {doc['metrics'].get(f'exec/success_fold{i + 1}', 0):.0f} % of trials"}
                 for i in range(n)]
        name = tracking.client().get_run(run_id).info.run_name
        tracking.log_bytes(run_id, plots.plans_png(cases, get_task(task, None),
                                                   f"from the flat shirt to the goal folds: {name}"),
                           "fold_plans.png", "exec")
    return len(doc["metrics"])
