"""Plans executed in closed loop in the simulator (issue 17; the paper judged folding this way).

The cases (:func:`goal_cases`: a task's fixed protocol; :func:`pair_cases`: test or validation
pairs) are (true start, true goal, goal image); :func:`trial_metrics` gives the ``exec/*`` scores.

From a start observation the planner plans to a goal image; the first action of its plan is
carried out in the task's environment, the new observation is taken and it plans again. A
trial stops when the planner finds itself at the goal (its plan is empty), when it finds no
plan, or after ``max_steps`` actions. Success is ground truth, read only here: the final state
equals the goal's.

How trials went, beyond success (ground truth too, for scoring only; :func:`diagnostics`):
success with fewer allowed actions (:func:`budget_curve`: the planner is deterministic and each
trial's observations are seeded, so a trial cut at ``k`` actions is the first ``k`` actions of
the longer one), the same for a planner that knows the true transitions, success weighted by
path length (SPL, Anderson et al. 2018: the shortest true plan's length over the actions taken),
trials that were in the goal state and walked away from it, and trials that came back to a
state they had left (a loop).

A planner is any callable ``(observation, goal_observation) -> list[int] | None``: the action
ids of its plan, ``[]`` when it sees itself at the goal, None when it has no plan; one with a
``reset()`` method is reset at the start of every trial. :class:`RoadmapPlanner` plans on a
Latent Space Roadmap, replanning after every action (``every_step``), only when the new
observation leaves its plan (``on_deviation``) or only when a plan is done short of the goal
(``at_end``); :func:`oracle_planner` plans on the true
transitions (a test of the loop and the simulators, never a result).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ace_tasks.datasets import Holdout
from ace_tasks.planning import PathFinder, nearest_nodes
from ace_tasks.roadmap import Roadmap
from ace_tasks.scoring import sample_eval_pairs
from configs.schema import EvalConfig, ExecConfig
from sim.task import Task

Planner = Callable[[np.ndarray, np.ndarray], "list[int] | None"]
STOPS = ("at goal", "no plan", "step limit", "no action")


@dataclass(frozen=True)
class Trial:
    """One closed-loop execution: what was done and how it ended."""

    start: int
    goal: int
    final: int
    actions: tuple[int, ...]
    valid: tuple[bool, ...]
    stop: str  # one of STOPS
    states: tuple[int, ...] = ()  # the true state after each action (scoring only)

    @property
    def success(self) -> bool:
        return self.final == self.goal


def run_trial(env, planner: Planner, start: int, goal: int, goal_observation: np.ndarray,
              max_steps: int, seed: int) -> Trial:
    """Execute ``planner``'s plans from ``start`` in ``env`` until it stops; see the module doc."""
    obs, info = env.reset(seed=int(seed), options={"state": int(start)})
    if hasattr(planner, "reset"):
        planner.reset()
    actions: list[int] = []
    valid: list[bool] = []
    states: list[int] = []
    stop = "step limit"
    for _ in range(max_steps):
        plan = planner(obs, goal_observation)
        if plan is None:
            stop = "no plan"
            break
        if not plan:
            stop = "at goal"
            break
        if plan[0] is None or plan[0] < 0:
            stop = "no action"  # the edge's action is none of the task's (e.g. a rounded mean)
            break
        obs, _, _, _, info = env.step(int(plan[0]))
        actions.append(int(plan[0]))
        valid.append(bool(info["valid"]))
        states.append(int(info["state_index"]))
    return Trial(int(start), int(goal), int(info["state_index"]), tuple(actions), tuple(valid), stop, tuple(states))


def run_trials(make_env: Callable[[], object], planner: Planner, cases: Sequence[tuple[int, int, np.ndarray]],
               max_steps: int, seed: int) -> list[Trial]:
    """One trial per (start, goal, goal observation), each in a fresh env seeded ``seed + i``."""
    env = make_env()
    return [run_trial(env, planner, s, g, obs, max_steps, seed + i) for i, (s, g, obs) in enumerate(cases)]


def success_rate(trials: Sequence[Trial]) -> float:
    """Percentage of successful trials (0.0 for none)."""
    return 100.0 * float(np.mean([t.success for t in trials])) if trials else 0.0


def stop_counts(trials: Sequence[Trial]) -> dict[str, int]:
    return {s: sum(t.stop == s for t in trials) for s in STOPS}


def state_after(trial: Trial, k: int) -> int:
    """The true state after the trial's first ``k`` actions (its final state when it took fewer)."""
    return trial.states[k - 1] if 0 < k <= len(trial.states) else (trial.start if k <= 0 else trial.final)


def budget_curve(trials: Sequence[Trial], max_steps: int) -> list[float]:
    """Success in % with 0, 1, ..., ``max_steps`` actions allowed (the trials ran with ``max_steps``)."""
    if not trials:
        return [0.0] * (max_steps + 1)
    return [100.0 * float(np.mean([state_after(t, k) == t.goal for t in trials])) for k in range(max_steps + 1)]


def optimal_lengths(table: np.ndarray, trials: Sequence[Trial]) -> list[int | None]:
    """The length of each trial's shortest true plan (None: the goal cannot be reached)."""
    plans = [true_plan(table, t.start, t.goal) for t in trials]
    return [None if p is None else len(p) for p in plans]


def diagnostics(trials: Sequence[Trial], table: np.ndarray, max_steps: int) -> dict[str, Any]:
    """Ground-truth view of how the trials went (module doc); percentages over all trials, SPL
    over those whose goal can be reached at all.

    ``optimal_curve`` is :func:`budget_curve` for a planner that knows the true transitions:
    the share of trials whose shortest true plan fits in ``k`` actions.
    """
    n = len(trials)
    lengths = optimal_lengths(table, trials)
    spl = [float(t.success) * (L / max(L, len(t.actions)) if L else 1.0)
           for t, L in zip(trials, lengths) if L is not None]
    left = sum(not t.success and t.goal in (t.start, *t.states) for t in trials)
    revisit = sum(_returns(t) for t in trials)
    extra = [len(t.actions) - L for t, L in zip(trials, lengths) if t.success and L is not None]
    pct = (lambda c: 100.0 * c / n) if n else (lambda c: 0.0)
    optimal = [pct(sum(L is not None and L <= k for L in lengths)) for k in range(max_steps + 1)]
    return {
        "success_path_weighted": 100.0 * float(np.mean(spl)) if spl else 0.0,
        "pct_left_goal": pct(left),
        "pct_revisit": pct(revisit),
        "pct_reachable": optimal[-1],  # the shortest true plan fits in max_steps
        "mean_extra_actions": float(np.mean(extra)) if extra else 0.0,
        "curve": budget_curve(trials, max_steps),
        "optimal_curve": optimal,
    }


def _returns(trial: Trial) -> bool:
    """Whether the trial came back to a state it had left (an action that left the state as it was does not count)."""
    seq = [trial.start, *trial.states]
    moves = [s for i, s in enumerate(seq) if i == 0 or s != seq[i - 1]]
    return len(set(moves)) < len(moves)


def true_plan(table: np.ndarray, start: int, goal: int) -> list[int] | None:
    """A shortest action sequence start -> goal on the true transitions (BFS, lowest ids first)."""
    if start == goal:
        return []
    back: dict[int, tuple[int, int]] = {start: (-1, -1)}
    queue = deque([start])
    while queue:
        s = queue.popleft()
        for u in np.nonzero(table[s] >= 0)[0]:
            t = int(table[s, u])
            if t in back:
                continue
            back[t] = (s, int(u))
            if t == goal:
                plan = []
                while t != start:
                    t, a = back[t]
                    plan.append(a)
                return plan[::-1]
            queue.append(t)
    return None


def oracle_planner(table: np.ndarray, env, goal: int) -> Planner:
    """A planner that reads the env's true state and plans on the true transitions (tests only)."""
    def plan(observation: np.ndarray, goal_observation: np.ndarray) -> list[int] | None:
        return true_plan(table, int(env.state_index), goal)
    return plan


REPLAN = ("every_step", "on_deviation", "at_end")
AT_GOAL = ("node", "latent")


class RoadmapPlanner:
    """Plans on a Latent Space Roadmap: the nodes nearest the two observations' latents, the
    first shortest path (the planning order of :class:`ace_tasks.planning.PathFinder`), its
    edges' actions as action ids (``action_of_code``: the task's inverse of its action code).

    ``replan="every_step"`` plans afresh from every observation. ``"on_deviation"`` (chosen over
    every_step on validation pairs: docs/studies/07-closed-loop-box-stacking.md) keeps the plan
    while each new observation stays on it: its nearest node is one of the plan's nodes still
    ahead, or it lies within the roadmap's epsilon (the scale Connect uses) of the node the plan
    expected next; the plan goes on from there, and is done (``[]``) at its last node. Anything
    else, or a goal image that maps to another node, plans afresh. Only latents are read, never a
    state: a state split over several nodes then does not send the robot on another route at every
    step. ``"at_end"`` (the default, chosen over on_deviation on validation pairs and replicated on
    other cells: docs/studies/07-closed-loop-box-stacking.md) carries the plan out to its end
    whatever the observations say, then looks: at the goal, or plan afresh from there.

    When is it at the goal? ``at_goal="node"``: when the observation's nearest node is the goal
    image's. ``"latent"``: also when the two latents lie within the roadmap's epsilon of each
    other (the scale at which the roadmap takes two observations for one state), so that a goal
    state split over two nodes does not send the robot away from it.
    """

    def __init__(self, roadmap: Roadmap, encode: Callable[[np.ndarray], np.ndarray],
                 action_of_code: Callable[[tuple], int | None], replan: str = "at_end",
                 at_goal: str = "node"):
        if replan not in REPLAN:
            raise ValueError(f"replan must be one of {REPLAN}, not {replan!r}")
        if at_goal not in AT_GOAL:
            raise ValueError(f"at_goal must be one of {AT_GOAL}, not {at_goal!r}")
        self.roadmap = roadmap
        self.encode = encode
        self.action_of_code = action_of_code
        self.replan = replan
        self.at_goal = at_goal
        self.finder = PathFinder(roadmap)
        self._path: list[int] = []  # on_deviation: the plan's nodes from the one the robot is at
        self._actions: list[int] = []  # and the actions of its edges

    def reset(self) -> None:
        """Forget the plan (a new trial)."""
        self._path, self._actions = [], []

    def _nodes(self, observation: np.ndarray, goal_observation: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
        z = np.asarray(self.encode(np.stack([observation, goal_observation])), np.float64)
        start, goal = (int(v) for v in nearest_nodes(self.roadmap, z))
        return z[0], z[1], start, goal

    def path(self, observation: np.ndarray, goal_observation: np.ndarray) -> list[int]:
        """The node path of the plan (empty when there is none): a visual plan decodes its centroids."""
        _, _, start, goal = self._nodes(observation, goal_observation)
        plans = self.finder.plan(start, goal, max_paths=1)
        return plans.paths[0] if plans.paths else []

    def _ahead(self, z: np.ndarray, node: int) -> int | None:
        """Where the robot is on the kept plan (an index into it, >= 1), None when off it."""
        if node in self._path[1:]:
            return self._path.index(node, 1)
        expected = self.roadmap.centroids[self._path[1]]
        return 1 if float(np.abs(z - expected).sum()) < self.roadmap.epsilon else None

    def __call__(self, observation: np.ndarray, goal_observation: np.ndarray) -> list[int] | None:
        z, z_goal, start, goal = self._nodes(observation, goal_observation)
        if self.at_goal == "latent" and float(np.abs(z - z_goal).sum()) < self.roadmap.epsilon:
            self.reset()
            return []
        if self.replan != "every_step" and len(self._path) > 1 and self._path[-1] == goal:
            at = 1 if self.replan == "at_end" else self._ahead(z, start)  # at_end: one action done
            if at is not None:
                self._path, self._actions = self._path[at:], self._actions[at:]
                if self._actions or self.replan == "on_deviation" or start == goal:
                    return list(self._actions)
        plans = self.finder.plan(start, goal, max_paths=1)
        if not plans.paths:
            self.reset()
            return None
        ids = [None if a is None else self.action_of_code(a) for a in plans.actions[0]]
        self._path, self._actions = list(plans.paths[0]), [-1 if u is None else u for u in ids]
        return list(self._actions)


Case = tuple[int, int, np.ndarray]  # (true start state, true goal state, goal image)


def goal_cases(simulator: Task, protocol: tuple[int, tuple[int, ...]], trials: int, seed: int) -> list[Case]:
    """The task's fixed protocol (folding: the flat shirt to each goal fold), ``trials`` a goal, each
    with a fresh observation of the goal."""
    start, goals = protocol
    rng = np.random.default_rng([seed, 17])
    return [(start, g, simulator.observe(g, rng)) for g in goals for _ in range(trials)]


def pair_cases(hold: Holdout, evaluation: EvalConfig, execution: ExecConfig) -> list[Case]:
    """The first ``execution.n_pairs`` test (or validation) pairs of the holdout."""
    pairs = sample_eval_pairs(len(hold), evaluation.n_test_pairs, evaluation.n_val_pairs, evaluation.seed)
    starts, goals = ((pairs.test_start, pairs.test_goal) if execution.pairs == "test"
                     else (pairs.val_start, pairs.val_goal))
    n = min(execution.n_pairs, len(starts))
    return [(int(hold.states[s]), int(hold.states[g]), hold.images[g]) for s, g in zip(starts[:n], goals[:n])]


def trial_metrics(trials: list, table: np.ndarray, max_steps: int) -> dict:
    """``exec/*`` of the trials (success, how they stopped, actions, invalid actions, the diagnostics),
    plus the success-by-budget curves under ``curve`` and ``optimal_curve``."""
    out = {"exec/pct_success": round(success_rate(trials), 4), "exec/n_trials": float(len(trials))}
    out.update({f"exec/stop_{k.replace(' ', '_')}": float(v) for k, v in stop_counts(trials).items()})
    out["exec/mean_actions"] = round(sum(len(t.actions) for t in trials) / max(len(trials), 1), 4)
    out["exec/pct_invalid_actions"] = round(100.0 * sum(not v for t in trials for v in t.valid)
                                            / max(sum(len(t.valid) for t in trials), 1), 4)
    how = diagnostics(trials, table, max_steps)
    curves = {"curve": how.pop("curve"), "optimal_curve": how.pop("optimal_curve")}
    out.update({f"exec/{k}": round(v, 4) for k, v in how.items()})
    return {**out, **curves}
