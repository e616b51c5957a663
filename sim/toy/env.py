"""Gymnasium environment of the toy task (the closed loop and Explore act through it)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim.toy.task import ToyTask


class ToyEnv(gym.Env):
    """A token on a ring of cells, observed as RGB images.

    ## Action Space
    ``Discrete(task.n_actions)``: a move to a neighbouring ring cell (``task.action_code(u)``).

    ## Observation Space
    ``Box(0, 255, (H, W, 3), uint8)``, H = W = ``sim.image_size``.

    ## Starting State
    Uniform over the ring, or ``options={"state": index}``.

    ## Episode End
    Never on its own. A move from a cell the token is not on changes nothing and reports
    ``info["valid"] = False``. ``info["state_index"]`` is the true state: for scoring only.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, task: ToyTask, render_mode: str | None = "rgb_array"):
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

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        start = (options or {}).get("state")
        self._state = int(self.np_random.integers(self.task.n_states)) if start is None else int(start)
        if not 0 <= self._state < self.task.n_states:
            raise ValueError(f"state must be in 0..{self.task.n_states - 1}, got {start!r}")
        return self._observe(), {"state_index": self.state_index}

    def step(self, action: int):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be a move id in 0..{self.task.n_actions - 1}, got {action!r}")
        nxt = int(self.task.transition_table()[self.state_index, int(action)])
        valid = nxt >= 0
        if valid:
            self._state = nxt
        return self._observe(), 0.0, False, False, {"state_index": self.state_index, "valid": valid,
                                                    "action": int(action)}

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array" and self._obs is not None:
            return self._obs.copy()
        return None

    def close(self) -> None:
        self._obs = None
