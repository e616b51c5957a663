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
from configs.task_schema import FoldingConfig, TaskName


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

    def action_of_code(self, code) -> int | None:
        """The action whose code this is (the inverse of :meth:`action_code`; folding bins pixels), or None."""
        ...

    def make_env(self) -> Any:
        """A Gymnasium env whose ``step(u)`` carries ``u`` out; ``info["state_index"]``, ``info["valid"]``."""
        ...

    def describe_state(self, state: int) -> str: ...

    def describe_action(self, u: int) -> str: ...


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
        from sim.scene import observe

        return observe(self._state.STATES[state], rng, self.sim)[0]

    def make_env(self):
        from sim.env import BoxStackEnv

        return BoxStackEnv(self.sim)

    def describe_state(self, state: int) -> str:
        return str(self._state.STATES[state])

    def describe_action(self, u: int) -> str:
        pc, pl, qc, ql = self._state.ACTIONS[u]
        return f"({pc},{pl})->({qc},{ql})"


TASKS: tuple[str, ...] = ("box_stacking", "folding")


def get_task(name: TaskName | str, sim: SimConfig | None = None, folding: FoldingConfig | None = None) -> Task:
    """The task called ``name``, built from its configs."""
    if name == "box_stacking":
        return BoxStackingTask(sim)
    if name == "folding":
        from sim.folding import FoldingTask

        return FoldingTask(folding, sim)
    raise ValueError(f"unknown task {name!r} (one of {', '.join(TASKS)})")
