import numpy as np
import pytest

from ace_tasks import datasets, generation
from configs.schema import DatasetConfig, SimConfig
from sim.box.state import ACTIONS, STATES, transition_table
from sim.task import get_task

SIM = SimConfig(image_size=24)
BOX = get_task("box_stacking", SIM)
DS = DatasetConfig(n_pairs=60, n_holdout=12, action_fraction=0.65, ratios=(1.0, 0.8, 0.5, 0.3))


@pytest.fixture(scope="module")
def pairs():
    return generation.generate_pairs(SIM, DS, BOX)[0]


def test_pair_invariants(pairs):
    assert len(pairs) == 60 and pairs.img1.shape == (60, 24, 24, 3) and pairs.img1.dtype == np.uint8
    assert pairs.is_action.sum() == round(0.65 * 60)
    sim_ = ~pairs.is_action
    assert np.array_equal(pairs.state1[sim_], pairs.state2[sim_])  # similar pairs share a state
    assert (pairs.action_id[sim_] == -1).all() and (pairs.action[sim_] == -1).all()
    table = transition_table()
    act = pairs.is_action
    assert np.array_equal(table[pairs.state1[act], pairs.action_id[act]], pairs.state2[act])
    for i in np.nonzero(act)[0]:
        assert tuple(pairs.action[i]) == ACTIONS[pairs.action_id[i]]
    for i in range(len(pairs)):
        assert np.array_equal(pairs.grid1[i], STATES[pairs.state1[i]].grid())
        assert np.array_equal(pairs.grid2[i], STATES[pairs.state2[i]].grid())
    # independent noise: the two renders of a similar pair are not the same image
    i = np.nonzero(sim_)[0][0]
    assert not np.array_equal(pairs.img1[i], pairs.img2[i])


def test_holdout():
    holdout, _ = generation.generate_holdout(SIM, DS, BOX)
    assert holdout.images.shape == (12, 24, 24, 3) and holdout.states.shape == (12,)
    assert all(np.array_equal(holdout.grids[i], STATES[holdout.states[i]].grid()) for i in range(12))


def test_subsamples_are_nested_sized_and_seeded():
    subs = datasets.draw_subsamples(2500, (1.0, 0.8, 0.75, 0.6, 0.5, 0.4, 0.3), seed=1122)
    assert {k: len(v) for k, v in subs.items()} == {
        "T100": 2500, "T80": 2000, "T75": 1875, "T60": 1500, "T50": 1250, "T40": 1000, "T30": 750,
    }
    order = ["T30", "T40", "T50", "T60", "T75", "T80", "T100"]
    for small, big in zip(order, order[1:]):
        assert set(subs[small]) <= set(subs[big])
    again = datasets.draw_subsamples(2500, (0.5,), seed=1122)
    assert np.array_equal(again["T50"], subs["T50"])
    other = datasets.draw_subsamples(2500, (0.5,), seed=7)
    assert not np.array_equal(other["T50"], subs["T50"])


def test_same_seed_gives_byte_identical_files(tmp_path, pairs):
    again, _ = generation.generate_pairs(SIM, DS, BOX)
    datasets.save_npz(tmp_path / "a.npz", pairs.arrays())
    datasets.save_npz(tmp_path / "b.npz", again.arrays())
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    loaded = datasets.load_pairs(tmp_path / "a.npz")
    assert np.array_equal(loaded.img2, pairs.img2) and np.array_equal(loaded.grid1, pairs.grid1)
    other, _ = generation.generate_pairs(SIM, DS.model_copy(update={"seed": 1}), BOX)
    assert not np.array_equal(other.img1, pairs.img1)


def test_card_counts(pairs):
    holdout, _ = generation.generate_holdout(SIM, DS, BOX)
    subs = datasets.draw_subsamples(len(pairs), DS.ratios, 0)
    card = generation.describe_dataset(pairs, holdout, subs, BOX)
    full = card["subsets"]["T100"]
    assert sum(full["state_counts"]) == 2 * len(pairs)
    assert sum(full["action_counts"]) == pairs.is_action.sum()
    expected = len({(a, b) for a, b, k in zip(pairs.state1, pairs.action_id, pairs.is_action) if k})
    assert full["transitions_covered"] == expected
    assert full["transition_coverage"] == pytest.approx(expected / 1152)
    assert card["subsets"]["T30"]["n_pairs"] == 18
    assert card["subsets"]["T30"]["transitions_covered"] <= full["transitions_covered"]
    md = generation.card_markdown(card, BOX)
    assert "| T100 | 60 |" in md and "Holdout: 12 observations" in md


def test_describe_pairs_on_a_hand_made_set():
    table = BOX.transition_table()
    s, bad = (int(np.nonzero(table[:, 0] >= 0)[0][0]), int(np.nonzero(table[:, 0] < 0)[0][0]))
    p = datasets.PairDataset(
        img1=np.zeros((4, 2, 2, 3), np.uint8),
        img2=np.zeros((4, 2, 2, 3), np.uint8),
        is_action=np.array([True, True, False, True]),
        action=np.array([ACTIONS[0], ACTIONS[0], (-1, -1, -1, -1), ACTIONS[0]], np.int8),
        action_id=np.array([0, 0, -1, 0], np.int16),
        state1=np.array([s, s, 9, bad], np.int16),
        state2=np.array([table[s, 0], table[s, 0], 9, bad], np.int16),
        grid1=np.zeros((4, 3, 3), np.int8),
        grid2=np.zeros((4, 3, 3), np.int8),
    )
    c = generation.describe_pairs(p, BOX)
    # the same (state, action) twice, and one the table does not hold (folding v2 records such noisy folds)
    assert c["transitions_covered"] == 1
    assert c["states_covered"] == len({s, int(table[s, 0]), 9, bad}) and c["state_counts"][9] == 2
    assert c["action_counts"][0] == 3 and c["n_similar_pairs"] == 1


def test_folding_data_follows_folding_sequences_and_records_binned_pixels():
    from configs.schema import FoldingConfig
    from sim.folding import make_task

    task = make_task(FoldingConfig(), SimConfig(image_size=32))
    cfg = DatasetConfig(n_pairs=60, n_holdout=20, ratios=(1.0, 0.5))
    data = generation.build_dataset(task.sim, cfg, task=task)
    pairs, table = data.pairs, task.transition_table()
    act = pairs.is_action
    assert act.sum() == round(0.65 * 60)
    np.testing.assert_array_equal(pairs.state2[act], table[pairs.state1[act], pairs.action_id[act]])
    np.testing.assert_array_equal(pairs.state2[~act], pairs.state1[~act])
    assert [task.action_of_code(a) for a in pairs.action[act]] == pairs.action_id[act].tolist()
    assert (pairs.action[act] != task.codes()[pairs.action_id[act]]).any()  # scattered within their bins
    assert pairs.grid1.shape == (60, 16, 16) and pairs.img1.shape == (60, 32, 32, 3)
    again = generation.build_dataset(task.sim, cfg, task=task)
    assert all(np.array_equal(a, b) for a, b in zip(pairs.arrays().values(), again.pairs.arrays().values()))
    assert set(data.subsamples["T50"]) <= set(data.subsamples["T100"])
    card = generation.card_markdown(generation.describe_dataset(pairs, data.holdout, data.subsamples, task), task)
    assert f"/{task.n_states} |" in card and "toppled" not in card
