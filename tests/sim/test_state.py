import networkx as nx
import numpy as np
import pytest

from sim.box.state import (
    ACTIONS,
    N_ACTIONS,
    N_STATES,
    STATES,
    Action,
    BoxState,
    action_id,
    reverse_action_id,
    transition_graph,
    transition_table,
)


def s(*cols):
    return BoxState(tuple(tuple(c) for c in cols))


def test_counts():
    assert N_STATES == 288 and len(set(STATES)) == 288
    assert N_ACTIONS == 48 and len(set(ACTIONS)) == 48


def test_canonical_index_round_trips():
    assert [st.index for st in STATES] == list(range(288))


def test_action_ids_are_stable_and_lexicographic():
    assert list(ACTIONS) == sorted(ACTIONS)
    assert ACTIONS[0] == Action(0, 0, 1, 0) and action_id((0, 0, 1, 0)) == 0
    assert action_id(ACTIONS[47]) == 47
    # 6 ordered column pairs x 8 level pairs with pick_level + place_level <= 3
    assert {(a.pick_level, a.place_level) for a in ACTIONS} == {
        (p, q) for p in range(3) for q in range(3) if p + q <= 3
    }


@pytest.mark.parametrize(
    "state, action, valid",
    [
        (s((0, 1), (2,), (3,)), Action(0, 1, 1, 1), True),  # top box onto the next free cell
        (s((0, 1), (2,), (3,)), Action(0, 0, 1, 1), False),  # box 0 is under box 1
        (s((0, 1), (2,), (3,)), Action(0, 1, 1, 0), False),  # place cell occupied
        (s((0, 1), (2,), (3,)), Action(0, 1, 1, 2), False),  # would float
        (s((0, 1), (2,), (3,)), Action(0, 1, 0, 2), False),  # same column
        (s((0, 1, 2), (3,), ()), Action(1, 0, 0, 3), False),  # full column
        (s((0, 1, 2), (3,), ()), Action(1, 0, 2, 0), True),
        (s((0, 1, 2), (3,), ()), Action(2, 0, 1, 1), False),  # empty pick column
    ],
)
def test_validity_rules(state, action, valid):
    assert state.is_valid(action) is valid


def test_apply_moves_the_top_box():
    assert s((0, 1), (2,), (3,)).apply(Action(0, 1, 2, 1)) == s((0,), (2,), (3, 1))
    with pytest.raises(ValueError, match="not valid"):
        s((0, 1), (2,), (3,)).apply(Action(0, 0, 2, 1))


def test_grid_form():
    st = s((0, 1), (), (3, 2))
    g = st.grid()
    assert g.tolist() == [[0, 1, -1], [-1, -1, -1], [3, 2, -1]]
    assert BoxState.from_grid(g) == st
    with pytest.raises(ValueError, match="floating"):
        BoxState.from_grid(np.array([[0, -1, 1], [2, -1, -1], [3, -1, -1]]))


def test_invalid_states_are_rejected():
    with pytest.raises(ValueError):
        s((0, 1, 2, 3), (), ())
    with pytest.raises(ValueError):
        s((0, 0), (2,), (3,))


def test_true_transition_graph():
    g = transition_graph()
    assert g.number_of_edges() == 1152
    assert nx.is_strongly_connected(g)
    assert nx.diameter(g) == 8
    degrees = np.bincount([d for _, d in g.out_degree()])
    assert degrees[3] == 144 and degrees[4] == 72 and degrees[6] == 72
    assert degrees.sum() == 288


def test_every_action_is_reversible():
    table = transition_table()
    for si, u in zip(*np.nonzero(table >= 0)):
        nxt = table[si, u]
        assert table[nxt, reverse_action_id(u)] == si
