"""The task interface both simulated tasks implement, and the registry that builds them.

A task is a finite set of states (indices 0..n_states-1) and of actions (ids 0..n_actions-1)
with a true transition table, a renderer of noisy observations, an action code (the
coordinates a pair records and the LPM reads), a Gymnasium environment that carries actions
out, and ground-truth equivalence of configurations. Everything here is ground truth: data
generation and scoring use it; a model or a selection rule never does.

    task = get_task("folding", sim=SimConfig(), folding=FoldingConfig())
    env = task.make_env(); obs, info = env.reset(seed=0, options={"state": 0})
    obs, _, _, _, info = env.step(u)      # info["state_index"], info["valid"]
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from configs.schema import SimConfig
from configs.task_schema import FoldingConfig, TaskConfig, TaskName


@runtime_checkable
class Task(Protocol):
    """What ace_tasks and flows may know of a task."""

    name: str
    n_states: int
    n_actions: int

    def transition_table(self) -> np.ndarray:
        """``T[s, u]``: the state action ``u`` leads to from state ``s``, or -1 if invalid there."""
        ...

    def reverse_action(self, u: int) -> int | None:
        """The action that undoes ``u`` (where valid), or None if the task has none."""
        ...

    def action_code(self, u: int) -> tuple[int, ...]:
        """The coordinates of action ``u`` (box: grid cells; folding: pick/place pixels)."""
        ...

    def observe(self, state: int, rng: np.random.Generator) -> np.ndarray:
        """One noisy RGB observation ``uint8 (H, W, 3)`` of ``state``."""
        ...

    def render(self, state: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        """:meth:`observe`, and how many physics attempts were redone (box: a toppled drop; else 0)."""
        ...

    def action_of_code(self, code) -> int | None:
        """The action whose code this is (the inverse of :meth:`action_code`; folding bins pixels), or None."""
        ...

    def make_env(self) -> Any:
        """A Gymnasium env whose ``step(u)`` carries ``u`` out; ``info["state_index"]``, ``info["valid"]``."""
        ...

    def describe_state(self, state: int) -> str: ...

    def describe_action(self, u: int) -> str: ...

    def codes(self) -> np.ndarray:
        """``(n_actions, 4)`` action codes, row u = :meth:`action_code` of u."""
        ...

    def code_high(self) -> int:
        """The largest value of an action code's coordinates (a mean action is clipped to it)."""
        ...

    def record_action(self, u: int, rng: np.random.Generator) -> tuple[int, ...]:
        """The code a pair records for action u (box: exact; folding: pixels scattered in their bins)."""
        ...

    def action_features(self) -> np.ndarray:
        """``(n_actions, k)`` float32: what the LPM reads of each action."""
        ...

    def reverse_ids(self) -> np.ndarray:
        """``(n_actions,)``: :meth:`reverse_action` of each action, -1 where there is none."""
        ...

    def sample_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``(n,) int16`` states the data collection visits (box: uniform; folding: along folding sequences)."""
        ...

    def state_arrays(self, states: np.ndarray) -> np.ndarray:
        """A small ground-truth picture of each state (box: the 3x3 grid; folding: a 16x16 layer-count map)."""
        ...


class BoxStackingTask:
    """The box-stacking task (sim.state, sim.scene, sim.env) behind the :class:`Task` interface."""

    name = "box_stacking"

    def __init__(self, sim: SimConfig | None = None):
        from sim import state

        self.sim = sim or SimConfig()
        self._state = state
        self.n_states = state.N_STATES
        self.n_actions = state.N_ACTIONS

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
        from sim.scene import observe

        return observe(self._state.STATES[state], rng, self.sim)

    def make_env(self):
        from sim.env import BoxStackEnv

        return BoxStackEnv(self.sim)

    def describe_state(self, state: int) -> str:
        return str(self._state.STATES[state])

    def describe_action(self, u: int) -> str:
        pc, pl, qc, ql = self._state.ACTIONS[u]
        return f"({pc},{pl})->({qc},{ql})"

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


def pick_groups(task: Task) -> np.ndarray:
    """``(n_actions,)``: a group id per action, equal for actions with the same pick (the first two
    coordinates of every task's action code are its pick)."""
    return np.unique(task.codes()[:, :2], axis=0, return_inverse=True)[1].ravel()


TASKS: tuple[str, ...] = ("box_stacking", "folding")


def get_task(name: TaskName | TaskConfig | str = "box_stacking", sim: SimConfig | None = None,
             folding: FoldingConfig | None = None) -> Task:
    """The task called ``name`` (or described by a :class:`TaskConfig`), built from its configs.

    ``sim`` is needed only to render (observations, the env); the symbolic side does not read it.
    """
    if isinstance(name, TaskConfig):
        spec: TaskConfig = name
        name, folding = spec.name, spec.folding
    if name == "box_stacking":
        return BoxStackingTask(sim)
    if name == "folding":
        from sim.folding import FoldingTask

        return FoldingTask(folding, sim)
    raise ValueError(f"unknown task {name!r} (one of {', '.join(TASKS)})")
