"""The grid of roadmaps (ace_tasks/grid.py), LSR-v2's clustering and cut optimisation
(ace_tasks/roadmap.py) and the label-free selection rules (ace_tasks/selection.py)."""

import itertools

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from ace_tasks import selection
from ace_tasks.grid import HEADLINE, choose_w, evaluate_grid, example_plans, headline_metrics
from ace_tasks.roadmap import Cut, LinkageTree, best_cut, build_roadmap, optimise_cut, points_of
from ace_tasks.scoring import EvalPairs, Truth
from configs.schema import RoadmapConfig, SelectionConfig
from sim.task import get_task
from tests.ace_tasks.test_scoring import S0, S2, S4, U01, U12, hand_roadmap

BOX = get_task("box_stacking", None)
BOX_TRUTH = Truth.of(BOX)


def roadmap_cfg(**selection_kw) -> RoadmapConfig:
    return RoadmapConfig(selection=SelectionConfig(**selection_kw))


def test_choose_w():
    rows = [
        {"w": -0.5, "n_graph_components": 40, "n_edges": 900, "test_pct_any": 50, "test_pct_all": 40, "val_pct_any": 45,
         "val_pct_all": 40},
        {"w": 0.0, "n_graph_components": 15, "n_edges": 700, "test_pct_any": 70, "test_pct_all": 60, "val_pct_any": 72,
         "val_pct_all": 60},
        {"w": 0.5, "n_graph_components": 3, "n_edges": 400, "test_pct_any": 80, "test_pct_all": 70, "val_pct_any": 60,
         "val_pct_all": 50},
        {"w": -0.9, "epsilon": -1.0, "skipped": "epsilon <= 0"},
    ]
    cmax = roadmap_cfg(rule="cmax", max_components=20)
    assert choose_w(rows, cmax) == {"label_free": 0.0, "validation": 0.0, "test_best": 0.5}
    assert choose_w(rows, roadmap_cfg(rule="cmax", max_components=2))["label_free"] == 0.5  # none: fewest


def test_connect_rule_chooses_only_where_connect_adds_shortcuts():
    rows = [{"w": 0.0, "n_graph_components": 30, "n_edges": 900, "sel_lcc_share": 0.85},
            {"w": 0.5, "n_graph_components": 8, "n_edges": 700, "sel_lcc_share": 0.95}]
    sel = roadmap_cfg().selection  # the frozen rule (fifth study): cmax 10 everywhere
    assert (sel.rule, sel.max_components, sel.connect_rule, sel.lcc_share) == ("cmax", 10, None, 0.8)
    assert choose_w(rows, roadmap_cfg(), connected=True)["label_free"] == 0.5  # `rule` everywhere
    per_framework = roadmap_cfg(connect_rule="lcc")  # the fourth study's: lcc 0.8 where Connect runs
    assert choose_w(rows, per_framework)["label_free"] == 0.5
    assert choose_w(rows, per_framework, connected=True)["label_free"] == 0.0


def test_example_plans_carry_the_path_latents_actions_and_verdict():

    rm, ns = hand_roadmap()
    holdout_z = np.array([[0.1, 0.0], [20.2, 0.0], [30.0, 0.0]])  # near nodes 0, 2 and 3
    holdout_states = np.array([S0, S2, S4])
    pairs = EvalPairs(np.array([0, 1]), np.array([1, 2]), np.array([], int), np.array([], int))
    plans = example_plans(rm, ns, holdout_z, holdout_states, pairs, max_paths=10, n=2, truth=BOX_TRUTH)
    assert [(p["start"], p["goal"]) for p in plans] == [(0, 1), (1, 2)]
    assert plans[0]["path"] == [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]  # nodes 0-1-2, their centroids
    assert plans[0]["actions"] == [list(U01), list(U12)] and plans[0]["correct"] is True
    assert plans[1]["correct"] is False  # 2-1-0-3 ends in S4, but 0 -> 3 is no single action


def test_headline_metrics_report_the_label_free_row_and_the_diagnostics_beside_it():

    def row(w, any_):
        r = {"w": w, "epsilon": 1 + w, "n_nodes": 5, "n_edges": 7, "node_purity": 0.9, "states_covered": 4,
             "true_transitions_covered": 3, "collapsed_pairs": 0, "n_graph_components": 2}
        return r | {f"test_{k}": 0.0 for k in HEADLINE} | {"test_pct_any": any_}

    res = {"rows": [row(-0.5, 40.0), row(0.0, 60.0), {"w": -2.0, "skipped": "epsilon <= 0"}],
           "choices": {"label_free": -0.5, "validation": 0.0, "test_best": None}}
    m = headline_metrics(res)
    assert m["eval/w"] == -0.5 and m["eval/pct_any"] == 40.0 and m["eval_val/pct_any"] == 60.0
    assert m["eval/lsr_n_graph_components"] == 2 and not any(k.startswith("eval_testbest") for k in m)
    assert "eval/val_pairs_pct_any" not in m  # no validation pairs scored: none reported
    res["rows"][0] |= {"val_pct_any": 35.0, "val_pct_all": 20.0}
    res["rows"][1] |= {"val_pct_any": 70.0, "val_pct_all": 50.0}
    m = headline_metrics(res)  # the validation pairs' scores at the headline w, not at the validation-best one
    assert (m["eval/val_pairs_pct_any"], m["eval/val_pairs_pct_all"]) == (35.0, 20.0)
    assert "eval_val/val_pairs_pct_any" not in m
    res["rows"][0] |= {"connect_n_edges": 0}  # Connect found nothing: the row has no % edges ...
    res["rows"][1] |= {"connect_n_edges": 3, "connect_pct_edges": 100.0}
    m = headline_metrics(res)
    assert m["connect/n_edges"] == 0 and m["eval/connect_n_edges"] == 0 and m["eval_val/connect_pct_edges"] == 100.0
    assert "connect/pct_edges" not in m and "eval/connect_pct_edges" not in m  # ... and the run logs none, not 0


# --- LSR-v2: average linkage and V2's cut optimisation -------------------------------------


def test_average_linkage_on_a_hand_made_line():
    # 0, 1 | 10, 11 | 30 on a line: pairs merge at 1; the two pairs at mean distance
    # (10 + 11 + 9 + 10) / 4 = 10; the four with 30 at (30 + 29 + 20 + 19) / 4 = 24.5.
    pts = np.array([[0.0], [1.0], [10.0], [11.0], [30.0]])
    v2 = LinkageTree(pts, "average")
    assert v2.heights.tolist() == [1.0, 1.0, 10.0, 24.5]
    assert v2.cut(5.0).tolist() == [0, 0, 1, 1, 2]
    assert v2.cut(9.5).tolist() == [0, 0, 1, 1, 2]
    assert v2.cut(15.0).tolist() == [0, 0, 0, 0, 1]
    assert v2.cut(10.0).tolist() == [0, 0, 0, 0, 1]  # V2's fcluster merges at distance <= t
    assert LinkageTree(pts, "single").cut(9.5).tolist() == [0, 0, 0, 0, 1]  # single linkage chains at 9
    with pytest.raises(ValueError, match="unknown linkage"):
        LinkageTree(pts, "ward")


def naive_average_linkage(points: np.ndarray, t: float) -> set[frozenset[int]]:
    """UPGMA by hand: merge the two clusters of smallest mean pairwise L1 distance while it is <= t."""
    d = cdist(points, points, "cityblock")
    clusters = [[i] for i in range(len(points))]
    while len(clusters) > 1:
        (a, b), dist = min((((a, b), d[np.ix_(clusters[a], clusters[b])].mean())
                            for a, b in itertools.combinations(range(len(clusters)), 2)), key=lambda x: x[1])
        if dist > t:
            break
        clusters[a] = clusters[a] + clusters[b]
        del clusters[b]
    return {frozenset(c) for c in clusters}


def test_average_linkage_equals_a_naive_upgma_on_random_points():
    rng = np.random.default_rng(3)
    for trial in range(3):
        pts = rng.normal(size=(40, 3)) + rng.integers(0, 4, size=(40, 1)) * 4.0  # a few blobs
        labels_at = LinkageTree(pts, "average").cut
        for t in (0.5, 1.5, 3.0, 6.0, 20.0):
            labels = labels_at(t)
            ours = {frozenset(np.nonzero(labels == k)[0].tolist()) for k in np.unique(labels)}
            assert ours == naive_average_linkage(pts, t), (trial, t)


def random_pairs(seed: int, n: int = 120):
    rng = np.random.default_rng(seed)
    centres = rng.uniform(0, 20, size=(15, 2))
    s1 = rng.integers(0, 15, n)
    s2 = np.where(rng.random(n) < 0.6, rng.integers(0, 15, n), s1)
    z1 = centres[s1] + rng.normal(0, 0.4, (n, 2))
    z2 = centres[s2] + rng.normal(0, 0.4, (n, 2))
    is_action = s1 != s2
    action = np.array([U01 if a else (0, 0, 0, 0) for a in is_action])
    return points_of(z1, z2), is_action, action


def test_best_cut_is_the_best_evaluation_not_the_last():
    evals = [Cut(1.0, 30, 500), Cut(2.0, 12, 420), Cut(1.5, 18, 460), Cut(3.0, 4, 300)]
    assert best_cut(evals, 20) == Cut(1.5, 18, 460)  # V2 would return the last, Cut(3.0, ...)
    assert best_cut(evals, 2) == Cut(3.0, 4, 300)  # none feasible: the fewest components
    assert best_cut([Cut(2.0, 5, 100), Cut(1.0, 5, 100)], 20).threshold == 1.0  # a tie: the smaller threshold


def test_the_c_max_optimisation_returns_its_best_evaluated_cut():
    for seed in range(4):
        pts, is_action, action = random_pairs(seed)
        tree = LinkageTree(pts, "average")
        best, evals = optimise_cut(tree, pts, is_action, action, max_components=3, bounds=(0.1, 30.0))
        assert len(evals) > 3 and best in evals and best.feasible(3)
        assert best.n_edges == max(c.n_edges for c in evals if c.feasible(3))
        rm = build_roadmap(pts, tree.cut(best.threshold), is_action, action, best.threshold)
        assert (rm.diagnostics()["n_edges"], rm.diagnostics()["n_graph_components"]) == (best.n_edges,
                                                                                        best.n_graph_components)
    with pytest.raises(ValueError, match="lo < hi"):
        optimise_cut(tree, pts, is_action, action, 3, (2.0, 1.0))


# --- the label-free selection rules ---------------------------------------------------------


def test_lcc_share_counts_the_points_of_the_largest_component():
    rm, _ = hand_roadmap()  # nodes 0-1-2, 0-3, 2-4: one component holding every point
    assert selection.lcc_share(rm) == 1.0
    z1 = np.array([[0.0, 0], [10, 0], [50, 0]])
    z2 = np.array([[10.0, 0], [0, 0], [60, 0]])
    labels = np.array([0, 1, 1, 0, 2, 3])  # 0-1 twice (4 points), 2-3 once (2 points)
    two = build_roadmap(points_of(z1, z2), labels, np.ones(3, bool), np.array([U01, U01, U12]), 1.0)
    assert selection.lcc_share(two) == pytest.approx(4 / 6)


def test_held_out_pairs_score_one_node_for_similar_and_an_edge_with_their_action():
    rm, _ = hand_roadmap()  # node n at (10 n, 0); 0-1 carries U01, 1-2 U12
    z1 = np.array([[0.2, 0], [0.1, 0], [10.1, 0], [0.0, 0], [19.8, 0]])
    z2 = np.array([[0.3, 0], [20.0, 0], [19.9, 0], [10.2, 0], [10.1, 0]])
    is_action = np.array([False, False, True, True, True])
    action = np.array([(0, 0, 0, 0), (0, 0, 0, 0), U12, U12, (1, 1, 0, 1)])
    similar, act = selection.heldout_rates(rm, z1, z2, is_action, action)
    assert similar == 0.5  # pair 0 on node 0; pair 1 on nodes 0 and 2
    assert act == pytest.approx(1 / 3)  # 1 -> 2 with U12: yes; 0 -> 1 carries U01; 2 -> 1 carries (2, 1, 1, 1)


def test_split_pairs_is_seeded_disjoint_and_complete():
    a, b = selection.split_pairs(100, 0.2, 0), selection.split_pairs(100, 0.2, 0)
    assert np.array_equal(a.held, b.held) and len(a.held) == 20 and len(a.fit) == 80
    assert sorted(np.concatenate([a.fit, a.held]).tolist()) == list(range(100))
    assert not np.array_equal(a.held, selection.split_pairs(100, 0.2, 1).held)


def test_partition_agreement_ignores_noise_and_is_one_for_the_same_partition():
    ref = np.array([0, 0, 1, 1, -1, 2, 2])
    assert selection.partition_agreement(np.array([5, 5, 7, 7, 0, 9, 9]), ref) == pytest.approx(1.0)
    assert selection.partition_agreement(np.array([0, 1, 0, 1, 0, 0, 1]), ref) < 0.2


def test_each_rule_picks_from_hand_made_rows():
    def row(w, comps, edges, lcc, ami, hs, ha):
        return {"w": w, "n_graph_components": comps, "n_edges": edges, "sel_lcc_share": lcc,
                "sel_hdbscan_ami_10": ami, "sel_heldout_similar": hs, "sel_heldout_action": ha}

    rows = [row(0.0, 60, 900, 0.40, 0.3, 0.5, 0.6), row(0.5, 30, 800, 0.85, 0.6, 0.8, 0.5),
            row(1.0, 10, 600, 0.97, 0.5, 0.9, 0.2), {"w": -1.0, "skipped": "threshold <= 0"}]
    assert selection.choose(rows, "cmax", 20) == 1.0 and selection.choose(rows, "cmax", 40) == 0.5
    assert selection.choose(rows, "lcc", 0.8) == 0.5 and selection.choose(rows, "lcc", 0.99) == 1.0  # none: most
    assert selection.choose(rows, "hdbscan", 10) == 0.5
    assert selection.choose(rows, "heldout", 0.5) == 0.5  # 0.55, 0.65, 0.55
    assert selection.choose(rows, "heldout", 1.0) == 0.0 and selection.choose(rows, "heldout", 0.0) == 1.0
    assert selection.choose([rows[-1]], "lcc", 0.9) is None
    with pytest.raises(ValueError, match="unknown selection rule"):
        selection.choose(rows, "oracle", 1)
    picks = selection.candidates(rows, ("cmax",))
    assert set(picks) == {f"{r}:{c:g}" for r in ("cmax", "lcc") for c in selection.CANDIDATES[r]}


def test_before_shortcuts_cmax_and_lcc_read_the_roadmaps_own_counts():
    """With Connect, a row carries the counts before the shortcuts (``base_*``): shortcuts join the
    fragments early, so cmax 10 counted with them picks a smaller w than counted without them."""
    def row(w, comps, edges, lcc, base_comps, base_edges, base_lcc):
        return {"w": w, "n_graph_components": comps, "n_edges": edges, "sel_lcc_share": lcc,
                "base_n_graph_components": base_comps, "base_n_edges": base_edges, "base_sel_lcc_share": base_lcc}

    rows = [row(0.0, 8, 900, 0.90, 40, 850, 0.50), row(0.5, 5, 800, 0.95, 9, 780, 0.85),
            row(1.0, 3, 600, 0.99, 4, 590, 0.97), {"w": -1.0, "skipped": "threshold <= 0"}]
    assert selection.choose(rows, "cmax", 10) == 0.0
    assert selection.choose(rows, "cmax", 10, before_shortcuts=True) == 0.5
    assert selection.choose(rows, "lcc", 0.8) == 0.0
    assert selection.choose(rows, "lcc", 0.8, before_shortcuts=True) == 0.5
    assert selection.base_view(rows[0])["n_graph_components"] == 40 and rows[0]["n_graph_components"] == 8
    plain = [{k: v for k, v in r.items() if not k.startswith("base_")} for r in rows]  # no Connect: the same rule
    assert selection.choose(plain, "cmax", 10, before_shortcuts=True) == selection.choose(plain, "cmax", 10)
    assert choose_w(rows, roadmap_cfg(before_shortcuts=True))["label_free"] == 0.5
    picks = selection.candidates(rows, ("cmax",))
    assert picks["cmax:10"] == 0.0 and picks["cmax-base:10"] == 0.5 and picks["lcc-base:0.8"] == 0.5
    assert not any("-base" in c for c in selection.candidates(plain, ("cmax",)))


def cloud_latents(seed: int, n_bridges: int = 6, spacing: float = 2.0):
    """Latents from a real pair plan (sim.collection.plan_pairs): every state a tight cloud in
    16-d; ``n_bridges`` chains of glitched observations (similar pairs) each joining two states
    that no action links, spaced ``spacing`` apart: single linkage chains the two once epsilon
    passes the spacing, long after the clouds are whole."""
    from configs.schema import DatasetConfig
    from sim.box.state import ACTIONS, N_STATES, transition_table
    from sim.collection import plan_pairs

    table = transition_table()
    is_action, s1, aid = plan_pairs(DatasetConfig(n_pairs=1500), BOX)
    s2 = np.where(is_action, table[s1, np.maximum(aid, 0)], s1)
    action = np.array([ACTIONS[u] if u >= 0 else (-1, -1, -1, -1) for u in aid])
    rng = np.random.default_rng(seed)
    centres = rng.normal(0, 1.0, (N_STATES, 16))
    z1 = centres[s1] + rng.normal(0, 0.08, (len(s1), 16))
    z2 = centres[s2] + rng.normal(0, 0.08, (len(s2), 16))
    bridge, bridge_states = [], []
    while len(bridge_states) < n_bridges:
        a, b = (int(x) for x in rng.integers(N_STATES, size=2))
        if a == b or (table[a] == b).any():
            continue
        n = int(np.ceil(np.abs(centres[a] - centres[b]).sum() / spacing))
        bridge += [centres[a] + (centres[b] - centres[a]) * k / n for k in range(1, n)]
        bridge_states.append([a if k < n / 2 else b for k in range(1, n)])
    p, st = np.array(bridge), np.concatenate(bridge_states)
    hold = rng.integers(0, N_STATES, 600)
    return (np.concatenate([z1, p]), np.concatenate([z2, p + rng.normal(0, 0.01, p.shape)]),
            np.concatenate([is_action, np.zeros(len(p), bool)]), np.concatenate([action, np.full((len(p), 4), -1)]),
            np.concatenate([s1, st]), np.concatenate([s2, st]), centres[hold] + rng.normal(0, 0.08, (600, 16)), hold)


@pytest.mark.parametrize("method", ["epsilon", "v2"])
def test_the_frozen_rule_stops_before_a_planted_bridge_chains_states(method):
    from ace_tasks.roadmap import similar_pair_stats
    from ace_tasks.scoring import point_states, sample_eval_pairs
    from configs.schema import WGrid

    z1, z2, is_action, action, s1, s2, hz, hs = cloud_latents(seed=0)
    mu0, sigma0 = similar_pair_stats(z1, z2, is_action)
    cfg = RoadmapConfig(method=method, w_grid=WGrid(start=-1.5, stop=6.0, step=0.25),
                        v2_grid={"start": -1.5, "stop": 6.0, "step": 0.25})
    assert (cfg.selection.rule, cfg.selection.max_components) == ("cmax", 10)  # the frozen rule
    res = evaluate_grid(points_of(z1, z2), point_states(s1, s2), is_action, action, mu0, sigma0, hz, hs,
                        sample_eval_pairs(len(hz), 0, 300, seed=1), cfg, max_paths=100, task=BOX)
    rows = {r["w"]: r for r in res["rows"] if "skipped" not in r}
    pick = rows[res["choices"]["label_free"]]
    # The rule as defined: the most edges among the roadmaps with at most 10 graph components.
    ok = [r for r in rows.values() if 0 < r["n_graph_components"] <= 10]
    assert pick["n_edges"] == max(r["n_edges"] for r in ok) and pick["n_graph_components"] <= 10
    assert pick["node_purity"] == 1.0  # no state chained to another at the chosen w ...
    best = max(r["val_pct_any"] for r in rows.values())
    # ... and planning close to the best of the grid (measured: epsilon 99.0, v2 97.3, best 99.7)
    assert pick["val_pct_any"] >= best - 3.0
    if method == "epsilon":  # single linkage does chain the bridged states further up the grid
        assert rows[max(rows)]["node_purity"] < 1.0 and rows[max(rows)]["val_pct_any"] < best
    else:  # average linkage resists the bridges: the reason it is the default (docs/selection.md)
        assert rows[max(rows)]["node_purity"] == 1.0


def test_the_projection_draws_every_kept_node_and_tells_shortcuts_from_data_edges():
    from ace_tasks import plots
    from ace_tasks.grid import projection
    from ace_tasks.roadmap import with_shortcuts

    rm, _ = hand_roadmap()
    with_cut = with_shortcuts(rm, [(1, 3, 0)], BOX.codes())
    pic = projection(with_cut, [(1, 3, 0)])
    assert len(pic["xy"]) == 5 and len(pic["edges"]) == 4 and len(pic["shortcuts"]) == 1
    index = {int(n): i for i, n in enumerate(with_cut.nodes)}
    assert pic["shortcuts"] == [[index[1], index[3]]]
    png = plots.roadmap_projection_png(pic["xy"], pic["edges"], pic["shortcuts"], "t")
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_grid_counts_the_roadmap_before_connects_shortcuts():
    """A Connect that chains every node to the next makes the planning graph one piece at every w;
    the rows' ``base_*`` counts are those of the same grid without Connect, and with
    ``before_shortcuts`` the label-free w is the one chosen without Connect."""
    from ace_tasks.connect import Shortcut
    from ace_tasks.roadmap import similar_pair_stats
    from ace_tasks.scoring import point_states, sample_eval_pairs

    z1, z2, is_action, action, s1, s2, hz, hs = cloud_latents(seed=1)
    mu0, sigma0 = similar_pair_stats(z1, z2, is_action)

    def chain(rm):
        return [Shortcut(int(a), int(b), 0) for a, b in zip(rm.nodes[:-1], rm.nodes[1:]) if not rm.graph.has_edge(a, b)]

    def grid(connect, **sel):  # cmax with and without Connect unless told otherwise
        sel = {"connect_rule": None, **sel}
        cfg = RoadmapConfig(v2_grid={"start": -1.0, "stop": 3.0, "step": 0.5}, selection=SelectionConfig(**sel))
        return evaluate_grid(points_of(z1, z2), point_states(s1, s2), is_action, action, mu0, sigma0, hz, hs,
                             sample_eval_pairs(len(hz), 0, 100, seed=1), cfg, max_paths=20, task=BOX,
                             connect=connect)

    plain, joined = grid(None), grid(chain, before_shortcuts=True)
    rows = {r["w"]: r for r in plain["rows"] if "skipped" not in r}
    assert len(rows) >= 5
    for r in joined["rows"]:
        if "skipped" in r:
            continue
        assert r["n_graph_components"] == 1  # the chain joins everything
        base = rows[r["w"]]
        assert (r["base_n_graph_components"], r["base_n_edges"]) == (base["n_graph_components"], base["n_edges"])
        assert r["base_sel_lcc_share"] == base["sel_lcc_share"] and r["n_edges"] > base["n_edges"]
    assert joined["choices"]["label_free"] == plain["choices"]["label_free"]
    # Counting the chain, every w qualifies and cmax takes the most edges: a fragmented roadmap
    # (measured: w = -0.5, 671 components before the chain, against 0.62 with 9).
    counted = grid(chain)["choices"]["label_free"]
    assert counted < joined["choices"]["label_free"] and rows[counted]["n_graph_components"] > 10
    assert not any(k.startswith("base_") for r in plain["rows"] for k in r)
    # A rule of its own where Connect runs: its features are measured and it makes the choice.
    own = grid(chain, connect_rule="hdbscan")
    assert own["choices"]["label_free"] == own["candidates"]["hdbscan:10"]
    assert all("sel_hdbscan_ami_10" in r for r in own["rows"] if "skipped" not in r)
