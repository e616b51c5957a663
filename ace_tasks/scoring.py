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
from functools import cache
from typing import Any

import numpy as np

from ace_tasks.planning import PathFinder
from ace_tasks.roadmap import (
    Roadmap,
    interleave,
)
from sim.task import Task, get_task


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


@cache
def box_truth() -> Truth:
    """The box-stacking task's truth (the default of every scoring function)."""
    return Truth.of(get_task("box_stacking"))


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
                truth: Truth | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Majority true state and purity of every component."""
    n_states = (truth or box_truth()).n_states
    counts = np.bincount(labels * n_states + point_states, minlength=n_components * n_states)
    counts = counts.reshape(n_components, n_states)
    majority = counts.argmax(axis=1)
    sizes = counts.sum(axis=1)
    purity = counts[np.arange(n_components), majority] / np.maximum(sizes, 1)
    return majority, purity


def truth_diagnostics(roadmap: Roadmap, node_state: np.ndarray, purity: np.ndarray,
                      truth: Truth | None = None) -> dict[str, float]:
    """Ground-truth view of a roadmap: purity, states covered, true transitions covered."""
    nodes = roadmap.nodes
    sizes = np.bincount(roadmap.labels, minlength=roadmap.n_components)[nodes]
    linked = (truth or box_truth()).linked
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


def score_cases(
    roadmap: Roadmap,
    node_state: np.ndarray,
    start_nodes: np.ndarray,
    goal_nodes: np.ndarray,
    start_states: np.ndarray,
    goal_states: np.ndarray,
    max_paths: int,
    keep_cases: int = 0,
    truth: Truth | None = None,
) -> tuple[dict[str, float], list[dict]]:
    """Plan every case and score it; returns the metrics and the first ``keep_cases`` cases.

    The paths are enumerated case by case; their transitions are then checked all at once
    (one flat array of edges, each tagged with its path, each path with its case).
    """
    truth = truth or box_truth()
    linked, table = truth.linked, truth.table
    n = len(start_nodes)
    finder = PathFinder(roadmap)
    dist = finder.distances(start_nodes)  # one compiled breadth-first search per distinct start
    edge_a: list[int] = []  # every transition of every plan: from node, to node, action id (-1: none)
    edge_b: list[int] = []
    edge_u: list[int] = []
    edge_path: list[int] = []
    edge_short: list[bool] = []  # the transition is one of Connect's shortcuts
    path_case: list[int] = []
    path_first: list[int] = []
    path_last: list[int] = []
    action_ids: dict[tuple[int, int], int] = {}
    shortcut: dict[tuple[int, int], bool] = {}
    n_plans, truncated = np.zeros(n, np.int64), 0
    kept: list[dict[str, Any]] = []
    for i in range(n):
        start = int(start_nodes[i])
        plans = finder.plan(start, int(goal_nodes[i]), max_paths, dist.get(start))
        truncated += plans.truncated
        n_plans[i] = len(plans.paths)
        for path, acts in zip(plans.paths, plans.actions):
            p = len(path_case)
            path_case.append(i)
            path_first.append(path[0])
            path_last.append(path[-1])
            for a, b, act in zip(path, path[1:], acts):
                u = action_ids.get((a, b))
                if u is None:
                    uid = None if act is None else truth.action_of_code(act)
                    u = action_ids[(a, b)] = -1 if uid is None else uid
                if (a, b) not in shortcut:
                    attrs = roadmap.edges.get((a, b)) or roadmap.edges.get((b, a)) or {}
                    shortcut[(a, b)] = bool(attrs.get("shortcut", False))
                edge_a.append(a)
                edge_b.append(b)
                edge_u.append(u)
                edge_path.append(p)
                edge_short.append(shortcut[(a, b)])
        if len(kept) < keep_cases:
            kept.append({"start_node": start, "goal_node": int(goal_nodes[i]), "paths": plans.paths,
                         "actions": plans.actions, "correct": []})
    s, t = node_state[np.array(edge_a, np.int64)], node_state[np.array(edge_b, np.int64)]
    edge_act = np.array(edge_u, np.int64)
    good = linked[s, t].astype(bool)
    strict = good & (edge_act >= 0) & (table[s, np.maximum(edge_act, 0)] == t)
    case = np.array(path_case, np.int64)
    n_paths = len(case)
    paths = np.array(edge_path, np.int64)
    bad_edges = np.bincount(paths, weights=~good, minlength=n_paths)
    bad_actions = np.bincount(paths, weights=~strict, minlength=n_paths)
    ends_ok = ((node_state[np.array(path_first, np.int64)] == np.asarray(start_states)[case])
               & (node_state[np.array(path_last, np.int64)] == np.asarray(goal_states)[case])
               ) if n_paths else np.zeros(0, bool)
    path_ok = ends_ok & (bad_edges == 0)
    path_ok_strict = ends_ok & (bad_actions == 0)
    any_ok, all_ok = _per_case(case, path_ok, n_plans)
    any_strict, all_strict = _per_case(case, path_ok_strict, n_plans)
    offsets = np.concatenate([[0], np.cumsum(n_plans)])
    for i, k in enumerate(kept):
        k["correct"] = path_ok[offsets[i]:offsets[i + 1]].tolist()
    trans = len(edge_act)
    fail = _failure_causes(node_state, start_nodes, goal_nodes, start_states, goal_states, n_plans,
                           np.bincount(case, weights=path_ok, minlength=n) > 0)
    metrics = {
        "pct_any": 100.0 * any_ok / n if n else 0.0,
        "pct_all": 100.0 * all_ok / n if n else 0.0,
        "pct_any_strict": 100.0 * any_strict / n if n else 0.0,
        "pct_all_strict": 100.0 * all_strict / n if n else 0.0,
        "pct_trans": 100.0 * float(good.sum()) / trans if trans else 0.0,
        "pct_trans_strict": 100.0 * float(strict.sum()) / trans if trans else 0.0,
        # where the plans' transitions run: on Connect's shortcuts, all of them and the wrong ones
        "pct_trans_shortcut": 100.0 * float(np.sum(edge_short)) / trans if trans else 0.0,
        "pct_wrong_on_shortcuts": (100.0 * float((~good & np.array(edge_short, bool)).sum()) / float((~good).sum())
                                   if (~good).any() else 0.0),
        "plans_per_case": float(n_plans.mean()) if n else 0.0,
        "plans_per_case_std": float(n_plans.std()) if n else 0.0,
        "no_path_cases": int((n_plans == 0).sum()),
        "truncated_cases": truncated,
        "n_cases": n,
        **fail,
    }
    return metrics, kept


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


def score_shortcuts(node_state: np.ndarray, shortcuts, truth: Truth | None = None) -> dict[str, float]:
    """Connect: # edges and % edges (share where the edge's action takes its source's state to its
    target's); no % edges without shortcuts, as for Augment's % pairs."""
    table = (truth or box_truth()).table
    ok = [table[node_state[s], u] == node_state[d] for s, d, u in shortcuts]
    return {"n_edges": len(ok), "pct_edges": 100.0 * float(np.mean(ok))} if ok else {"n_edges": 0}


def score_suggestions(suggested: np.ndarray, states: np.ndarray, truth: Truth | None = None) -> dict[str, float]:
    """SM against the truly valid actions of each observation's state (micro precision and recall)."""
    valid = (truth or box_truth()).table[np.asarray(states)] >= 0  # (n, n_actions)
    sug = np.asarray(suggested, bool)
    tp = float((sug & valid).sum())
    return {"precision": 100.0 * tp / max(sug.sum(), 1), "recall": 100.0 * tp / max(valid.sum(), 1),
            "exact": 100.0 * float((sug == valid).all(1).mean()) if len(sug) else 0.0,
            "mean_suggested": float(sug.sum(1).mean()) if len(sug) else 0.0}
