"""ACE components on hand-made latent worlds with known answers, and the SM on tiny real data."""

import numpy as np
import pytest
import torch

from ace_tasks import augment, datasets, explore, generation, lpm, scoring, suggestion, vae
from ace_tasks.connect import find_shortcuts
from ace_tasks.roadmap import build_roadmap, with_shortcuts
from configs.schema import DatasetConfig, ExploreConfig, LPMConfig, SimConfig, SMConfig, VAEConfig
from sim.box.state import ACTION_ID, ACTIONS, N_ACTIONS, Action, reverse_action_id, transition_table
from sim.task import get_task

BOX = get_task("box_stacking", None)  # symbolic: its actions, features and truth
BOX_TRUTH = scoring.Truth.of(BOX)

U = ACTION_ID[Action(0, 0, 1, 0)]  # three distinct action ids for the hand-made worlds
V = ACTION_ID[Action(0, 0, 2, 0)]
W = ACTION_ID[Action(1, 0, 2, 0)]


def shift_lpm(shifts: dict[int, tuple[float, ...]], dim: int = 2) -> lpm.LPM:
    """An exact LPM for hand-made worlds: z' = z + shifts[u] (zero for other actions)."""
    return _TableLPM(dim, shifts)


class _TableLPM(lpm.LPM):
    """Reads the action id back from its code and adds a fixed shift per action."""

    def __init__(self, dim, shifts):
        super().__init__(dim, (1,), BOX.action_features())
        self.table = torch.zeros(N_ACTIONS, dim)
        for u, s in shifts.items():
            self.table[u] = torch.tensor(s)

    def forward(self, z, u_code):
        # decode the action id from its one-hot coordinates
        coords = u_code.view(-1, 4, 3).argmax(2).tolist()
        ids = torch.tensor([ACTION_ID[Action(*c)] for c in coords], dtype=torch.long)
        return z + self.table[ids]


def suggestions(n: int, rows: dict[int, list[int]]) -> np.ndarray:
    out = np.zeros((n, N_ACTIONS), bool)
    for i, acts in rows.items():
        out[i, acts] = True
    return out


# --- LPM and LPM-R ---------------------------------------------------------------------


def test_lpm_r_accepts_within_epsilon_and_rejects_beyond():
    covered = np.array([[0.0, 0.0], [10.0, 0.0]])
    pred = np.array([[0.4, 0.05], [5.0, 0.0], [9.7, 0.0], [0.3, 0.3]])
    ok, nearest = lpm.reliable(pred, covered, epsilon=0.5)
    assert ok.tolist() == [True, False, True, False]  # L1 0.45 < 0.5; 5; 0.3; 0.6 >= 0.5
    assert nearest[[0, 2]].tolist() == [0, 1]


def test_action_encoding_is_four_one_hots():
    code = lpm.encode_actions(np.array([ACTION_ID[Action(2, 1, 0, 0)]]), BOX.action_features())
    assert code.shape == (1, 12) and code.sum() == 4
    assert np.nonzero(code[0])[0].tolist() == [2, 4, 6, 9]


def test_lpm_learns_known_dynamics_and_is_deterministic():
    rng = np.random.default_rng(0)
    ids = rng.choice([U, V, W], size=300)
    shift = {U: np.array([1.0, 0.0]), V: np.array([0.0, 1.0]), W: np.array([-1.0, -1.0])}
    z1 = rng.normal(size=(300, 2))
    z2 = z1 + np.stack([shift[int(u)] for u in ids])
    cfg = LPMConfig(epochs=60, use_reverse=False)
    a = lpm.train_lpm(z1, z2, ids, cfg, seed=3, task=BOX)
    b = lpm.train_lpm(z1, z2, ids, cfg, seed=3, task=BOX)
    assert a.history == b.history
    assert a.history[-1] < 0.25 * a.history[0]
    pred = lpm.predict(a.model, np.zeros((3, 2)), np.array([U, V, W]))
    np.testing.assert_allclose(pred, [[1, 0], [0, 1], [-1, -1]], atol=0.2)


def test_lpm_training_uses_reversed_pairs_when_asked():
    z1, z2 = np.zeros((1, 2)), np.ones((1, 2))
    zin, u, zout = lpm.transitions(z1, z2, np.array([U]), use_reverse=True, reverse=BOX.reverse_ids())
    assert u.tolist() == [U, reverse_action_id(U)]
    np.testing.assert_array_equal(zin[1], z2[0])
    np.testing.assert_array_equal(zout[1], z1[0])


# --- Augment (Algorithm 1) and A_b ---------------------------------------------------


def test_augment_finds_the_planted_pair_and_rejects_the_decoy():
    # Pair k holds points 2k and 2k+1. Points 0, 2 show one state; 4 is a decoy near them.
    pts = np.array([
        [0.0, 0.0], [5.0, 5.0],    # pair 0: z_0 and its (far) action partner
        [0.6, 0.0], [5.0, -5.0],   # pair 1: z_2, truly the state of z_0
        [-0.8, 0.0], [-5.0, 5.0],  # pair 2: z_4, the decoy: same suggested set, leads elsewhere
        [2.3, 0.0], [9.0, 9.0],    # pair 3: z_6, where u leads from z_0 and z_2
        [1.3, -9.0], [-9.0, -9.0],  # pair 4: filler
        [1.3, 0.0], [9.0, -9.0],   # pair 5: z_10, where u leads from the decoy
    ])
    sug = suggestions(len(pts), {0: [U], 2: [U], 4: [U]})
    model = shift_lpm({U: (2.0, 0.0)})
    # from z_0: (2, 0) -> z_6 (0.3); z_2: (2.6, 0) -> z_6 (0.3); decoy: (1.2, 0) -> z_10 (0.1)
    # The decoy is z_0's farthest candidate, so it is checked first ("descent sort") and rejected.
    for order in ("descending", "ascending"):
        assert augment.augment(pts, sug, model, epsilon=0.5, radius=1.0, order=order).tolist() == [[0, 2]]
    # Without the planted state the decoy's set matches nothing: z_4 alone finds no partner.
    assert augment.augment(pts, suggestions(len(pts), {0: [U], 4: [U]}), model, 0.5, 1.0).tolist() == []


def test_augment_needs_a_reliable_prediction():
    pts = np.array([[0.0, 0.0], [5.0, 5.0], [0.5, 0.0], [5.0, -5.0]])
    sug = suggestions(4, {0: [U], 2: [U]})
    # u leads nowhere near a covered state: LPM-R rejects it, so no set can match.
    assert len(augment.augment(pts, sug, shift_lpm({U: (30.0, 0.0)}), epsilon=0.5, radius=1.0)) == 0


def test_augment_baseline_pairs_nearest_points_excluding_partners():
    pts = np.array([[0.0, 0.0], [0.1, 0.0], [0.3, 0.0], [9.0, 0.0], [9.5, 0.0], [20.0, 0.0]])
    # Pairs (0, 1), (2, 3), (4, 5). Nearest non-partner: 0 -> 2, 1 -> 2, 2 -> 1, 3 -> 4, 4 -> 3, 5 -> 3.
    found = augment.augment_baseline(pts)
    assert found.tolist() == [[0, 2], [1, 2], [3, 4], [3, 5]]
    assert not any(i ^ 1 == j for i, j in found)


def test_new_similar_pairs_carry_images_and_states():
    ds = _tiny_pairs(3)
    new = datasets.similar_pairs_from_points(ds, np.array([[0, 3], [5, 2]]))
    np.testing.assert_array_equal(new.img1[0], ds.img1[0])
    np.testing.assert_array_equal(new.img2[0], ds.img2[1])
    np.testing.assert_array_equal(new.img1[1], ds.img2[2])
    assert new.state1.tolist() == [ds.state1[0], ds.state2[2]]
    assert not new.is_action.any() and (new.action_id == -1).all()
    assert scoring.score_new_pairs(np.array([1, 2]), np.array([1, 3])) == {"n_pairs": 2, "pct_pairs": 50.0}
    assert scoring.score_new_pairs(np.array([], int), np.array([], int)) == {"n_pairs": 0}  # no share of none


def _tiny_pairs(n: int) -> datasets.PairDataset:
    rng = np.random.default_rng(0)
    return datasets.PairDataset(
        img1=rng.integers(0, 255, (n, 16, 16, 3), dtype=np.uint8), img2=rng.integers(0, 255, (n, 16, 16, 3),
                                                                                        dtype=np.uint8),
        is_action=np.ones(n, bool), action=np.zeros((n, 4), np.int8), action_id=np.zeros(n, np.int16),
        state1=np.arange(n, dtype=np.int16), state2=np.arange(n, dtype=np.int16) + 100,
        grid1=np.zeros((n, 3, 3), np.int8), grid2=np.zeros((n, 3, 3), np.int8))


# --- Connect (Algorithm 2) -------------------------------------------------------------


def _four_node_roadmap():
    # Nodes A (0,0), B (3,0), C (0,3), D (6,6); data edges A-B and C-D only.
    centres = {"A": (0.0, 0.0), "B": (3.0, 0.0), "C": (0.0, 3.0), "D": (6.0, 6.0)}
    pts = np.array([centres["A"], centres["B"], centres["C"], centres["D"]])
    labels = np.array([0, 1, 2, 3])
    is_action = np.array([True, True])
    action = np.array([ACTIONS[W], ACTIONS[W]])
    return build_roadmap(pts, labels, is_action, action, eps=0.5)


def test_connect_adds_exactly_the_planted_shortcut():
    rm = _four_node_roadmap()
    assert sorted(rm.graph.edges) == [(0, 1), (2, 3)]
    # U leads A -> C (the shortcut); V moves a little (stays in its own node: never an edge);
    # W from A lands on B, already joined by data: not new.
    model = shift_lpm({U: (0.0, 3.0), V: (0.1, 0.0), W: (3.0, 0.1)})
    sug = np.zeros((4, N_ACTIONS), bool)
    sug[:, [U, V, W]] = True
    shortcuts = find_shortcuts(rm, sug, model)
    assert shortcuts == [(0, 2, U)]
    rm2 = with_shortcuts(rm, shortcuts, BOX.codes())
    assert rm2.graph.has_edge(0, 2) and rm2.edge_action(0, 2) == tuple(ACTIONS[U])
    assert rm2.edges[(0, 2)]["shortcut"] and not rm.graph.has_edge(0, 2)  # the input is unchanged
    table = transition_table()
    s = int(np.nonzero(table[:, U] >= 0)[0][0])
    node_state = np.array([s, 0, table[s, U], 0])
    assert scoring.score_shortcuts(node_state, shortcuts, BOX_TRUTH) == {"n_edges": 1, "pct_edges": 100.0}
    assert scoring.score_shortcuts(np.array([s, 0, s, 0]), shortcuts, BOX_TRUTH)["pct_edges"] == 0.0
    # Connect found none: no % edges, not 0 %
    assert scoring.score_shortcuts(node_state, [], BOX_TRUTH) == {"n_edges": 0}


def test_connect_s_reliability_factor_scales_how_close_a_prediction_must_land():
    rm = _four_node_roadmap()  # epsilon 0.5
    model = shift_lpm({U: (0.0, 3.6)})  # from A lands 0.6 from C: beyond epsilon, within 1.5 epsilon
    sug = np.zeros((4, N_ACTIONS), bool)
    sug[0, U] = True
    assert find_shortcuts(rm, sug, model) == []
    assert find_shortcuts(rm, sug, model, reliability_factor=1.5) == [(0, 2, U)]  # the paper's folding factor
    near = shift_lpm({U: (0.0, 3.3)})  # 0.3 from C: within epsilon, not within half of it
    assert find_shortcuts(rm, sug, near) == [(0, 2, U)] and find_shortcuts(rm, sug, near, 0.5) == []


# --- Explore (Algorithm 3) and E_b ------------------------------------------------------


class _AllActionsSM:
    """A stand-in SM for the exploration loop's own logic: suggests every action."""

    def suggest(self, images):
        return np.ones((len(images), N_ACTIONS), bool)


def test_explore_picks_the_action_leading_farthest_from_covered_states():
    covered = np.array([[0.0, 0.0], [4.0, 0.0]])
    model = shift_lpm({U: (1.0, 0.0), V: (0.0, 3.0), W: (4.0, 0.0)})
    # predictions from the origin: U -> (1, 0) at 1; V -> (0, 3) at 3; W -> (4, 0) at 0
    assert explore.choose_farthest(np.zeros(2), np.array([U, V, W]), model, covered) == V
    assert explore.choose_farthest(np.zeros(2), np.array([U, W]), model, covered) == U


@pytest.fixture(scope="module")
def tiny_mm():
    torch.manual_seed(0)
    return vae.build_vae(16, VAEConfig(base_channels=4, fc_dim=16)).eval()


SIM16 = SimConfig(image_size=16, supersample=1)
BOX16 = get_task("box_stacking", SIM16)


def test_explore_never_undoes_and_resets_after_invalid(tiny_mm):
    model = lpm.LPM(16, (8,), BOX.action_features())
    cfg = ExploreConfig(n_steps=120, seed=5)
    res = explore.explore("ace", tiny_mm, _AllActionsSM(), model, np.zeros((1, 16)), SIM16, cfg, seed=0, task=BOX16)
    table = transition_table()
    for t in range(cfg.n_steps):
        ok = table[res.states[t], res.attempted[t]] >= 0
        assert ok == res.valid[t]
        if t + 1 < cfg.n_steps and res.valid[t]:
            assert res.states[t + 1] == table[res.states[t], res.attempted[t]]  # executed
            assert res.attempted[t + 1] != reverse_action_id(res.attempted[t])  # never undone
    assert res.valid.any() and (~res.valid).any()
    # every valid attempt became a new action pair with the true states of both ends
    assert len(res.pairs) == res.valid.sum()
    np.testing.assert_array_equal(res.pairs.state1, res.states[res.valid])
    np.testing.assert_array_equal(res.pairs.state2, table[res.states[res.valid], res.attempted[res.valid]])
    assert res.stats()["pct_valid"] == pytest.approx(100 * res.valid.mean())
    # same seed, same exploration
    again = explore.explore("ace", tiny_mm, _AllActionsSM(), model, np.zeros((1, 16)), SIM16, cfg, seed=0, task=BOX16)
    np.testing.assert_array_equal(again.attempted, res.attempted)
    np.testing.assert_array_equal(again.pairs.img2, res.pairs.img2)


def test_explore_after_an_invalid_action_starts_afresh(tiny_mm):
    cfg = ExploreConfig(n_steps=80, seed=1)
    res = explore.explore("baseline", tiny_mm, None, None, np.zeros((1, 16)), SIM16, cfg, seed=0, task=BOX16)
    invalid = np.nonzero(~res.valid[:-1])[0]
    assert len(invalid) > 10
    # after an invalid action no undo rule applies, and the state is a fresh draw, not the old one
    fresh = [res.states[t + 1] != res.states[t] for t in invalid]
    assert np.mean(fresh) > 0.9


def test_baseline_explorer_draws_from_all_48_actions(tiny_mm):
    cfg = ExploreConfig(n_steps=700, seed=2)
    res = explore.explore("baseline", tiny_mm, None, None, np.zeros((1, 16)), SIM16, cfg, seed=0, task=BOX16)
    assert res.stats()["distinct_actions"] == N_ACTIONS
    # random actions are mostly invalid (about 4.25 of 48 are valid in a state on average)
    assert 3 < res.stats()["pct_valid"] < 20


# --- SM on a tiny real dataset --------------------------------------------------------


@pytest.fixture(scope="module")
def sm_data():
    sim = SimConfig(image_size=32)
    dcfg = DatasetConfig(n_pairs=300, action_fraction=0.99, n_holdout=120, ratios=(1.0,), seed=3)
    pairs, _ = generation.generate_pairs(sim, dcfg, get_task("box_stacking", sim))
    hold, _ = generation.generate_holdout(sim, dcfg, get_task("box_stacking", sim))
    return pairs, hold


def test_sm_pairs_are_balanced_and_labelled_by_action():
    ids = np.array([1, 1, 1, 2, 2, 3, 4, 4])
    first, second, similar = suggestion.sample_pairs(ids, 10, seed=0)
    assert (similar == 1).sum() == 5 and (similar == 0).sum() == 5
    assert ((ids[first] == ids[second]) == (similar == 1)).all()
    assert (first != second).all()
    # fewer similar pairs exist than asked: all 3 + 1 + 1 of them, no repeats
    first, second, similar = suggestion.sample_pairs(ids, 100, seed=0)
    assert (similar == 1).sum() == 5
    assert len(set(zip(first.tolist(), second.tolist()))) == len(first)


@pytest.mark.slow
def test_sm_suggestions_beat_chance_on_real_images(sm_data):
    pairs, hold = sm_data
    cfg = SMConfig(epochs=8, max_pairs=600)
    sm = suggestion.train_sm(pairs.img1, pairs.img2, pairs.is_action, pairs.action_id, cfg, seed=0, task=BOX)
    q = scoring.score_suggestions(sm.suggest(hold.images), hold.states, BOX_TRUTH)
    chance = 100 * (transition_table()[hold.states] >= 0).mean()  # precision of suggesting all 48
    assert chance < 10
    assert q["precision"] > 4 * chance and q["recall"] > 40, q
    # same seed, same module
    again = suggestion.train_sm(pairs.img1, pairs.img2, pairs.is_action, pairs.action_id, cfg, seed=0, task=BOX)
    assert again.history == sm.history
    np.testing.assert_array_equal(again.suggest(hold.images[:20]), sm.suggest(hold.images[:20]))
