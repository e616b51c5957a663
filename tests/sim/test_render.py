import numpy as np

from configs.schema import SimConfig
from sim.box.render import box_colours
from sim.box.scene import observe
from sim.box.state import STATES


def test_shape_dtype_and_determinism():
    cfg = SimConfig(image_size=48)
    a, _ = observe(STATES[7], np.random.default_rng(3), cfg)
    b, _ = observe(STATES[7], np.random.default_rng(3), cfg)
    assert a.shape == (48, 48, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)


def test_noise_differs_but_keeps_states_apart():
    cfg = SimConfig(image_size=32)
    rng = np.random.default_rng(0)
    states = [STATES[i] for i in (0, 50, 101, 170, 233, 287)]
    renders = {st: [observe(st, rng, cfg)[0].astype(float) for _ in range(4)] for st in states}
    same, diff = [], []
    for st in states:
        r = renders[st]
        assert not np.array_equal(r[0], r[1])  # lighting and offsets differ
        same += [np.abs(r[i] - r[j]).mean() for i in range(4) for j in range(i + 1, 4)]
        for other in states:
            if other != st:
                diff += [np.abs(r[0] - renders[other][k]).mean() for k in range(4)]
    assert np.mean(same) < np.mean(diff)


def test_distinctness_controls_how_alike_the_boxes_look():
    assert np.allclose(box_colours(0.0), box_colours(0.0).mean(axis=0))
    spread = [np.ptp(box_colours(d), axis=0).sum() for d in (0.2, 0.5, 1.0)]
    assert spread[0] < spread[1] < spread[2]
