"""Folding v2 behind the Task interface (sim/folding/lines_task.py, lines_env.py; docs/folding-v2.md)."""

import numpy as np
import pytest
import shapely

from ace_tasks import generation
from configs.schema import DatasetConfig, SimConfig, TaskConfig
from sim.folding import episodes
from sim.folding.cloth import count_iou, count_map
from sim.folding.lines import FOLD_LINES, LINE_IDS, grasp_region, nominal_grasp, to_pixels
from sim.folding.lines_task import FRAME, action_id, bin_code, commands, episode_seed
from sim.task import Task, get_task

pytestmark = pytest.mark.slow  # the enumeration and the table: about a minute of one core per process

SIM = SimConfig(image_size=32)
V2 = TaskConfig.model_validate({"name": "folding", "folding": {"model": "fold_lines"}})


@pytest.fixture(scope="module")
def task():
    return get_task(V2, SIM)


def test_ids_are_the_binned_pick_and_place_and_round_trip(task):
    assert isinstance(task, Task)
    assert task.n_actions == 7 ** 4 and task.n_states == task.no_state + 1 == 579
    for u in range(task.n_actions):
        assert task.action_of_code(task.action_code(u)) == u
        assert action_id([(b * FRAME) // 7 + 1 for b in bin_code(u, 7)], 7) == u
    assert task.action_of_code((64, 0, 0, 0)) is None and task.action_of_code((-1, 0, 0, 0)) is None
    features = task.action_features()
    assert features.shape == (2401, 28) and (features.sum(1) == 4).all()
    u = action_id((12, 30, 50, 20), 7)  # bins (1, 3) -> (5, 2)
    assert np.nonzero(features[u])[0].tolist() == [1, 7 + 3, 14 + 5, 21 + 2]
    assert task.describe_action(u) == "(1,3)->(5,2)" and (task.reverse_ids() == -1).all()


def test_the_table_is_the_nominal_effect_of_each_id_and_reaches_every_goal(task):
    table = task.transition_table()
    assert table.shape == (579, 2401) and (table[task.no_state] == -1).all()
    assert not (table == np.arange(579)[:, None]).any()
    given = task.action_set()
    assert given.sum() == 192 and not (table[:, ~given] >= 0).any()  # only ids a canonical grasp gives
    start, goals = task.goal_protocol()
    for goal, sequence in zip(goals, episodes.GOALS):
        s = start
        for name in sequence:  # each goal fold's line has an id that makes its next nominal state
            t = int(task.nominal.table[s, LINE_IDS[name]])
            assert (table[s] == t).any(), (sequence, name)
            s = t
        assert s == goal
    start, others = task.goal_protocol("validation")  # the other strategies' ends: reachable, no goal's
    assert len(others) == 8 and not set(others) & set(goals)
    assert all(0 < task.nominal.depth[g] <= 3 for g in others)


def test_the_env_carries_on_from_the_actual_configuration(task):
    env = task.make_env()
    table = task.transition_table()
    _, info = env.reset(seed=3, options={"state": 0})
    u = int(np.nonzero(table[0] >= 0)[0][0])
    _, _, _, _, info = env.step(u)
    assert info["valid"]
    state = info["state_index"]
    actual, nominal = info["configuration"], task.configuration(state) if state < task.no_state else None
    assert actual is env.configuration and env.state_index == state == int(task.labels([actual])[0])
    assert nominal is None or count_iou(count_map(actual, 32), count_map(nominal, 32)) < 1.0  # no snapping
    before = env.configuration
    off_cloth = action_id((0, 0, 63, 63), 7)  # a pick in the table's corner
    assert task.command(before, off_cloth) is None
    _, _, _, _, info = env.step(off_cloth)
    assert not info["valid"] and env.configuration is before
    arbitrary = action_id((32, 40, 5, 60), 7)  # on the cloth, no canonical fold's: carried out as commanded
    assert not task.action_set()[arbitrary] and task.command(before, arbitrary) is not None
    _, _, _, _, info = env.step(arbitrary)
    assert info["valid"] == (info["moved"] and info["state_index"] != state)  # valid: another state


def test_commands_bin_each_grasp_as_the_data_record_it(task):
    """The ids of commands() are the ids a recorded pick and place get (pixels, then bins)."""
    cloth = task.configuration(0)
    grasps = commands(cloth, 7)
    c = (np.arange(FRAME) + 0.5) / FRAME
    x, y = np.meshgrid(c, c)
    pixels = np.stack([x.ravel(), y.ravel()], 1)
    for name in ("top down", "left sleeve in", "right hem corner up"):
        line = FOLD_LINES[LINE_IDS[name]]
        region = grasp_region(cloth, line)
        normal, point = np.asarray(line.normal), np.asarray(line.point)
        for pick in pixels[shapely.contains_xy(region, pixels[:, 0], pixels[:, 1])]:
            place = pick - 2.0 * ((pick - point) @ normal) * normal
            assert task.action_of_code((*to_pixels(pick, FRAME), *to_pixels(place, FRAME))) in grasps
    for u, (pick, _) in grasps.items():  # an id's mean pick lies in its pick bin
        assert tuple(v * 7 // FRAME for v in to_pixels(np.asarray(pick), FRAME)) == bin_code(u, 7)[:2]


def test_noisy_execution_of_each_goal_fold_by_its_ids_mostly_lands_on_the_goal(task):
    """What the closed loop asks of the env: the goal's ids, carried out with the robot's noise."""
    table = task.transition_table()
    start, goals = task.goal_protocol()
    env = task.make_env()
    reached = []
    for goal, sequence in zip(goals, episodes.GOALS):
        for trial in range(10):
            _, info = env.reset(seed=trial, options={"state": start})
            s = start
            for name in sequence:  # the id the line's noise-free grasp records
                pick, place = nominal_grasp(task.configuration(s), FOLD_LINES[LINE_IDS[name]])
                u = task.action_of_code((*to_pixels(pick, FRAME), *to_pixels(place, FRAME)))
                assert table[s, u] == task.nominal.table[s, LINE_IDS[name]]
                _, _, _, _, info = env.step(int(u))
                s = int(table[s, u])
            reached.append(info["state_index"] == goal)
    assert np.mean(reached) >= 0.8


def test_data_are_episodes_labelled_and_byte_identical_per_seed(task):
    cfg = DatasetConfig(n_pairs=120, n_holdout=30, seed=2)
    a, b = generation.build_dataset(SIM, cfg, task), generation.build_dataset(SIM, cfg, task)
    for x, y in ((a.pairs.img1, b.pairs.img1), (a.pairs.action, b.pairs.action), (a.holdout.images, b.holdout.images),
                 (a.pairs.state2, b.pairs.state2), (a.holdout.states, b.holdout.states)):
        assert np.array_equal(x, y)
    draw = task.draw_pairs(cfg)
    act = draw.is_action
    assert act.sum() == round(0.65 * 120) and (draw.action_id[~act] == -1).all()
    assert all(task.action_of_code(c) == u for c, u in zip(draw.action[act], draw.action_id[act]))
    assert np.array_equal(task.labels(draw.scene1), draw.state1)  # a state is its configuration's label
    assert np.array_equal(draw.state1[~act], draw.state2[~act])
    assert (draw.state1[act] == 0).mean() > 0.2  # episodes start from the flat shirt
    other = task.draw_pairs(cfg.model_copy(update={"seed": 3}))
    assert not np.array_equal(other.action, draw.action)
    assert episode_seed(2) not in (2, episode_seed(3))  # the episodes' generators are not the renderer's


def test_eight_fold_settings_and_too_many_bins_are_refused_with_fold_lines():
    with pytest.raises(ValueError, match="eight-fold model only"):
        TaskConfig.model_validate({"name": "folding", "folding": {"model": "fold_lines", "max_folds": 2}})
    with pytest.raises(ValueError, match="int16"):
        TaskConfig.model_validate({"name": "folding", "folding": {"model": "fold_lines", "bins": 14}})
    assert TaskConfig.model_validate("folding").folding.model == "eight_folds"
