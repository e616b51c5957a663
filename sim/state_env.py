"""What the Gymnasium environments of the discrete tasks share: a true state index, a reset to a
given or a random state, an observation rendered by the task, and ``rgb_array`` rendering.

A subclass (:class:`sim.folding.env.FoldingEnv`, :class:`sim.toy.env.ToyEnv`) says how an action is
carried out (:meth:`StateIndexEnv.step`); the task renders the observation of each state.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class StateIndexEnv(gym.Env):
    """An env over ``task.n_states`` states and ``task.n_actions`` actions, observed as RGB images."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, task: Any, render_mode: str | None = "rgb_array"):
        self.task = task
        self.render_mode = render_mode
        size = task.sim.image_size
        self.action_space = spaces.Discrete(task.n_actions)
        self.observation_space = spaces.Box(0, 255, (size, size, 3), dtype=np.uint8)
        self._state: int | None = None
        self._obs: np.ndarray | None = None

    @property
    def state_index(self) -> int:
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self._state

    def _observe(self) -> np.ndarray:
        self._obs = self.task.observe(self.state_index, self.np_random)
        return self._obs

    def _info(self, **extra: Any) -> dict[str, Any]:
        return {"state_index": self.state_index, **extra}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        start = (options or {}).get("state")
        self._state = int(self.np_random.integers(self.task.n_states)) if start is None else int(start)
        if not 0 <= self._state < self.task.n_states:
            raise ValueError(f"state must be in 0..{self.task.n_states - 1}, got {start!r}")
        return self._observe(), self._info()

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array" and self._obs is not None:
            return self._obs.copy()
        return None

    def close(self) -> None:
        self._obs = None
