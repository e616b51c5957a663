"""Folding v2's checks that need no training: is the task as hard as the paper's, and could ACE help?

Everything here reads ground truth (labels, the nominal transition table), so it is for
acceptance tests and bench/folding_task.py only, never for a model:

- :func:`data_stats`: distinct binned actions, pick bins, states and transitions a pair set shows;
- :func:`goal_edges`: the transitions along the five goal folds, whose share in the data is the
  goal-edge coverage;
- closed loop on the simulator (no snapping, the robot's noise, a decision after every fold,
  at most ``max_actions`` folds, success = the label equals the goal's): an **oracle** planner
  (shortest path in the nominal graph from the nearest state), a **random** one (a random line
  each fold), and a **roadmap on ground-truth labels** (:func:`label_roadmap`: nodes the states
  a pair set shows, edges its action pairs with their mean pixel actions, as the LSR builds its
  edges), optionally with an **oracle Connect** (the true transitions between states the set
  shows, by lines the set shows, at their zero-noise grasps: what a perfect Connect could add).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from sim.folding.cloth import Cloth, count_map
from sim.folding.episodes import GOALS, PairPlan
from sim.folding.lines import (
    FOLD_LINES,
    LINE_IDS,
    Noise,
    binned,
    execute,
    from_pixels,
    grasp_region,
    nominal_grasp,
    sample_grasp,
    to_pixels,
)
from sim.folding.nominal import NominalStates, label_many

Action = tuple[np.ndarray, np.ndarray]  # pick, place on the table
Planner = Callable[[Cloth, np.random.Generator], Action | None]


def goal_states(states: NominalStates) -> list[int]:
    """The nominal state of each goal fold."""
    out = []
    for sequence in GOALS:
        s = 0
        for name in sequence:
            s = int(states.table[s, LINE_IDS[name]])
            if s < 0:
                raise ValueError(f"goal fold {sequence} leaves the nominal states")
        out.append(s)
    return out


def goal_edges(states: NominalStates) -> set[tuple[int, int]]:
    """The transitions (state, next state) along the goal folds."""
    edges = set()
    for sequence in GOALS:
        s = 0
        for name in sequence:
            t = int(states.table[s, LINE_IDS[name]])
            edges.add((s, t))
            s = t
    return edges


@dataclass(frozen=True)
class LabelledPairs:
    """A pair set's labels (ground truth) and recorded actions, by pair."""

    first: np.ndarray  # (n,) label of the first configuration (-1: no state)
    second: np.ndarray
    code: np.ndarray  # (n, 4) commanded pixels, -1 for similar pairs
    line: np.ndarray  # (n,) canonical line, -1 for similar pairs

    def subset(self, idx: np.ndarray) -> LabelledPairs:
        return LabelledPairs(self.first[idx], self.second[idx], self.code[idx], self.line[idx])

    @property
    def is_action(self) -> np.ndarray:
        return self.line >= 0

    def transitions(self) -> set[tuple[int, int]]:
        """Distinct (state, other state) of the action pairs with both ends labelled."""
        a = self.is_action & (self.first >= 0) & (self.second >= 0) & (self.first != self.second)
        return set(zip(self.first[a].tolist(), self.second[a].tolist()))


def label_pairs(plan: PairPlan, states: NominalStates, threshold: float) -> LabelledPairs:
    """Label every configuration once and read the pairs' labels off."""
    labels = np.array([lab.state for lab in label_many(list(plan.configurations), states, threshold)])
    code = np.full((len(plan.fold), 4), -1, np.int64)
    line = np.full(len(plan.fold), -1, np.int64)
    for i in np.nonzero(plan.fold >= 0)[0]:
        f = plan.folds[plan.fold[i]]
        code[i], line[i] = f.code, f.line
    return LabelledPairs(labels[plan.first], labels[plan.second], code, line)


def data_stats(pairs: LabelledPairs, resolution: int, bins: int) -> dict:
    """What a pair set shows: binned actions, pick bins, states, transitions."""
    act = pairs.is_action
    binned_actions = {binned(c, resolution, bins) for c in pairs.code[act].tolist()}
    seen = set(pairs.first.tolist()) | set(pairs.second.tolist())
    seen.discard(-1)
    return {"pairs": len(pairs.first), "action_pairs": int(act.sum()), "binned_actions": len(binned_actions),
            "pick_bins": len({b[:2] for b in binned_actions}), "states": len(seen),
            "transitions": len(pairs.transitions())}


def noisy_sequences(states: NominalStates, n: int, seed: int, noise: Noise,
                    depth: int = 3) -> tuple[list[Cloth], np.ndarray]:
    """``n`` random valid fold sequences of 1 to ``depth`` canonical lines, folded with ``noise``
    (grasps drawn as the data's): the configuration after each fold, and the state that fold
    sequence makes without noise (the label the rule should give it)."""
    rng = np.random.default_rng(seed)
    out, target = [], []
    for _ in range(n):
        s, cloth = 0, Cloth.flat()
        for _ in range(int(rng.integers(1, depth + 1))):
            valid = np.nonzero(states.table[s] >= 0)[0]
            if not len(valid):
                break
            k = int(valid[rng.integers(len(valid))])
            grasp = sample_grasp(cloth, FOLD_LINES[k], rng)
            result = None if grasp is None else execute(cloth, grasp[0], grasp[1], noise, rng)[0]
            if result is None:
                break
            cloth, s = result, int(states.table[s, k])
            out.append(cloth)
            target.append(s)
    return out, np.array(target)


# --- closed loop on the simulator ---------------------------------------------------------------

def run_trials(planner: Planner, goal: int, states: NominalStates, threshold: float, noise: Noise,
               trials: int, seed: int, max_actions: int = 10) -> float:
    """Success rate of ``trials`` closed-loop trials from the flat shirt to ``goal``: after every fold
    the configuration is labelled, and a trial succeeds when its label is the goal's."""
    wins = 0
    for t in range(trials):
        rng = np.random.default_rng([seed, goal, t])
        cloth = Cloth.flat()
        for _ in range(max_actions):
            action = planner(cloth, rng)
            if action is None:
                break
            result, _ = execute(cloth, action[0], action[1], noise, rng)
            cloth = cloth if result is None else result
            if label_many([cloth], states, threshold)[0].state == goal:
                wins += 1
                break
    return wins / trials


T = TypeVar("T")


def _first_step(succ: dict[int, list[tuple[int, T]]], start: int, goal: int) -> T | None:
    """The first edge's payload of a shortest path start -> goal (breadth-first, edges in the order
    given), or None if there is none (or start is the goal)."""
    if start == goal:
        return None
    first: dict[int, T] = {}
    queue = deque([start])
    seen = {start}
    while queue:
        s = queue.popleft()
        for t, payload in succ.get(s, []):
            if t in seen:
                continue
            seen.add(t)
            first[t] = first.get(s, payload) if s != start else payload
            if t == goal:
                return first[t]
            queue.append(t)
    return None


def oracle_planner(states: NominalStates, goal: int) -> Planner:
    """Shortest path in the nominal graph from the state nearest the configuration; its first line,
    at a grasp drawn as the data's are."""
    succ = {s: [(int(t), k) for k, t in enumerate(states.table[s]) if t >= 0] for s in range(states.n_states)}

    def plan(cloth: Cloth, rng: np.random.Generator) -> Action | None:
        here = label_many([cloth], states, 0.0)[0].nearest
        k = _first_step(succ, here, goal)
        return None if k is None else sample_grasp(cloth, FOLD_LINES[k], rng)
    return plan


def random_planner() -> Planner:
    """A random canonical line with cloth on its pick side, at a drawn grasp."""
    def plan(cloth: Cloth, rng: np.random.Generator) -> Action | None:
        for k in rng.permutation(len(FOLD_LINES)):  # the first, in a random order, with cloth to take
            if grasp_region(cloth, FOLD_LINES[k]).area > 1e-6:
                return sample_grasp(cloth, FOLD_LINES[k], rng)
        return None
    return plan


@dataclass(frozen=True)
class LabelRoadmap:
    """A roadmap whose nodes are true states: edges (a, b) -> the mean pixel action of their pairs."""

    nodes: tuple[int, ...]
    edges: dict[tuple[int, int], tuple[int, ...]]


def label_roadmap(pairs: LabelledPairs, states: NominalStates | None = None, resolution: int = 64) -> LabelRoadmap:
    """Nodes: the states the pairs show; edges: the action pairs between two of them, each with
    the rounded mean of its recorded actions. With ``states``, also the oracle Connect: every
    nominal transition between two nodes by a line the pairs show, at its zero-noise grasp
    (an edge the data has keeps the data's action)."""
    act = pairs.is_action & (pairs.first >= 0) & (pairs.second >= 0) & (pairs.first != pairs.second)
    sums: dict[tuple[int, int], list[np.ndarray]] = {}
    for a, b, c in zip(pairs.first[act], pairs.second[act], pairs.code[act]):
        sums.setdefault((int(a), int(b)), []).append(c)
    edges = {k: tuple(int(v) for v in np.rint(np.mean(v, axis=0))) for k, v in sorted(sums.items())}
    nodes = set(pairs.first.tolist()) | set(pairs.second.tolist())
    nodes.discard(-1)
    if states is not None:
        lines = sorted(set(pairs.line[pairs.line >= 0].tolist()))
        for s in sorted(nodes):
            for k in lines:
                t = int(states.table[s, k])
                if t not in nodes or t == s or (s, t) in edges:
                    continue
                grasp = nominal_grasp(states.configurations[s], FOLD_LINES[k])
                if grasp is not None:
                    edges[(s, t)] = (*to_pixels(grasp[0], resolution), *to_pixels(grasp[1], resolution))
    return LabelRoadmap(tuple(sorted(nodes)), edges)


def roadmap_planner(roadmap: LabelRoadmap, states: NominalStates, goal: int, resolution: int = 64) -> Planner:
    """From the roadmap node nearest the configuration (count IoU among the nodes' states), the
    first edge of a shortest path to the goal, carried out at its mean pixel action."""
    succ: dict[int, list[tuple[int, tuple[int, ...]]]] = {}
    for (a, b), code in roadmap.edges.items():
        succ.setdefault(a, []).append((b, code))
    nodes = np.array(roadmap.nodes)

    def plan(cloth: Cloth, rng: np.random.Generator) -> Action | None:
        if goal not in roadmap.nodes:
            return None
        here = int(nodes[int(np.argmax(states.iou(count_map(cloth, states.resolution)[None])[0][nodes]))])
        code = _first_step(succ, here, goal)
        if code is None:
            return None
        c = np.asarray(code)
        return from_pixels(c[:2], resolution), from_pixels(c[2:], resolution)
    return plan

