"""The folding task's state set, actions and goals (sim.folding)."""

import numpy as np
import pytest

from configs.schema import FoldingConfig, SimConfig
from sim.folding import make_task
from sim.folding.cloth import count_iou_many
from sim.folding.task import FOLDS, GOAL_FOLDS, enumerate_states


@pytest.fixture(scope="module")
def task():
    """Built when a test needs it, not at collection: its state enumeration takes seconds, in
    every xdist worker that collects this module."""
    return make_task(FoldingConfig(), SimConfig())


def test_default_state_set(task):
    states = enumerate_states(FoldingConfig())
    assert task.n_states == 146 and task.n_actions == len(FOLDS) == 8
    assert np.bincount(states.depth).tolist() == [1, 8, 29, 108]
    assert task.depth(0) == 0 and task.state_of(task.configuration(0)) == 0


def test_distinct_states_are_below_the_iou_threshold_with_a_margin():
    maps = enumerate_states(FoldingConfig()).maps
    closest = max(np.delete(count_iou_many(m, maps), i).max() for i, m in enumerate(maps))
    assert closest < FoldingConfig().iou_threshold - 0.02  # 0.873 against 0.9


def test_every_state_maps_to_itself(task):
    assert all(task.state_of(task.configuration(s)) == s for s in range(task.n_states))


def test_recorded_pixels_bin_back_to_their_fold(task):
    rng = np.random.default_rng(0)
    for u in range(task.n_actions):
        for _ in range(20):
            assert task.action_of_code(task.record_action(u, rng)) == u


def test_half_folds_undo_each_other_from_the_flat_shirt(task):
    left, right = task.reverse_action(2), task.reverse_action(3)
    assert (left, right) == (3, 2)
    table = task.transition_table()
    assert table[table[0, 2], 3] == 0 and table[table[0, 3], 2] == 0


def test_goal_folds_are_distinct_states_at_their_depths(task):
    goals = task.goal_states()
    assert len(set(goals)) == len(GOAL_FOLDS) == 5
    assert [task.depth(g) for g in goals] == [len(seq) for seq in GOAL_FOLDS]


def test_invalid_folds_change_nothing_in_the_env(task):
    env = task.make_env()
    table = task.transition_table()
    s, u = map(int, np.argwhere(table < 0)[0])
    env.reset(seed=0, options={"state": s})
    assert env.step(u)[4] == {"state_index": s, "configuration": task.configuration(s), "valid": False, "action": u}
