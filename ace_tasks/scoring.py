"""Scoring with ground truth (the only module that reads true states; reference section 4.3).

- A node's state is the majority true state of its members; purity is that share.
- A transition (v_i, v_i+1) is correct if a valid action links the two node states; the
  strict variant also needs the edge's own action to be valid in s_i and to give s_i+1.
- A plan is correct if its first node's state is the true start state, its last node's
  the true goal state, and every transition is correct. A zero-length plan (start and
  goal on one node) is correct iff start state = goal state = the node's state.
- Per case: % any = some plan correct; % all = every plan correct (no plan = failure for
  both). % trans. pools the transitions of every plan of every case. The strict % any and
  % all judge the plans by their actions too: every edge's action must be valid in its
  node's state and give the next node's state (what executing the plan would need).

Also here: the start/goal pairs (test pairs, and validation pairs from holdout images no
test pair uses). A whole grid of roadmaps is built and scored in :mod:`ace_tasks.grid`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ace_tasks.planning import PathFinder
from ace_tasks.roadmap import (
    Roadmap,
    interleave,
)
from sim.task import Task


@dataclass(frozen=True)
class Truth:
    """The ground truth scoring reads of a task: its transition table ``T[s, u]`` (-1: invalid),
    ``linked[s, t]`` (some valid action takes s to t) and the action id of an edge's action code."""

    table: np.ndarray
    linked: np.ndarray
    action_of_code: Callable[[tuple], int | None]

    @property
    def n_states(self) -> int:
        return len(self.table)

    @classmethod
    def of(cls, task: Task) -> Truth:
        table = task.transition_table()
        linked = np.zeros((task.n_states, task.n_states), dtype=bool)
        rows, cols = np.nonzero(table >= 0)
        linked[rows, table[rows, cols]] = True
        return cls(table, linked, task.action_of_code)


@dataclass(frozen=True)
class EvalPairs:
    """Start/goal holdout indices: the test pairs and disjoint validation pairs."""

    test_start: np.ndarray
    test_goal: np.ndarray
    val_start: np.ndarray
    val_goal: np.ndarray


def sample_eval_pairs(n_holdout: int, n_test: int, n_val: int, seed: int) -> EvalPairs:
    """Test pairs of two distinct holdout observations; validation pairs from the rest."""
    rng = np.random.default_rng(seed)
    start = rng.integers(0, n_holdout, n_test)
    goal = (start + rng.integers(1, n_holdout, n_test)) % n_holdout  # never the same image
    unused = np.setdiff1d(np.arange(n_holdout), np.concatenate([start, goal]))
    if len(unused) >= 2 and n_val > 0:
        vs = rng.choice(unused, n_val)
        vg = np.array([rng.choice(unused[unused != s]) for s in vs])
    else:
        vs = vg = np.zeros(0, dtype=np.int64)
    return EvalPairs(start, goal, vs.astype(np.int64), vg.astype(np.int64))


def point_states(state1: np.ndarray, state2: np.ndarray) -> np.ndarray:
    """True state of every point of T_z, in :func:`ace_tasks.roadmap.points_of`'s order (2i, 2i + 1)."""
    return interleave(np.asarray(state1), np.asarray(state2)).astype(np.int64)


def node_states(labels: np.ndarray, point_states: np.ndarray, n_components: int,
                truth: Truth) -> tuple[np.ndarray, np.ndarray]:
    """Majority true state and purity of every component."""
    n_states = truth.n_states
    counts = np.bincount(labels * n_states + point_states, minlength=n_components * n_states)
    counts = counts.reshape(n_components, n_states)
    majority = counts.argmax(axis=1)
    sizes = counts.sum(axis=1)
    purity = counts[np.arange(n_components), majority] / np.maximum(sizes, 1)
    return majority, purity


def truth_diagnostics(roadmap: Roadmap, node_state: np.ndarray, purity: np.ndarray,
                      truth: Truth) -> dict[str, float]:
    """Ground-truth view of a roadmap: purity, states covered, true transitions covered."""
    nodes = roadmap.nodes
    sizes = np.bincount(roadmap.labels, minlength=roadmap.n_components)[nodes]
    linked = truth.linked
    covered = set()
    for a, b in roadmap.graph.edges:
        sa, sb = int(node_state[a]), int(node_state[b])
        if linked[sa, sb]:
            covered.add((sa, sb))
            if not roadmap.directed:
                covered.add((sb, sa))
    return {
        "node_purity": float((purity[nodes] * sizes).sum() / max(sizes.sum(), 1)) if len(nodes) else 0.0,
        "states_covered": int(len(np.unique(node_state[nodes]))) if len(nodes) else 0,
        "true_transitions_covered": len(covered),
    }


@dataclass(frozen=True)
class PlanTransitions:
    """Every plan of every case, flattened: plan ``p`` belongs to case ``case[p]`` and runs from
    node ``first[p]`` to ``last[p]``; transition ``t`` of all plans goes ``a[t] -> b[t]`` by action
    id ``u[t]`` (-1: none) in plan ``path[t]``, over one of Connect's shortcuts if ``shortcut[t]``."""

    n_plans: np.ndarray  # (cases,) plans found per case
    truncated: int  # cases whose plans were cut at max_paths
    case: np.ndarray  # (plans,)
    first: np.ndarray
    last: np.ndarray
    a: np.ndarray  # (transitions,)
    b: np.ndarray
    u: np.ndarray
    path: np.ndarray
    shortcut: np.ndarray
    kept: list[dict[str, Any]]  # the first cases' plans, for pictures


def enumerate_plans(roadmap: Roadmap, start_nodes: np.ndarray, goal_nodes: np.ndarray, max_paths: int,
                    truth: Truth, keep_cases: int = 0) -> PlanTransitions:
    """All shortest plans (at most ``max_paths``) of every case, flattened (:class:`PlanTransitions`).
    The edges' action codes are read as action ids once per edge."""
    finder = PathFinder(roadmap)
    dist = finder.distances(start_nodes)  # one compiled breadth-first search per distinct start
    n_plans, truncated = np.zeros(len(start_nodes), np.int64), 0
    plans_of: list[tuple[int, list[int]]] = []  # (case, node path)
    edges: list[tuple[int, int, int]] = []  # (from node, to node, plan)
    kept: list[dict[str, Any]] = []
    for i, (start, goal) in enumerate(zip(np.asarray(start_nodes).tolist(), np.asarray(goal_nodes).tolist())):
        plans = finder.plan(start, goal, max_paths, dist.get(start))
        truncated += plans.truncated
        n_plans[i] = len(plans.paths)
        for path in plans.paths:
            edges += [(a, b, len(plans_of)) for a, b in zip(path, path[1:])]
            plans_of.append((i, path))
        if len(kept) < keep_cases:
            kept.append({"start_node": start, "goal_node": goal, "paths": plans.paths, "actions": plans.actions,
                         "correct": []})
    action_of, on_shortcut = _edge_lookups(roadmap, truth, {(a, b) for a, b, _ in edges})
    columns = np.array(edges, np.int64).reshape(-1, 3)  # from node, to node, plan
    return PlanTransitions(
        n_plans=n_plans, truncated=truncated,
        case=np.array([c for c, _ in plans_of], np.int64),
        first=np.array([p[0] for _, p in plans_of], np.int64),
        last=np.array([p[-1] for _, p in plans_of], np.int64),
        a=columns[:, 0], b=columns[:, 1], path=columns[:, 2],
        u=np.array([action_of[(a, b)] for a, b, _ in edges], np.int64),
        shortcut=np.array([on_shortcut[(a, b)] for a, b, _ in edges], bool),
        kept=kept,
    )


def _edge_lookups(roadmap: Roadmap, truth: Truth, pairs: set[tuple[int, int]]
                  ) -> tuple[dict[tuple[int, int], int], dict[tuple[int, int], bool]]:
    """For each traversed edge: its action's id (-1 if its code names no action) and whether it is a
    shortcut (an undirected roadmap stores an edge under one orientation)."""
    action_of, on_shortcut = {}, {}
    for a, b in pairs:
        code = roadmap.edge_action(a, b)
        uid = None if code is None else truth.action_of_code(code)
        action_of[(a, b)] = -1 if uid is None else uid
        attrs = roadmap.edges.get((a, b)) or roadmap.edges.get((b, a)) or {}
        on_shortcut[(a, b)] = bool(attrs.get("shortcut", False))
    return action_of, on_shortcut


@dataclass(frozen=True)
class PlanVerdicts:
    """Ground truth's verdict on :class:`PlanTransitions`: per transition whether a valid action
    links its nodes' states (``good``) and whether its own action does (``strict``); per plan
    whether it is correct, leniently and strictly."""

    good: np.ndarray
    strict: np.ndarray
    path_ok: np.ndarray
    path_ok_strict: np.ndarray


def judge_plans(plans: PlanTransitions, node_state: np.ndarray, start_states: np.ndarray,
                goal_states: np.ndarray, truth: Truth) -> PlanVerdicts:
    """A plan is correct if its ends are the true start and goal states and every transition is."""
    s, t = node_state[plans.a], node_state[plans.b]
    good = truth.linked[s, t].astype(bool)
    strict = good & (plans.u >= 0) & (truth.table[s, np.maximum(plans.u, 0)] == t)
    n_paths = len(plans.case)
    bad_edges = np.bincount(plans.path, weights=~good, minlength=n_paths)
    bad_actions = np.bincount(plans.path, weights=~strict, minlength=n_paths)
    ends_ok = ((node_state[plans.first] == np.asarray(start_states)[plans.case])
               & (node_state[plans.last] == np.asarray(goal_states)[plans.case])) if n_paths else np.zeros(0, bool)
    return PlanVerdicts(good, strict, ends_ok & (bad_edges == 0), ends_ok & (bad_actions == 0))


def score_cases(
    roadmap: Roadmap,
    node_state: np.ndarray,
    start_nodes: np.ndarray,
    goal_nodes: np.ndarray,
    start_states: np.ndarray,
    goal_states: np.ndarray,
    max_paths: int,
    *,
    truth: Truth,
    keep_cases: int = 0,
) -> tuple[dict[str, float], list[dict]]:
    """Plan every case and score it; returns the metrics and the first ``keep_cases`` cases.

    The paths are enumerated case by case (:func:`enumerate_plans`); their transitions are then
    judged all at once (:func:`judge_plans`).
    """
    plans = enumerate_plans(roadmap, start_nodes, goal_nodes, max_paths, truth, keep_cases)
    verdict = judge_plans(plans, node_state, start_states, goal_states, truth)
    offsets = np.concatenate([[0], np.cumsum(plans.n_plans)])
    for i, k in enumerate(plans.kept):
        k["correct"] = verdict.path_ok[offsets[i]:offsets[i + 1]].tolist()
    n = len(start_nodes)
    solved = np.bincount(plans.case, weights=verdict.path_ok, minlength=n) > 0
    fail = _failure_causes(node_state, start_nodes, goal_nodes, start_states, goal_states, plans.n_plans, solved)
    return {**_plan_metrics(plans, verdict, n), **fail}, plans.kept


def _plan_metrics(plans: PlanTransitions, verdict: PlanVerdicts, n: int) -> dict[str, float]:
    """% any, % all (lenient and strict), % trans., where the transitions run, plans per case."""
    any_ok, all_ok = _per_case(plans.case, verdict.path_ok, plans.n_plans)
    any_strict, all_strict = _per_case(plans.case, verdict.path_ok_strict, plans.n_plans)
    good, strict, trans = verdict.good, verdict.strict, len(plans.u)
    lengths = np.bincount(plans.path, minlength=len(plans.case))  # actions of each plan
    first_plan = offsets_first(plans.n_plans)
    return {
        "pct_any": _share(any_ok, n),
        "pct_all": _share(all_ok, n),
        "pct_any_strict": _share(any_strict, n),
        "pct_all_strict": _share(all_strict, n),
        "pct_trans": _share(good.sum(), trans),
        "pct_trans_strict": _share(strict.sum(), trans),
        # where the plans' transitions run: on Connect's shortcuts, all of them and the wrong ones
        "pct_trans_shortcut": _share(plans.shortcut.sum(), trans),
        "pct_wrong_on_shortcuts": _share((~good & plans.shortcut).sum(), (~good).sum()),
        "plans_per_case": float(plans.n_plans.mean()) if n else 0.0,
        "plans_per_case_std": float(plans.n_plans.std()) if n else 0.0,
        # actions of the (shortest) plans of the cases that have one
        "mean_plan_actions": float(lengths[first_plan].mean()) if len(first_plan) else 0.0,
        "no_path_cases": int((plans.n_plans == 0).sum()),
        "truncated_cases": plans.truncated,
        "n_cases": n,
    }


def _share(count, whole) -> float:
    """``count`` in % of ``whole``; 0 of nothing."""
    return 100.0 * float(count) / whole if whole else 0.0


def offsets_first(n_plans: np.ndarray) -> np.ndarray:
    """The index of each case's first plan, for the cases that have plans."""
    starts = np.concatenate([[0], np.cumsum(n_plans)[:-1]]).astype(np.int64)
    return starts[np.asarray(n_plans) > 0]


def _failure_causes(node_state: np.ndarray, start_nodes: np.ndarray, goal_nodes: np.ndarray,
                    start_states: np.ndarray, goal_states: np.ndarray, n_plans: np.ndarray,
                    solved: np.ndarray) -> dict[str, float]:
    """Why the unsolved cases failed, in % of all cases (with % any they add up to 100):
    ``pct_fail_ends``: the start or the goal image lies nearest a node of another state (the
    latent space or the clustering took it for another state); ``pct_fail_no_path``: both ends
    right (or no node at all), no plan joins them; ``pct_fail_edges``: both ends right, every
    plan crosses a wrong transition."""
    n = len(start_nodes)
    if n == 0:
        return {"pct_fail_ends": 0.0, "pct_fail_no_path": 0.0, "pct_fail_edges": 0.0}
    s, g = np.asarray(start_nodes, np.int64), np.asarray(goal_nodes, np.int64)
    has = (s >= 0) & (g >= 0)
    ends = has & ((node_state[np.where(has, s, 0)] != np.asarray(start_states))
                  | (node_state[np.where(has, g, 0)] != np.asarray(goal_states)))
    no_path = ~ends & (n_plans == 0)
    edges = ~ends & (n_plans > 0) & ~solved
    return {k: 100.0 * float(v.sum()) / n for k, v in
            (("pct_fail_ends", ends), ("pct_fail_no_path", no_path), ("pct_fail_edges", edges))}


def _per_case(case: np.ndarray, path_ok: np.ndarray, n_plans: np.ndarray) -> tuple[int, int]:
    """(cases with some correct plan, cases whose every plan is correct); no plan fails both."""
    ok = np.bincount(case, weights=path_ok, minlength=len(n_plans))
    return int(((n_plans > 0) & (ok > 0)).sum()), int(((n_plans > 0) & (ok == n_plans)).sum())


def score_new_pairs(state1: np.ndarray, state2: np.ndarray) -> dict[str, float]:
    """Augment: # pairs and % pairs (share whose two observations show the same true state). Without
    pairs there is no % pairs: a share of nothing is undefined, not 0, so no run logs one."""
    n = len(state1)
    return {"n_pairs": n, "pct_pairs": 100.0 * float(np.mean(state1 == state2))} if n else {"n_pairs": 0}


def score_shortcuts(node_state: np.ndarray, shortcuts, truth: Truth) -> dict[str, float]:
    """Connect: # edges and % edges (share where the edge's action takes its source's state to its
    target's); no % edges without shortcuts, as for Augment's % pairs."""
    table = truth.table
    ok = [table[node_state[s], u] == node_state[d] for s, d, u in shortcuts]
    return {"n_edges": len(ok), "pct_edges": 100.0 * float(np.mean(ok))} if ok else {"n_edges": 0}


def score_suggestions(suggested: np.ndarray, states: np.ndarray, truth: Truth) -> dict[str, float]:
    """SM against the truly valid actions of each observation's state (micro precision and recall)."""
    valid = truth.table[np.asarray(states)] >= 0  # (n, n_actions)
    sug = np.asarray(suggested, bool)
    tp = float((sug & valid).sum())
    return {"precision": 100.0 * tp / max(sug.sum(), 1), "recall": 100.0 * tp / max(valid.sum(), 1),
            "exact": 100.0 * float((sug == valid).all(1).mean()) if len(sug) else 0.0,
            "mean_suggested": float(sug.sum(1).mean()) if len(sug) else 0.0}
