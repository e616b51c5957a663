"""Visual action planning on an LSR (paper Sec. III-B; reference section 4.1-4.2).

Start and goal observations map to the node whose centroid is nearest in L1 (encoder
means). Every shortest path by hop count is one plan; the enumeration is capped and the
cut is reported. The action plan reads the edges' actions; the visual plan decodes the
node centroids (done by the caller, which holds the decoder).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import networkx as nx
import numpy as np
from scipy.spatial.distance import cdist

from ace_tasks.roadmap import Roadmap


def nearest_nodes(roadmap: Roadmap, z: np.ndarray) -> np.ndarray:
    """For each latent (M, d), the kept node whose centroid is nearest in L1; -1 if none."""
    if len(roadmap.nodes) == 0:
        return np.full(len(z), -1, dtype=np.int64)
    d = cdist(np.asarray(z, np.float64), roadmap.centroids[roadmap.nodes], "cityblock")  # (M, K)
    return roadmap.nodes[d.argmin(axis=1)]


@dataclass(frozen=True)
class Plans:
    """The plans of one start/goal case: node paths and their action sequences."""

    paths: list[list[int]]
    actions: list[list[tuple[int, int, int, int] | None]]
    truncated: bool


def plan(roadmap: Roadmap, start: int, goal: int, max_paths: int, pred: dict | None = None) -> Plans:
    """All shortest paths start -> goal (at most ``max_paths``); empty if there is none.

    ``pred`` may carry :func:`shortest_path_predecessors` of ``start``, so that many goals
    from one start cost one breadth-first search.
    """
    if start < 0 or goal < 0 or start not in roadmap.graph:
        return Plans([], [], False)
    if start == goal:
        return Plans([[start]], [[]], False)
    if pred is None:
        pred = shortest_path_predecessors(roadmap, start)
    if goal not in pred:
        return Plans([], [], False)
    paths = list(itertools.islice(_paths_back(pred, start, goal), max_paths + 1))
    truncated = len(paths) > max_paths
    paths = paths[:max_paths]
    actions = [[roadmap.edge_action(a, b) for a, b in zip(p, p[1:])] for p in paths]
    return Plans(paths, actions, truncated)


def shortest_path_predecessors(roadmap: Roadmap, start: int) -> dict[int, list[int]]:
    """Breadth-first search from ``start``: every node's predecessors on shortest paths."""
    return nx.predecessor(roadmap.graph, start)


def _paths_back(pred: dict[int, list[int]], start: int, goal: int):
    """Every shortest path start -> goal, walking the predecessor DAG back from the goal."""
    stack = [(goal, [goal])]
    while stack:
        node, suffix = stack.pop()
        if node == start:
            yield suffix[::-1]
            continue
        for p in reversed(pred[node]):
            stack.append((p, suffix + [p]))
