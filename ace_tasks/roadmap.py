"""The Latent Space Roadmap (paper Sec. III-B; reference section 3): eps-LSR and LSR-v2.

- epsilon = mu_0 + w * sigma_0, from the L1 distances of the similar pairs' latents
  (population std). epsilon <= 0 is an error.
- Covered regions: connected components of the graph "L1 distance < epsilon" over all
  training latents T_z (both latents of every pair) — single linkage cut at epsilon, the
  same partition as DBSCAN(eps, min_samples=1, manhattan). The single-linkage tree is
  computed once per latent set (:class:`LinkageTree`), so cutting it at every w of a
  grid costs almost nothing.
- ``method="v2"`` (the public V2 code, ``lsrv2.py``): average-linkage clustering of T_z under L1
  cut at a distance threshold t (merge when the mean pairwise distance of two clusters <= t).
  The threshold is written t = mu_0 + w * sigma_0 like epsilon, so one grid of w serves both
  methods, and t is the roadmap's distance scale (``Roadmap.epsilon``: LPM-R's reliability,
  Connect's radius): a point within t of a node's members, on average, belongs to it, as a
  point within epsilon of one member joins a single-linkage component.
  :func:`optimise_cut` is V2's label-free c_max optimisation, returning the best evaluated
  cut (V2 returns the last one, a known bug).
- Nodes: one per component, ordered by their smallest member index, placed at the
  centroid of their members.
- Edges: directed evidence per action pair that crosses components, A -> B, with its
  support count and the mean action of that direction rounded to the grid (never
  averaged with B -> A: reference section 7.2). A pair inside one component is a
  self-loop: not added, counted as ``collapsed_pairs``. Nodes without edges are pruned.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import networkx as nx
import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial.distance import pdist


class RoadmapError(ValueError):
    """A roadmap cannot be built from these inputs (e.g. epsilon <= 0)."""


def similar_pair_stats(z1: np.ndarray, z2: np.ndarray, is_action: np.ndarray) -> tuple[float, float]:
    """(mu_0, sigma_0): mean and population std of L1 distances over the similar pairs."""
    sim = ~np.asarray(is_action, bool)
    if not sim.any():
        raise RoadmapError("no similar pairs: mu_0 and sigma_0 (and so epsilon) are undefined")
    d = np.abs(z1[sim] - z2[sim]).sum(axis=1)
    return float(d.mean()), float(d.std())


def epsilon_for(mu0: float, sigma0: float, w: float) -> float:
    eps = mu0 + w * sigma0
    if not eps > 0:
        raise RoadmapError(
            f"epsilon = mu_0 + w * sigma_0 = {mu0:.4g} + {w:g} * {sigma0:.4g} = {eps:.4g} is not positive; "
            "raise w (roadmap.w_grid.start)"
        )
    return eps


def interleave(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pair order: ``a[i]`` at row 2i, ``b[i]`` at row 2i + 1 (latents, images, states)."""
    out = np.empty((2 * len(a), *a.shape[1:]), dtype=np.result_type(a, b))
    out[0::2], out[1::2] = a, b
    return out


def points_of(z1: np.ndarray, z2: np.ndarray) -> np.ndarray:
    """T_z: the latent of O_1 of pair i at index 2i, of O_2 at 2i + 1 (float64)."""
    return interleave(z1, z2).astype(np.float64, copy=False)


def _canonical_labels(raw: np.ndarray) -> np.ndarray:
    """Relabel clusters 0..K-1 in order of their smallest member index."""
    _, first = np.unique(raw, return_index=True)
    order = np.argsort(first)  # clusters by first appearance
    remap = np.empty(raw.max() + 1, dtype=np.int64)
    remap[np.unique(raw)[order]] = np.arange(len(order))
    return remap[raw]


METHODS = {"epsilon": "single", "v2": "average"}  # roadmap.method -> the linkage it cuts


class LinkageTree:
    """Hierarchical clustering of a point set under L1 (single or average linkage); cut it anywhere.

    Single linkage (eps-LSR): :meth:`cut` gives the connected components of "L1 distance < eps".
    Average linkage (LSR-v2): :meth:`cut` gives V2's ``fcluster(t, criterion="distance")``.
    """

    def __init__(self, points: np.ndarray, linkage_method: str = "single"):
        if linkage_method not in ("single", "average"):
            raise RoadmapError(f"unknown linkage {linkage_method!r} (single or average)")
        self.n = len(points)
        self.method = linkage_method
        self._z = linkage(pdist(points, "cityblock"), method=linkage_method) if self.n > 1 else None

    @property
    def heights(self) -> np.ndarray:
        """The merge distances of the tree, ascending (empty for fewer than two points)."""
        return np.zeros(0) if self._z is None else self._z[:, 2]

    def cut(self, eps: float) -> np.ndarray:
        """Clusters at threshold ``eps``, labels 0..K-1 by smallest member."""
        if self._z is None:
            return np.zeros(self.n, dtype=np.int64)
        # fcluster merges at distance <= t; the eps-LSR links only at distance < eps (V2 uses <= t).
        t = np.nextafter(eps, -np.inf) if self.method == "single" else eps
        return _canonical_labels(fcluster(self._z, t=t, criterion="distance"))


def cluster_latents(points: np.ndarray, eps: float) -> np.ndarray:
    """Labels of the connected components of "L1 distance < eps" (one-off; see LinkageTree)."""
    return LinkageTree(points).cut(eps)


@dataclass
class Roadmap:
    """An eps-LSR: clusters of T_z, node centroids and directed edge evidence.

    Attributes:
        epsilon: the neighbourhood threshold used.
        labels: (2N,) component of every latent point of T_z.
        centroids: (K, d) centroid of every component (pruned ones included).
        nodes: ids of the components kept (those with at least one edge).
        edges: (a, b) -> {"count": pairs seen a -> b, "action": rounded mean action (4 ints)}.
        collapsed_pairs: action pairs whose two latents fell in one component.
        graph: the planning graph (undirected view unless built directed), node ids as above.
    """

    epsilon: float
    labels: np.ndarray
    centroids: np.ndarray
    nodes: np.ndarray
    edges: dict[tuple[int, int], dict]
    collapsed_pairs: int
    directed: bool
    graph: nx.Graph = field(repr=False)

    @property
    def n_components(self) -> int:
        return len(self.centroids)

    def edge_action(self, a: int, b: int) -> tuple[int, int, int, int] | None:
        """The action to go a -> b: a -> b evidence, else the reverse of b -> a's (swap pick/place)."""
        if (a, b) in self.edges:
            return self.edges[(a, b)]["action"]
        if not self.directed and (b, a) in self.edges:
            pc, pl, qc, ql = self.edges[(b, a)]["action"]
            return (qc, ql, pc, pl)
        return None

    def diagnostics(self) -> dict[str, float]:
        g = self.graph
        return {
            "epsilon": self.epsilon,
            "n_components": self.n_components,
            "n_nodes": len(self.nodes),
            "n_edges": g.number_of_edges(),
            "n_directed_edges": len(self.edges),
            "collapsed_pairs": self.collapsed_pairs,
            "n_graph_components": (
                nx.number_weakly_connected_components(g) if self.directed else nx.number_connected_components(g)
            )
            if len(g)
            else 0,
        }


def mean_actions(src: np.ndarray, dst: np.ndarray, actions: np.ndarray, high: int = 2) -> dict[tuple[int, int], dict]:
    """Per direction (src -> dst): support count and mean action code, rounded and clipped to
    [0, high] (the task's :meth:`~sim.task.Task.code_high`: box 2, the grid's last cell)."""
    if len(src) == 0:
        return {}
    keys, inverse, counts = np.unique(np.stack([src, dst], 1), axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(keys), 4))
    np.add.at(sums, inverse.ravel(), actions.astype(np.float64))
    means = np.clip(np.rint(sums / counts[:, None]), 0, high).astype(int)
    return {
        (int(a), int(b)): {"count": int(c), "action": tuple(int(v) for v in m)}
        for (a, b), c, m in zip(keys, counts, means)
    }


def build_roadmap(
    points: np.ndarray,
    labels: np.ndarray,
    is_action: np.ndarray,
    action: np.ndarray,
    eps: float,
    directed: bool = False,
    code_high: int = 2,
) -> Roadmap:
    """Assemble nodes and edges from a clustering of T_z.

    Args:
        points: (2N, d) T_z, pair i at rows 2i and 2i + 1 (:func:`points_of`).
        labels: (2N,) component labels from :meth:`LinkageTree.cut` (or :func:`cluster_latents`).
        is_action: (N,) whether pair i is an action pair.
        action: (N, 4) pick/place coordinates of the action pairs.
        eps: the epsilon the labels came from (stored for the record).
        directed: plan on directed evidence only.
        code_high: the largest action coordinate (mean actions are clipped to it).
    """
    k = int(labels.max()) + 1 if len(labels) else 0
    counts = np.bincount(labels, minlength=k).astype(np.float64)
    centroids = np.zeros((k, points.shape[1]))
    np.add.at(centroids, labels, points)
    centroids /= np.maximum(counts, 1)[:, None]

    act = np.nonzero(np.asarray(is_action, bool))[0]
    a, b = labels[2 * act], labels[2 * act + 1]
    cross = a != b
    edges = mean_actions(a[cross], b[cross], np.asarray(action)[act[cross]], code_high)
    graph = nx.DiGraph() if directed else nx.Graph()
    for (u, v), info in edges.items():
        if graph.has_edge(u, v):
            graph[u][v]["count"] += info["count"]
        else:
            graph.add_edge(u, v, count=info["count"])
    nodes = np.array(sorted(graph.nodes), dtype=np.int64)
    return Roadmap(
        epsilon=eps,
        labels=labels,
        centroids=centroids,
        nodes=nodes,
        edges=edges,
        collapsed_pairs=int((~cross).sum()),
        directed=directed,
        graph=graph,
    )


def with_shortcuts(roadmap: Roadmap, shortcuts, codes: np.ndarray) -> Roadmap:
    """A copy of the roadmap with extra edges (src, dst, action_id), e.g. Connect's shortcuts.

    A shortcut edge has no data support (count 0), its own action (``codes[u]``, the task's
    action codes) and ``shortcut: True``.
    """
    codes = np.asarray(codes)
    edges = dict(roadmap.edges)
    graph = roadmap.graph.copy()
    for src, dst, u in shortcuts:
        edges[(int(src), int(dst))] = {"count": 0, "action": tuple(int(v) for v in codes[int(u)]), "shortcut": True}
        if not graph.has_edge(src, dst):
            graph.add_edge(int(src), int(dst), count=0, shortcut=True)
    return Roadmap(epsilon=roadmap.epsilon, labels=roadmap.labels, centroids=roadmap.centroids,
                   nodes=np.array(sorted(graph.nodes), dtype=np.int64), edges=edges,
                   collapsed_pairs=roadmap.collapsed_pairs, directed=roadmap.directed, graph=graph)


def roadmap_arrays(rm: Roadmap) -> dict[str, np.ndarray]:
    """A roadmap as arrays (for the artifact store); :func:`roadmap_from_arrays` inverts it."""
    keys = sorted(rm.edges)
    width = len(next(iter(rm.edges.values()))["action"]) if keys else 4
    edges = np.array([[a, b, rm.edges[(a, b)]["count"], int(rm.edges[(a, b)].get("shortcut", False)),
                       *rm.edges[(a, b)]["action"]] for a, b in keys], dtype=np.int64).reshape(-1, 4 + width)
    return {"labels": rm.labels, "centroids": rm.centroids, "edges": edges,
            "meta": np.array([rm.epsilon, float(rm.directed), float(rm.collapsed_pairs)])}


def roadmap_from_arrays(arrays: dict[str, np.ndarray]) -> Roadmap:
    epsilon, directed, collapsed = (float(v) for v in arrays["meta"])
    graph = nx.DiGraph() if directed else nx.Graph()
    edges: dict[tuple[int, int], dict] = {}
    for a, b, count, shortcut, *action in arrays["edges"].tolist():
        edges[(a, b)] = {"count": count, "action": tuple(action), **({"shortcut": True} if shortcut else {})}
        if graph.has_edge(a, b):
            graph[a][b]["count"] += count
        else:
            graph.add_edge(a, b, count=count, **({"shortcut": True} if shortcut else {}))
    return Roadmap(epsilon=epsilon, labels=np.asarray(arrays["labels"]), centroids=np.asarray(arrays["centroids"]),
                   nodes=np.array(sorted(graph.nodes), dtype=np.int64), edges=edges, collapsed_pairs=int(collapsed),
                   directed=bool(directed), graph=graph)


@dataclass(frozen=True)
class Cut:
    """One evaluation of :func:`optimise_cut`: a threshold, its graph components and edges."""

    threshold: float
    n_graph_components: int
    n_edges: int

    def feasible(self, max_components: int) -> bool:
        return 0 < self.n_graph_components <= max_components


def optimise_cut(tree: LinkageTree, points: np.ndarray, is_action: np.ndarray, action: np.ndarray,
                 max_components: int, bounds: tuple[float, float], max_evals: int = 60) -> tuple[Cut, list[Cut]]:
    """V2's label-free threshold optimisation: most edges with at most ``max_components`` graph
    components, by a bounded scalar minimiser (``minimize_scalar``, method "bounded", as V2).

    Returns (the best evaluated cut, every evaluation in order). The best is the feasible cut
    with the most edges (ties: the smaller threshold), else the one with the fewest components;
    V2 returns the graph of the *last* evaluation instead, which need not be the best.
    """
    from scipy.optimize import minimize_scalar

    lo, hi = bounds
    if not hi > lo:
        raise RoadmapError(f"optimise_cut needs bounds lo < hi, got {bounds}")
    evals: list[Cut] = []

    def objective(t: float) -> float:
        rm = build_roadmap(points, tree.cut(t), is_action, action, t)
        d = rm.diagnostics()
        cut = Cut(float(t), int(d["n_graph_components"]), int(d["n_edges"]))
        evals.append(cut)
        # V2 returns +inf when infeasible; the component count (> 0 > any -edges) is as much worse than
        # every feasible cut but keeps Brent's parabolas finite and points it towards feasibility.
        return -cut.n_edges if cut.feasible(max_components) else float(cut.n_graph_components)

    minimize_scalar(objective, bounds=(lo, hi), method="bounded", options={"maxiter": max_evals, "xatol": 1e-4})
    return best_cut(evals, max_components), evals


def best_cut(evals: list[Cut], max_components: int) -> Cut:
    """The feasible cut with the most edges (then the smaller threshold), else the fewest components."""
    ok = [c for c in evals if c.feasible(max_components)]
    if ok:
        return max(ok, key=lambda c: (c.n_edges, -c.threshold))
    return min(evals, key=lambda c: (c.n_graph_components or np.inf, -c.n_edges, c.threshold))

