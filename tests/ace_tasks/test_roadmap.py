import numpy as np
import pytest

from ace_tasks.roadmap import (
    LinkageTree,
    RoadmapError,
    build_roadmap,
    cluster_latents,
    epsilon_for,
    mean_actions,
    points_of,
    similar_pair_stats,
)


def naive_components(points: np.ndarray, eps: float) -> np.ndarray:
    """IROS's point-by-point growth of components (strict < eps), for comparison."""
    n = len(points)
    labels = np.full(n, -1)
    k = 0
    for seed in range(n):
        if labels[seed] >= 0:
            continue
        labels[seed] = k
        frontier = [seed]
        while frontier:
            i = frontier.pop()
            for j in range(n):
                if labels[j] < 0 and np.abs(points[i] - points[j]).sum() < eps:
                    labels[j] = k
                    frontier.append(j)
        k += 1
    return labels


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    pairs_a = {(x, y) for x, y in zip(a, b)}
    return len(pairs_a) == len(set(a)) == len(set(b))


def test_clustering_equals_naive_pairwise_on_random_data():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(300, 4))
    tree = LinkageTree(pts)
    for eps in (0.5, 1.0, 1.5, 2.5):
        fast = tree.cut(eps)
        slow = naive_components(pts, eps)
        assert same_partition(fast, slow)
        assert np.array_equal(fast, slow)  # also the same numbering: by smallest member index


def test_strict_threshold():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
    assert cluster_latents(pts, 1.0).tolist() == [0, 1, 2]  # distance exactly eps: not linked
    assert cluster_latents(pts, 1.0001).tolist() == [0, 0, 1]


def test_epsilon_from_similar_pairs():
    z1 = np.array([[0.0, 0.0], [0.0, 0.0], [5.0, 5.0], [1.0, 1.0]])
    z2 = np.array([[1.0, 0.0], [1.0, 2.0], [0.0, 0.0], [1.0, 1.0]])
    is_action = np.array([False, False, True, False])
    mu0, sigma0 = similar_pair_stats(z1, z2, is_action)  # L1 distances 1, 3, 0
    assert mu0 == pytest.approx(4 / 3)
    assert sigma0 == pytest.approx(np.std([1, 3, 0]))
    assert epsilon_for(mu0, sigma0, 0.5) == pytest.approx(4 / 3 + 0.5 * np.std([1, 3, 0]))
    with pytest.raises(RoadmapError, match="not positive"):
        epsilon_for(1.0, 1.0, -1.0)
    with pytest.raises(RoadmapError, match="no similar pairs"):
        similar_pair_stats(z1, z2, np.ones(4, bool))


def blobs():
    """Three blobs A (0), B (10), C (20) on a line; pairs: A->B x2, B->C, A->A (collapsed), C~C similar."""
    rng = np.random.default_rng(1)
    centre = {"A": 0.0, "B": 10.0, "C": 20.0, "D": 40.0}

    def p(name):
        return np.array([centre[name], 0.0]) + rng.uniform(-0.2, 0.2, 2)

    spec = [
        ("A", "B", (0, 0, 1, 0)),
        ("A", "B", (0, 0, 1, 1)),
        ("B", "C", (1, 0, 2, 0)),
        ("A", "A", (0, 0, 2, 0)),
        ("C", "C", None),
        ("D", "D", None),  # an isolated state: pruned
    ]
    z1 = np.stack([p(a) for a, _, _ in spec])
    z2 = np.stack([p(b) for _, b, _ in spec])
    is_action = np.array([u is not None for _, _, u in spec])
    action = np.array([u if u is not None else (-1, -1, -1, -1) for _, _, u in spec])
    return z1, z2, is_action, action


def test_roadmap_on_blobs_has_the_known_nodes_edges_and_actions():
    z1, z2, is_action, action = blobs()
    pts = points_of(z1, z2)
    labels = cluster_latents(pts, 2.0)
    rm = build_roadmap(pts, labels, is_action, action, 2.0)
    A, B, C, D = labels[0], labels[1], labels[5], labels[10]
    assert (A, B, C, D) == (0, 1, 2, 3) and rm.n_components == 4
    assert sorted(rm.nodes.tolist()) == [A, B, C]  # D has no edge: pruned
    assert set(rm.edges) == {(A, B), (B, C)}
    assert rm.edges[(A, B)]["count"] == 2
    assert rm.edges[(A, B)]["action"] == (0, 0, 1, 0)  # mean of (0,0,1,0),(0,0,1,1) = (0,0,1,.5) -> rint
    assert rm.edges[(B, C)] == {"count": 1, "action": (1, 0, 2, 0)}
    assert rm.collapsed_pairs == 1
    assert rm.graph.number_of_edges() == 2
    assert np.allclose(rm.centroids[B], [10.0, 0.0], atol=0.25)
    # undirected view: B -> A uses the reverse of A -> B's action
    assert rm.edge_action(B, A) == (1, 0, 0, 0)
    d = rm.diagnostics()
    assert d["n_nodes"] == 3 and d["n_edges"] == 2 and d["n_graph_components"] == 1


def test_directed_roadmap_keeps_directions_apart():
    z1, z2, is_action, action = blobs()
    pts = points_of(z1, z2)
    rm = build_roadmap(pts, cluster_latents(pts, 2.0), is_action, action, 2.0, directed=True)
    assert rm.graph.has_edge(0, 1) and not rm.graph.has_edge(1, 0)
    assert rm.edge_action(1, 0) is None


def test_mean_actions_never_mix_directions():
    src = np.array([0, 1, 0])
    dst = np.array([1, 0, 1])
    acts = np.array([(0, 0, 1, 0), (1, 0, 0, 0), (0, 0, 1, 0)])
    e = mean_actions(src, dst, acts)
    assert e == {(0, 1): {"count": 2, "action": (0, 0, 1, 0)}, (1, 0): {"count": 1, "action": (1, 0, 0, 0)}}
