import numpy as np
import pytest

from configs.schema import SimConfig
from sim.box.state import STATES
from sim.box.world import MAX_TILT_DEG, SettlingError, column_centre, settle_state


def test_settled_boxes_sit_in_their_cells_in_order_and_never_float():
    rng = np.random.default_rng(0)
    params = SimConfig()
    settled = 0
    for i in rng.choice(len(STATES), size=60, replace=False):
        state = STATES[i]
        try:
            scene = settle_state(state, rng, params)
        except SettlingError:
            continue  # a toppled drop is reported, never returned
        settled += 1
        k = 0
        for col, stack in enumerate(state.columns):
            for level, box in enumerate(stack):
                x, y = scene.positions[k]
                assert scene.box_ids[k] == box
                assert abs(x - column_centre(col)) < 0.5  # inside its cell
                bottom = y - params.box_size / 2
                assert bottom == pytest.approx(level * params.box_size, abs=0.02)  # on its support
                assert abs(scene.angles[k]) < np.radians(MAX_TILT_DEG)
                k += 1
    assert settled >= 50


def test_offsets_are_random_within_the_jitter():
    rng = np.random.default_rng(1)
    params = SimConfig()
    xs = [settle_state(STATES[0], rng, params).positions[:, 0] for _ in range(20)]
    xs = np.array(xs)
    assert xs.std(axis=0).min() > 0.02  # boxes do move
    centres = np.array([column_centre(c) for c, st in enumerate(STATES[0].columns) for _ in st])
    assert np.abs(xs - centres).max() <= params.jitter + 0.02


def test_a_scene_that_cannot_settle_is_reported():
    with pytest.raises(SettlingError, match="not at rest"):
        short = SimConfig().model_copy(update={"max_steps": 2})  # below what validation allows
        settle_state(STATES[0], np.random.default_rng(0), short)
    # Offsets far beyond the paper's 17% topple stacks; every failure raises.
    rng = np.random.default_rng(2)
    wild = SimConfig().model_copy(update={"jitter": 0.45})
    tall = next(st for st in STATES if max(st.heights) == 3)
    failures = 0
    for _ in range(30):
        try:
            settle_state(tall, rng, wild)
        except SettlingError:
            failures += 1
    assert failures > 0
