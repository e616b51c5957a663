"""One observation of a state: settle the physics, then render (the only sim entry point
the rest of the project needs besides the symbolic state)."""

from __future__ import annotations

import numpy as np

from configs.schema import SimConfig
from sim.box.render import render_scene
from sim.box.state import BoxState
from sim.box.world import SettledScene, SettlingError, settle_state


def settle_with_retries(
    state: BoxState, rng: np.random.Generator, cfg: SimConfig
) -> tuple[SettledScene, int]:
    """Settle ``state``, drawing fresh drop offsets when a box topples.

    A box dropped near the edge of the one below it can topple, as it would for a robot;
    such a scene is never rendered. Returns the scene and how many drops were redone.

    Raises:
        SettlingError: no attempt in ``cfg.max_settle_attempts`` settled.
    """
    errors = []
    for attempt in range(cfg.max_settle_attempts):
        try:
            return settle_state(state, rng, cfg), attempt
        except SettlingError as err:
            errors.append(str(err))
    raise SettlingError(
        f"state {state} did not settle in {cfg.max_settle_attempts} attempts; last: {errors[-1]}"
    )


def observe(state: BoxState, rng: np.random.Generator, cfg: SimConfig) -> tuple[np.ndarray, int]:
    """Render one noisy observation of ``state``; returns (image, redone drops)."""
    scene, redone = settle_with_retries(state, rng, cfg)
    return render_scene(scene, rng, cfg), redone
