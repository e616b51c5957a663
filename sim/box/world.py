"""Physical scene of a box-stacking state: drop the boxes into their cells and settle them.

Each observation of a state gets its own pymunk world: every box is dropped into its
cell with a random horizontal offset of up to ``jitter`` x the cell pitch (the paper's
"about 17% random noise in the positioning of the boxes in each cell") and the world is
stepped with a fixed time step until it is at rest. A scene that does not settle with
every box in its cell, in its stack order and resting on its support raises
:class:`SettlingError`; nothing unsettled is ever rendered.

World units: the cell pitch is 1.0, the table top is y = 0, column c is centred at
x = c - 1, y grows upwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk

from configs.schema import SimConfig
from sim.box.state import N_LEVELS, BoxState

# Physical constants that are not configuration (the configurable ones are in SimConfig).
DROP_GAP = 0.002  # gap under each box at drop time, in cell pitches
REST_SPEED = 0.01  # a body at rest moves slower than this (pitches/s) ...
REST_STEPS = 6  # ... for this many consecutive steps
GRAVITY = 9.81 * 4  # pitches/s^2 (a cell pitch of about 25 cm)
MAX_TILT_DEG = 8.0  # a settled box tilted more than this is a failure


class SettlingError(RuntimeError):
    """The scene did not come to rest with every box in its cell."""


@dataclass(frozen=True)
class SettledScene:
    """Where the boxes came to rest.

    Attributes:
        state: the symbolic state that was simulated.
        box_ids: (n,) box id of each body.
        positions: (n, 2) centre of each box, world units.
        angles: (n,) rotation of each box, radians.
        steps: physics steps until rest.
    """

    state: BoxState
    box_ids: np.ndarray
    positions: np.ndarray
    angles: np.ndarray
    steps: int


def column_centre(col: int) -> float:
    return float(col - 1)


def settle_state(state: BoxState, rng: np.random.Generator, cfg: SimConfig) -> SettledScene:
    """Drop the boxes of ``state`` into their cells with random offsets and let them settle.

    Args:
        state: the symbolic state to build.
        rng: source of the horizontal drop offsets.
        cfg: the configurable physics (box size, jitter, time step, step limit, friction).

    Returns:
        The settled scene.

    Raises:
        SettlingError: the world did not come to rest in ``cfg.max_steps`` steps, or a
            box left its cell, its stack order or its support.
    """
    size = cfg.box_size
    space = pymunk.Space()
    space.gravity = (0.0, -GRAVITY)
    ground = pymunk.Segment(space.static_body, (-5.0, -0.05), (5.0, -0.05), 0.05)
    ground.friction = cfg.friction
    space.add(ground)

    bodies, box_ids, cells = [], [], []
    mass = 1.0
    moment = pymunk.moment_for_box(mass, (size, size))
    for col, stack in enumerate(state.columns):
        for level, box in enumerate(stack):
            body = pymunk.Body(mass, moment)
            x = column_centre(col) + rng.uniform(-cfg.jitter, cfg.jitter)
            y = level * (size + DROP_GAP) + DROP_GAP + size / 2
            body.position = (x, y)
            shape = pymunk.Poly.create_box(body, (size, size))
            shape.friction = cfg.friction
            shape.elasticity = 0.0
            space.add(body, shape)
            bodies.append(body)
            box_ids.append(box)
            cells.append((col, level))

    calm = 0
    steps = 0
    while steps < cfg.max_steps:
        space.step(cfg.dt)
        steps += 1
        fastest = max(
            max(abs(b.velocity.x), abs(b.velocity.y), abs(b.angular_velocity) * size) for b in bodies
        )
        calm = calm + 1 if fastest < REST_SPEED else 0
        if calm >= REST_STEPS:
            break
    else:
        raise SettlingError(f"state {state}: not at rest after {cfg.max_steps} steps")

    positions = np.array([[b.position.x, b.position.y] for b in bodies], dtype=np.float64)
    angles = np.array([b.angle for b in bodies], dtype=np.float64)
    _check_settled(state, cells, positions, angles, cfg)
    return SettledScene(state, np.array(box_ids, dtype=np.int8), positions, angles, steps)


def _check_settled(
    state: BoxState,
    cells: list[tuple[int, int]],
    positions: np.ndarray,
    angles: np.ndarray,
    cfg: SimConfig,
) -> None:
    size = cfg.box_size
    tol = 0.05 * size
    for (col, level), (x, y), angle in zip(cells, positions, angles):
        where = f"state {state}: box at column {col}, level {level}"
        if abs(x - column_centre(col)) > 0.5:
            raise SettlingError(f"{where} left its cell (x offset {x - column_centre(col):+.2f})")
        if abs(math.degrees(angle)) > MAX_TILT_DEG:
            raise SettlingError(f"{where} tilted by {math.degrees(angle):.1f} degrees")
        if not level * size - tol <= y - size / 2 <= level * size + tol:
            raise SettlingError(f"{where} is not resting on its support (bottom at {y - size / 2:.3f})")
        if level >= N_LEVELS:
            raise SettlingError(f"{where} is above the grid")
