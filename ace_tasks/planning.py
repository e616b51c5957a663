"""Visual action planning on an LSR (paper Sec. III-B; reference section 4.1-4.2).

Start and goal observations map to the node whose centroid is nearest in L1 (encoder
means). Every shortest path by hop count is one plan; the enumeration is capped and the
cut is reported. The action plan reads the edges' actions; the visual plan decodes the
node centroids (done by the caller, which holds the decoder).

Hop distances come from SciPy's compiled graph search, many starts at once; the paths are
then enumerated by walking back from the goal over predecessors one hop closer to the
start (in ascending node order, so the order of the plans is deterministic).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path
from scipy.spatial.distance import cdist

from ace_tasks.roadmap import Roadmap

DISTANCE_ROWS_PER_BATCH = 256  # starts per compiled search: bounds memory at 256 x nodes floats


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


class PathFinder:
    """All shortest paths on one roadmap's graph, for many start/goal cases.

    Build it once per roadmap; :meth:`distances` runs one compiled breadth-first search per
    start (batched), :meth:`plan` enumerates the paths of one case from those distances.
    """

    def __init__(self, roadmap: Roadmap):
        self.roadmap = roadmap
        graph = roadmap.graph
        self.n = max(len(roadmap.centroids), max(graph.nodes, default=-1) + 1)
        edges = np.array(list(graph.edges), dtype=np.int64).reshape(-1, 2)
        src, dst = edges[:, 0], edges[:, 1]
        if not roadmap.directed:
            src, dst = np.concatenate([src, dst]), np.concatenate([dst, src])
        adj = csr_matrix((np.ones(len(src)), (src, dst)), shape=(self.n, self.n))
        adj.sum_duplicates()
        self._adjacency = adj
        into = adj.T.tocsr()  # row v: the nodes with an edge into v
        into.sort_indices()
        idx = into.indices.tolist()
        self._into = [idx[a:b] for a, b in zip(into.indptr[:-1].tolist(), into.indptr[1:].tolist())]

    def distances(self, starts) -> dict[int, np.ndarray]:
        """Hop distance from each start (in the graph) to every node; ``inf`` where unreachable."""
        starts = sorted({int(s) for s in starts if s >= 0 and s in self.roadmap.graph})
        out: dict[int, np.ndarray] = {}
        for i in range(0, len(starts), DISTANCE_ROWS_PER_BATCH):
            batch = starts[i:i + DISTANCE_ROWS_PER_BATCH]
            rows = shortest_path(self._adjacency, directed=self.roadmap.directed, unweighted=True, indices=batch)
            out.update(zip(batch, np.atleast_2d(rows)))
        return out

    def plan(self, start: int, goal: int, max_paths: int, dist: np.ndarray | None = None) -> Plans:
        """All shortest paths start -> goal (at most ``max_paths``); empty if there is none.

        ``dist`` may carry this start's row of :meth:`distances`, so that many goals from one
        start cost one search.
        """
        if start < 0 or goal < 0 or start not in self.roadmap.graph:
            return Plans([], [], False)
        if start == goal:
            return Plans([[start]], [[]], False)
        if dist is None:
            dist = self.distances([start])[start]
        if not np.isfinite(dist[goal]):
            return Plans([], [], False)
        paths: list[list[int]] = []
        for path in self._paths_back(dist, start, goal):
            paths.append(path)
            if len(paths) > max_paths:
                break
        truncated = len(paths) > max_paths
        paths = paths[:max_paths]
        actions = [[self.roadmap.edge_action(a, b) for a, b in zip(p, p[1:])] for p in paths]
        return Plans(paths, actions, truncated)

    def _predecessors(self, dist: np.ndarray, node: int) -> list[int]:
        one_closer = dist[node] - 1
        return [u for u in self._into[node] if dist[u] == one_closer]

    def _paths_back(self, dist: np.ndarray, start: int, goal: int):
        """Every shortest path start -> goal, walking back from the goal one hop at a time."""
        stack = [(goal, [goal])]
        while stack:
            node, suffix = stack.pop()
            if node == start:
                yield suffix[::-1]
                continue
            for p in reversed(self._predecessors(dist, node)):
                stack.append((p, suffix + [p]))


def plan(roadmap: Roadmap, start: int, goal: int, max_paths: int) -> Plans:
    """All shortest paths start -> goal on ``roadmap`` (one case; see :class:`PathFinder` for many)."""
    return PathFinder(roadmap).plan(start, goal, max_paths)
