"""The box-stacking task behind the :class:`sim.task.Task` interface (states: :mod:`sim.box.state`)."""

from __future__ import annotations

import numpy as np

from configs.schema import SimConfig
from sim.box import state
from sim.box.env import BoxStackEnv
from sim.box.scene import observe
from sim.collection import TableCollection


class BoxStackingTask(TableCollection):
    """The box-stacking task (:mod:`sim.box.state`, :mod:`sim.box.scene`, :mod:`sim.box.env`) behind
    the :class:`sim.task.Task` interface. Built without a ``sim`` config it is symbolic only (what
    scoring reads); rendering and the env then refuse with a clear error."""

    name = "box_stacking"
    state_note = "state = columns bottom-up"
    action_legend = "(pick col,level)->(place col,level)"
    redo_label: str | None = "Drops redone because a box toppled"

    def __init__(self, sim: SimConfig | None):
        self._sim = sim
        self._state = state
        self.n_states = state.N_STATES
        self.n_actions = state.N_ACTIONS

    @property
    def sim(self) -> SimConfig:
        if self._sim is None:
            raise ValueError("this box-stacking task was built without a sim config (symbolic only): "
                             "build it with get_task(task, sim) to render or act")
        return self._sim

    def transition_table(self) -> np.ndarray:
        return self._state.transition_table()

    def reverse_action(self, u: int) -> int | None:
        return self._state.reverse_action_id(u)

    def action_code(self, u: int) -> tuple[int, int, int, int]:
        return tuple(self._state.ACTIONS[u])  # type: ignore[return-value]

    def action_of_code(self, code) -> int | None:
        return self._state.ACTION_ID.get(self._state.Action(*(int(v) for v in code)))

    def configuration(self, state: int):
        return self._state.STATES[state]

    def equivalent(self, a, b) -> bool:
        return a == b

    def observe(self, state: int, rng: np.random.Generator) -> np.ndarray:
        return self.render(state, rng)[0]

    def render(self, state: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        return observe(self._state.STATES[state], rng, self.sim)

    def make_env(self) -> BoxStackEnv:
        return BoxStackEnv(self.sim)

    def describe_state(self, state: int) -> str:
        return str(self._state.STATES[state])

    def describe_action(self, u: int) -> str:
        return self.describe_code(self._state.ACTIONS[u])

    def describe_code(self, code: tuple[int, ...]) -> str:
        pc, pl, qc, ql = code
        return f"({pc},{pl})->({qc},{ql})"

    def goal_protocol(self, split: str = "test") -> None:
        return None  # plans are executed between test pairs

    def codes(self) -> np.ndarray:
        return np.array(self._state.ACTIONS, dtype=np.int64)

    def code_high(self) -> int:
        return self._state.N_COLUMNS - 1

    def record_action(self, u: int, rng: np.random.Generator) -> tuple[int, ...]:
        return self.action_code(u)

    def action_features(self) -> np.ndarray:
        """The four grid coordinates, each one-hot over {0, 1, 2}: 12 numbers (what is common to
        actions that share a pick or a place cell, which a one-hot over the 48 ids would hide)."""
        codes = self.codes()
        out = np.zeros((len(codes), 12), dtype=np.float32)
        for k in range(4):
            out[np.arange(len(codes)), 3 * k + codes[:, k]] = 1.0
        return out

    def reverse_ids(self) -> np.ndarray:
        return np.array([self._state.reverse_action_id(u) for u in range(self.n_actions)], dtype=np.int64)

    def sample_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.integers(0, self.n_states, size=n).astype(np.int16)

    def state_arrays(self, states: np.ndarray) -> np.ndarray:
        if len(states) == 0:
            return np.zeros((0, 3, 3), np.int8)
        return np.stack([self._state.STATES[s].grid() for s in states]).astype(np.int8)
