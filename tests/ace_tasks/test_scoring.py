import numpy as np
import pytest

from ace_tasks.planning import nearest_nodes, plan
from ace_tasks.roadmap import build_roadmap, points_of
from ace_tasks.scoring import (
    Truth,
    node_states,
    point_states,
    sample_eval_pairs,
    score_cases,
    truth_diagnostics,
)
from sim.box.state import STATES, Action, BoxState
from sim.task import get_task

BOX_TRUTH = Truth.of(get_task("box_stacking", None))
BOX_CODES = get_task("box_stacking", None).codes()


def st(*cols) -> int:
    return BoxState(tuple(tuple(c) for c in cols)).index


# A chain of true states: S0 -(u01)-> S1 -(u12)-> S2; S3 and S4 one move from none of them.
S0 = st((0, 1), (2,), (3,))
S1 = st((0,), (2, 1), (3,))  # box 1 from column 0 to column 1
S2 = st((0,), (2,), (3, 1))  # box 1 from column 1 to column 2
S3 = st((3, 2, 1), (0,), ())
S4 = st((0,), (1,), (3, 2))  # two moves away from S0
U01, U12 = Action(0, 1, 1, 1), Action(1, 1, 2, 1)
assert STATES[S0].apply(U01).index == S1 and STATES[S1].apply(U12).index == S2


def hand_roadmap(wrong_action=False):
    """Nodes 0,1,2 (states S0,S1,S2) in a chain, node 3 (S4) linked to 0, node 4 (S3) to 2."""
    z = {n: np.array([10.0 * n, 0.0]) for n in range(5)}
    spec = [(0, 1, U01), (1, 2, (1, 1, 0, 0) if wrong_action else U12), (0, 3, U01), (2, 4, U01)]
    z1 = np.stack([z[a] for a, _, _ in spec])
    z2 = np.stack([z[b] for _, b, _ in spec])
    pts = points_of(z1, z2)
    labels = np.array([x for a, b, _ in spec for x in (a, b)])
    rm = build_roadmap(pts, labels, np.ones(len(spec), bool), np.array([u for *_, u in spec]), 1.0)
    node_state = np.array([S0, S1, S2, S4, S3])
    return rm, node_state


def test_scores_on_a_hand_built_graph():
    rm, ns = hand_roadmap()
    cases = [  # (start node, goal node, true start state, true goal state)
        (0, 2, S0, S2),  # 0-1-2 correct, 2 transitions
        (0, 3, S0, S4),  # 0-3: S0 -> S4 is no single action: wrong transition
        (1, 1, S1, S1),  # zero-length, correct
        (1, 1, S1, S2),  # zero-length, wrong goal
        (2, 0, S0, S0),  # 2-1-0: correct transitions, wrong start state
        (4, 3, S3, S4),  # 4-2-1-0-3: ends right, two transitions wrong (see below)
        (0, -1, S0, S2),  # no node: no path
    ]
    s, g, ss, gs = (np.array(c) for c in zip(*cases))
    m, kept = score_cases(rm, ns, s, g, ss, gs, max_paths=10, truth=BOX_TRUTH, keep_cases=7)
    # transitions: case0 2 ok; case1 1 bad; case4 2 ok; case5 path 4-2-1-0-3: 4->2 (S3->S2) bad,
    # 2->1 ok, 1->0 ok, 0->3 (S0->S4) bad -> 6 ok of 9
    assert kept[5]["paths"] == [[4, 2, 1, 0, 3]]
    assert m["pct_trans"] == pytest.approx(100 * 6 / 9)
    assert m["pct_any"] == pytest.approx(100 * 2 / 7)  # cases 0 and 2
    assert m["pct_all"] == pytest.approx(100 * 2 / 7)
    assert m["no_path_cases"] == 1 and m["n_cases"] == 7
    # why the other five failed: wrong ends (cases 3, 4), no plan (6), every plan a wrong transition (1, 5)
    assert m["pct_fail_ends"] == pytest.approx(100 * 2 / 7) and m["pct_fail_no_path"] == pytest.approx(100 / 7)
    assert m["pct_fail_edges"] == pytest.approx(100 * 2 / 7)
    assert m["pct_any"] + m["pct_fail_ends"] + m["pct_fail_no_path"] + m["pct_fail_edges"] == pytest.approx(100)
    assert m["pct_trans_shortcut"] == 0.0 and m["pct_wrong_on_shortcuts"] == 0.0  # no shortcut here
    assert m["plans_per_case"] == pytest.approx(6 / 7)
    # strict: every edge action of these paths is the true one
    assert m["pct_trans_strict"] == pytest.approx(m["pct_trans"])
    assert m["pct_any_strict"] == m["pct_any"] and m["pct_all_strict"] == m["pct_all"]


def test_the_share_of_plan_transitions_and_of_wrong_ones_on_shortcuts():
    from ace_tasks.roadmap import with_shortcuts

    rm, ns = hand_roadmap()
    rm = with_shortcuts(rm, [(0, 4, 0)], BOX_CODES)  # node 0 (S0) -> node 4 (S3): no single move does it
    cases = [(0, 4, S0, S3), (0, 1, S0, S1)]  # 0 -> 4 on the shortcut (wrong); 0 -> 1 on data (right)
    s, g, ss, gs = (np.array(c) for c in zip(*cases))
    m, kept = score_cases(rm, ns, s, g, ss, gs, max_paths=10, truth=BOX_TRUTH, keep_cases=2)
    assert kept[0]["paths"] == [[0, 4]] and kept[1]["paths"] == [[0, 1]]
    assert m["pct_trans_shortcut"] == 50.0 and m["pct_wrong_on_shortcuts"] == 100.0
    assert m["pct_any"] == 50.0 and m["pct_fail_edges"] == 50.0


def test_strict_transitions_check_the_edge_action():
    rm, ns = hand_roadmap(wrong_action=True)
    m, _ = score_cases(rm, ns, np.array([0]), np.array([2]), np.array([S0]), np.array([S2]), 10, truth=BOX_TRUTH)
    assert m["pct_trans"] == 100.0 and m["pct_any"] == 100.0 and m["pct_all"] == 100.0
    assert m["pct_trans_strict"] == 50.0  # 1->2 carries an action that does not do it
    assert m["pct_any_strict"] == 0.0 and m["pct_all_strict"] == 0.0  # executing the plan fails


def test_strict_any_and_all_with_one_plan_of_two_carrying_a_wrong_action():
    # 0 -> {1, 2} -> 3 with nodes 1 and 2 both in S1: both plans right by states, the one through
    # node 2 carries a wrong action on its first edge.
    z1 = np.array([[0.0, 0], [0, 0], [10, 0], [20, 0]])
    z2 = np.array([[10.0, 0], [20, 0], [30, 0], [30, 0]])
    labels = np.array([0, 1, 0, 2, 1, 3, 2, 3])
    wrong = (0, 1, 2, 0)
    rm = build_roadmap(points_of(z1, z2), labels, np.ones(4, bool), np.array([U01, wrong, U12, U12]), 1.0)
    ns = np.array([S0, S1, S1, S2])
    m, _ = score_cases(rm, ns, np.array([0, 1]), np.array([3, 3]), np.array([S0, S1]), np.array([S2, S2]), 10,
                        truth=BOX_TRUTH)
    assert m["pct_any"] == 100.0 and m["pct_all"] == 100.0
    assert m["pct_any_strict"] == 100.0 and m["pct_all_strict"] == 50.0  # case 0: one of its two plans fails


def test_any_versus_all_with_two_shortest_paths():
    # 0 -> {1, 2} -> 3: the path through node 2 has a wrong state, the one through node 1 is right.
    z1 = np.array([[0.0, 0], [0, 0], [10, 0], [20, 0]])
    z2 = np.array([[10.0, 0], [20, 0], [30, 0], [30, 0]])
    labels = np.array([0, 1, 0, 2, 1, 3, 2, 3])
    rm = build_roadmap(points_of(z1, z2), labels, np.ones(4, bool), np.array([U01, U01, U12, U12]), 1.0)
    ns = np.array([S0, S1, S3, S2])
    m, _ = score_cases(rm, ns, np.array([0]), np.array([3]), np.array([S0]), np.array([S2]), 10, truth=BOX_TRUTH)
    assert m["plans_per_case"] == 2
    assert m["pct_any"] == 100.0 and m["pct_all"] == 0.0
    assert m["pct_trans"] == 50.0


def test_path_cap_is_reported():
    z1 = np.array([[0.0, 0], [0, 0], [10, 0], [20, 0]])
    z2 = np.array([[10.0, 0], [20, 0], [30, 0], [30, 0]])
    labels = np.array([0, 1, 0, 2, 1, 3, 2, 3])
    rm = build_roadmap(points_of(z1, z2), labels, np.ones(4, bool), np.array([U01] * 4), 1.0)
    capped = plan(rm, 0, 3, max_paths=1)
    assert len(capped.paths) == 1 and capped.truncated
    full = plan(rm, 0, 3, max_paths=2)
    assert len(full.paths) == 2 and not full.truncated


def test_point_states_follow_points_of():
    z1, z2 = np.array([[0.0], [1.0]]), np.array([[2.0], [3.0]])
    assert points_of(z1, z2).ravel().tolist() == [0.0, 2.0, 1.0, 3.0]
    assert point_states(np.array([5, 7]), np.array([6, 8])).tolist() == [5, 6, 7, 8]


def test_node_states_and_truth_diagnostics():
    labels = np.array([0, 0, 0, 1, 1])
    states = np.array([S0, S0, S1, S2, S2])
    major, purity = node_states(labels, states, 2, BOX_TRUTH)
    assert major.tolist() == [S0, S2] and purity.tolist() == pytest.approx([2 / 3, 1.0])
    rm, ns = hand_roadmap()
    d = truth_diagnostics(rm, ns, np.ones(5), BOX_TRUTH)
    assert d["states_covered"] == 5
    assert d["true_transitions_covered"] == 4  # S0<->S1 and S1<->S2, both directions


def test_nearest_nodes_skip_pruned_components():
    rm, _ = hand_roadmap()
    assert nearest_nodes(rm, np.array([[9.0, 0.0], [41.0, 0.0]])).tolist() == [1, 4]


def test_eval_pairs_are_seeded_distinct_and_disjoint():
    p = sample_eval_pairs(2500, 1000, 300, seed=2610)
    assert len(p.test_start) == 1000 and (p.test_start != p.test_goal).all()
    q = sample_eval_pairs(2500, 1000, 300, seed=2610)
    assert np.array_equal(p.test_goal, q.test_goal)
    test_images = set(p.test_start) | set(p.test_goal)
    assert not (set(p.val_start) | set(p.val_goal)) & test_images
    assert (p.val_start != p.val_goal).all() and len(p.val_start) == 300


def test_paths_equal_networkx_all_shortest_paths():
    import networkx as nx

    from ace_tasks.roadmap import Roadmap

    for seed, directed in ((0, False), (1, True), (2, False)):
        g = nx.gnp_random_graph(40, 0.08, seed=seed, directed=directed)
        rm = Roadmap(1.0, np.zeros(40, int), np.zeros((40, 2)), np.array(sorted(g.nodes)), {}, 0, directed, g)
        for s in range(0, 40, 7):
            for t in range(40):
                ours = plan(rm, s, t, max_paths=10_000)
                try:
                    ref = sorted(map(list, nx.all_shortest_paths(g, s, t)))
                except nx.NetworkXNoPath:
                    ref = []
                assert sorted(ours.paths) == ref
