"""Gymnasium environment of the folding task (the closed loop and Explore act through it)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim.folding.task import FoldingTask


class FoldingEnv(gym.Env):
    """Pick-and-place folds of a T-shirt on a table, observed top-down as RGB images.

    ## Action Space
    ``Discrete(len(FOLDS))``: the fold id of :data:`sim.folding.task.FOLDS` (a pick bin and a place
    bin; ``task.action_code(u)`` gives its pixels).

    ## Observation Space
    ``Box(0, 255, (H, W, 3), uint8)``, H = W = ``sim.image_size``.

    ## Starting State
    Uniform over the task's states, or ``options={"state": index}``.

    ## Episode End
    Never on its own (the caller decides). A fold is carried out geometrically on the current
    configuration (:func:`sim.folding.cloth.fold`); an invalid one (off the cloth, moving nothing, off the
    table, or beyond the task's ``max_folds``) changes nothing and reports ``info["valid"] = False``.

    ``info`` carries the true ``state_index`` and ``configuration``: ground truth for scoring only.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, task: FoldingTask, render_mode: str | None = "rgb_array"):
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
        return {"state_index": self.state_index, "configuration": self.task.configuration(self.state_index), **extra}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        start = (options or {}).get("state")
        self._state = int(self.np_random.integers(self.task.n_states)) if start is None else int(start)
        if not 0 <= self._state < self.task.n_states:
            raise ValueError(f"state must be in 0..{self.task.n_states - 1}, got {start!r}")
        return self._observe(), self._info()

    def step(self, action: int):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be a fold id in 0..{self.task.n_actions - 1}, got {action!r}")
        result = self.task.apply(self.task.configuration(self.state_index), int(action))
        nxt = -1 if result is None else self.task.state_of(result)
        valid = nxt >= 0 and nxt != self.state_index
        if valid:
            self._state = nxt  # continue from the state's representative configuration
        return self._observe(), 0.0, False, False, self._info(valid=valid, action=int(action))

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array" and self._obs is not None:
            return self._obs.copy()
        return None

    def close(self) -> None:
        self._obs = None
