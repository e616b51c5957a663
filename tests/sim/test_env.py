import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from configs.schema import SimConfig
from sim.box.env import BoxStackEnv
from sim.box.state import ACTIONS, STATES, Action, BoxState, action_id

CFG = SimConfig(image_size=24)


def test_check_env_passes():
    check_env(BoxStackEnv(CFG), skip_render_check=True)


def test_same_seed_same_images_after_reset_and_steps():
    runs = []
    for _ in range(2):
        env = BoxStackEnv(CFG)
        obs, info = env.reset(seed=11)
        frames = [obs]
        for u in (3, 17, 40):
            frames.append(env.step(u)[0])
        runs.append((frames, info["state_index"]))
    assert runs[0][1] == runs[1][1]
    assert all(np.array_equal(a, b) for a, b in zip(runs[0][0], runs[1][0]))


def test_scripted_pick_and_place():
    env = BoxStackEnv(CFG)
    start = BoxState(((0, 1), (2,), (3,)))
    _, info = env.reset(seed=0, options={"state": start})
    assert info["state"] == start
    _, _, terminated, truncated, info = env.step(action_id(Action(0, 1, 2, 1)))
    assert info["valid"] and info["state"] == BoxState(((0,), (2,), (3, 1)))
    assert not terminated and not truncated


def test_invalid_action_leaves_the_state_unchanged():
    env = BoxStackEnv(CFG)
    _, info = env.reset(seed=0, options={"state": 5})
    before = info["state"]
    invalid = next(u for u in range(48) if not STATES[5].is_valid(ACTIONS[u]))
    obs, _, _, _, info = env.step(invalid)
    assert info["valid"] is False and info["state"] == before
    with pytest.raises(ValueError):
        env.step(48)
