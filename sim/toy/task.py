"""The toy task: a token walks around a ring of cells (a few states, flat colours, tiny models).

It exists so that the whole pipeline (data, Mapping Module, roadmap, ACE, closed loop) can run
end to end in seconds and *plan successfully*, which the box-stacking smoke profile cannot:
tests on it assert real scores. Nothing in it is tuned to the paper.

The board is a grid of ``columns x rows`` cells; the ring is its border, walked clockwise from
the top-left cell (a 4 x 3 board: 10 cells, so 10 states and shortest plans of 0-5 actions,
2.5 on average over random pairs). State ``s`` is the token on ring cell ``s``. An action moves
the token to a neighbouring ring cell: its code is ``(from column, from row, to column, to row)``
(pick, then place, as in the other tasks), valid only where the token is; the reverse move undoes
it. An observation is the board in one flat colour with the token in another, the token shifted
by a little jitter, under a random brightness and sensor noise.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from configs.schema import SimConfig
from sim.collection import TableCollection

BOARD_COLOUR = np.array([0.82, 0.80, 0.74])
TOKEN_COLOUR = np.array([0.80, 0.22, 0.16])
TOKEN_SIZE = 0.8  # side of the token, in cells
JITTER = 0.12  # max shift of the token from its cell's centre, in cells


def ring_cells(columns: int, rows: int) -> tuple[tuple[int, int], ...]:
    """The border cells (column, row) of a ``columns x rows`` board, clockwise from (0, 0)."""
    top = [(c, 0) for c in range(columns)]
    right = [(columns - 1, r) for r in range(1, rows)]
    bottom = [(c, rows - 1) for c in range(columns - 2, -1, -1)]
    left = [(0, r) for r in range(rows - 2, 0, -1)]
    return tuple(top + right + bottom + left)


class ToyTask(TableCollection):
    """The ring task behind the :class:`sim.task.Task` interface."""

    name = "toy"
    state_note = "state = ring cell (column, row)"
    action_legend = "(from col,row)->(to col,row)"
    redo_label: str | None = None

    def __init__(self, sim: SimConfig | None, env: Callable[[ToyTask], gym.Env], columns: int = 4, rows: int = 3):
        if columns < 2 or rows < 2:
            raise ValueError(f"the toy board needs at least 2 x 2 cells, got {columns} x {rows}")
        self._sim = sim
        self._env = env
        self.columns, self.rows = columns, rows
        self.cells = ring_cells(columns, rows)
        self.n_states = len(self.cells)
        n = self.n_states
        moves = sorted({(*self.cells[s], *self.cells[(s + d) % n]) for s in range(n) for d in (1, -1)})
        self._codes = np.array(moves, dtype=np.int64)
        self._action_id = {tuple(int(v) for v in c): u for u, c in enumerate(moves)}
        self.n_actions = len(moves)
        cell_state = {c: s for s, c in enumerate(self.cells)}
        table = np.full((n, self.n_actions), -1, dtype=np.int64)
        for u, (fc, fr, tc, tr) in enumerate(moves):
            table[cell_state[(fc, fr)], u] = cell_state[(tc, tr)]
        table.setflags(write=False)
        self._table = table

    @property
    def sim(self) -> SimConfig:
        if self._sim is None:
            raise ValueError("this toy task was built without a sim config (symbolic only): "
                             "build it with get_task(task, sim) to render or act")
        return self._sim

    # --- symbolic side ----------------------------------------------------------------
    def transition_table(self) -> np.ndarray:
        return self._table

    def reverse_action(self, u: int) -> int | None:
        fc, fr, tc, tr = self._codes[u]
        return self._action_id.get((int(tc), int(tr), int(fc), int(fr)))

    def reverse_ids(self) -> np.ndarray:
        return np.array([self.reverse_action(u) for u in range(self.n_actions)], dtype=np.int64)

    def goal_protocol(self, split: str = "test") -> None:
        return None  # plans are executed between test pairs

    def sample_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.integers(0, self.n_states, size=n).astype(np.int16)

    def state_arrays(self, states: np.ndarray) -> np.ndarray:
        out = np.zeros((len(states), self.rows, self.columns), np.int8)
        for i, s in enumerate(np.asarray(states, np.int64)):
            c, r = self.cells[s]
            out[i, r, c] = 1
        return out

    # --- actions --------------------------------------------------------------------------
    def action_code(self, u: int) -> tuple[int, ...]:
        return tuple(int(v) for v in self._codes[u])

    def action_of_code(self, code) -> int | None:
        return self._action_id.get(tuple(int(v) for v in code))

    def record_action(self, u: int, rng: np.random.Generator) -> tuple[int, ...]:
        return self.action_code(u)

    def codes(self) -> np.ndarray:
        return self._codes.copy()

    def code_high(self) -> int:
        return max(self.columns, self.rows) - 1

    def action_features(self) -> np.ndarray:
        """Each of the four coordinates one-hot over ``0..code_high``."""
        k = self.code_high() + 1
        out = np.zeros((self.n_actions, 4 * k), dtype=np.float32)
        for j in range(4):
            out[np.arange(self.n_actions), k * j + self._codes[:, j]] = 1.0
        return out

    def describe_state(self, state: int) -> str:
        c, r = self.cells[state]
        return f"({c},{r})"

    def describe_action(self, u: int) -> str:
        return self.describe_code(self.action_code(u))

    def describe_code(self, code: tuple[int, ...]) -> str:
        fc, fr, tc, tr = (int(v) for v in code)
        return f"({fc},{fr})->({tc},{tr})"

    # --- observations -----------------------------------------------------------------------
    def observe(self, state: int, rng: np.random.Generator) -> np.ndarray:
        """The board with the token on ring cell ``state``: flat colours, jitter, brightness, noise."""
        size, k = self.sim.image_size, self.sim.supersample
        n = size * k
        pitch = 1.0 / max(self.columns, self.rows)  # cells are square; the board is centred
        x0, y0 = (1.0 - pitch * self.columns) / 2, (1.0 - pitch * self.rows) / 2
        c, r = self.cells[state]
        dx, dy = rng.uniform(-JITTER, JITTER, 2)
        cx, cy = x0 + pitch * (c + 0.5 + dx), y0 + pitch * (r + 0.5 + dy)
        u, v = _pixel_grid(n)
        half = pitch * TOKEN_SIZE / 2
        on = (np.abs(u - cx) <= half)[None, :] & (np.abs(v - cy) <= half)[:, None]
        img = np.empty((n, n, 3), np.float32)
        img[:] = BOARD_COLOUR
        img[on] = TOKEN_COLOUR
        img *= float(rng.uniform(*self.sim.brightness))
        img = img.reshape(size, k, size, k, 3).mean(axis=(1, 3))
        img += rng.normal(0.0, self.sim.noise_std, img.shape).astype(np.float32)
        return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)

    def render(self, state: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        return self.observe(state, rng), 0

    def make_env(self) -> gym.Env:
        return self._env(self)


@functools.lru_cache(maxsize=8)
def _pixel_grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    c = (np.arange(n) + 0.5) / n
    return c, c
