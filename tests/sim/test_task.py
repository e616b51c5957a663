"""One interface suite, run on every task (sim.task)."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from configs.schema import DatasetConfig, SimConfig
from sim.task import TASKS, Task, get_task

SIM = SimConfig(image_size=32)


@pytest.fixture(scope="module", params=TASKS)
def task(request) -> Task:
    return get_task(request.param, SIM)


def test_is_a_task_with_a_consistent_transition_table(task):
    assert isinstance(task, Task)
    table = task.transition_table()
    assert table.shape == (task.n_states, task.n_actions)
    assert table.min() >= -1 and table.max() < task.n_states
    assert (table[0] >= 0).any()  # state 0 (box: a state; folding: the flat shirt) is no dead end
    assert not (table == np.arange(task.n_states)[:, None]).any()  # a valid action changes the state


def test_action_codes_round_trip_and_reverses_are_involutions(task):
    for u in range(task.n_actions):
        assert task.action_of_code(task.action_code(u)) == u
        r = task.reverse_action(u)
        if r is not None:
            assert task.reverse_action(r) == u
        assert task.describe_action(u)
    assert task.action_of_code((999, 999, 999, 999)) is None


def test_a_draw_follows_the_table_records_its_actions_and_renders(task):
    cfg = DatasetConfig(n_pairs=40, n_holdout=10, seed=1)
    draw = task.draw_pairs(cfg)
    act = draw.is_action
    assert act.sum() == round(cfg.action_fraction * 40)
    assert (task.transition_table()[draw.state1[act], draw.action_id[act]] == draw.state2[act]).all()
    assert (draw.action_id[~act] == -1).all() and np.array_equal(draw.state1[~act], draw.state2[~act])
    assert all(task.action_of_code(c) == u for c, u in zip(draw.action[act], draw.action_id[act]))
    assert (draw.action[~act] == -1).all() and len(draw.scene1) == len(draw.grid2) == 40
    image, _ = task.render_scene(draw.scene2[0], np.random.default_rng(0))
    assert image.shape == (32, 32, 3)
    holdout = task.draw_holdout(cfg)
    assert len(holdout.states) == len(holdout.scenes) == len(holdout.grids) == 10
    assert np.array_equal(holdout.states, task.draw_holdout(cfg).states)
    assert task.action_set().shape == (task.n_actions,) and task.action_set().all()


def test_observations_are_noisy_images_and_seeded(task):
    a = task.observe(0, np.random.default_rng(1))
    b = task.observe(0, np.random.default_rng(1))
    c = task.observe(0, np.random.default_rng(2))
    assert a.shape == (32, 32, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert task.describe_state(0)


def test_the_env_carries_actions_out_as_the_table_says(task):
    env = task.make_env()
    table = task.transition_table()
    rng = np.random.default_rng(0)
    for s in rng.choice(task.n_states, min(12, task.n_states), replace=False):
        for u in rng.choice(task.n_actions, 4, replace=False):
            _, info = env.reset(seed=int(s), options={"state": int(s)})
            assert info["state_index"] == s
            _, _, terminated, truncated, info = env.step(int(u))
            assert info["valid"] == (table[s, u] >= 0)
            assert info["state_index"] == (table[s, u] if table[s, u] >= 0 else s)
            assert not terminated and not truncated


def test_gymnasium_env_checker(task):
    check_env(task.make_env(), skip_render_check=True)


def test_unknown_task_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown task 'laundry'"):
        get_task("laundry", SIM)


def test_the_arrays_a_pipeline_reads(task):
    codes = task.codes()
    assert codes.shape == (task.n_actions, 4) and codes.min() >= 0 and codes.max() <= task.code_high()
    feats = task.action_features()
    assert feats.shape[0] == task.n_actions and len({f.tobytes() for f in feats}) == task.n_actions
    rev = task.reverse_ids()
    assert all(r == (-1 if task.reverse_action(u) is None else task.reverse_action(u)) for u, r in enumerate(rev))
    rng = np.random.default_rng(0)
    states = task.sample_states(rng, 50)
    assert states.dtype == np.int16 and states.min() >= 0 and states.max() < task.n_states
    assert len(task.state_arrays(states)) == 50 and len(task.state_arrays(states[:0])) == 0
    for u in range(task.n_actions):
        assert task.action_of_code(task.record_action(u, rng)) == u


def test_a_task_config_can_be_a_name():
    from configs.schema import TaskConfig

    assert TaskConfig.model_validate("folding").name == "folding"
    assert get_task(TaskConfig.model_validate("folding"), None).name == "folding"


def test_a_symbolic_task_refuses_to_render():
    for name in TASKS:
        task = get_task(name, None)
        assert task.transition_table().shape == (task.n_states, task.n_actions)
        with pytest.raises(ValueError, match="without a sim config"):
            task.observe(0, np.random.default_rng(0))


def test_every_task_answers_what_the_glue_asks(task):
    """Execution cases, plot captions and the card's notes come from the task, never from its name."""
    protocol = task.goal_protocol()
    if protocol is not None:
        start, goals = protocol
        assert 0 <= start < task.n_states and goals and all(0 <= g < task.n_states for g in goals)
        same_start, others = task.goal_protocol("validation")  # for choosing settings: other goals
        assert same_start == start and others and not set(others) & set(goals) and len(set(others)) == len(others)
    else:
        assert task.goal_protocol("validation") is None
    assert isinstance(task.state_note, str) and task.action_legend
    assert task.redo_label is None or task.redo_label
    for u in range(task.n_actions):
        assert task.describe_code(task.action_code(u)) == task.describe_action(u)
