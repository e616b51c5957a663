"""Gymnasium-style box-stacking environment, used by Explore (ACE Algorithm 3)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from configs.schema import SimConfig
from sim.box.scene import observe
from sim.box.state import ACTIONS, N_ACTIONS, N_STATES, STATES, BoxState


class BoxStackEnv(gym.Env):
    """Pick-and-place on a 3x3 grid of 4 unique boxes, observed as RGB images.

    ## Description
    The front view of 3 table columns x 3 levels holding 4 unique boxes. Each step moves
    one box; every observation is freshly settled with pymunk (random drop offsets) and
    rendered with random lighting, so two observations of one state differ.

    ## Action Space
    ``Discrete(48)``: the action id of :data:`sim.box.state.ACTIONS`, i.e.
    (pick_col, pick_level, place_col, place_level) with levels from the ground.

    ## Observation Space
    ``Box(0, 255, (H, W, 3), uint8)``, H = W = ``SimConfig.image_size``.

    ## Starting State
    Uniform over the 288 states, or ``options={"state": BoxState | index}``.

    ## Episode End
    Never terminates on its own (``terminated`` and ``truncated`` stay False); the caller
    decides when to reset. An invalid action leaves the state unchanged and is reported
    in ``info["valid"] = False`` (the observation is re-rendered, as a camera would).

    ``info`` always carries the true ``state`` (a :class:`BoxState`) and ``state_index``:
    ground truth for scoring only.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, cfg: SimConfig, render_mode: str | None = "rgb_array"):
        self.cfg = cfg
        self.render_mode = render_mode
        size = self.cfg.image_size
        self.action_space = spaces.Discrete(N_ACTIONS)
        self.observation_space = spaces.Box(0, 255, (size, size, 3), dtype=np.uint8)
        self._state: BoxState | None = None
        self._obs: np.ndarray | None = None

    @property
    def state(self) -> BoxState:
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self._state

    @property
    def state_index(self) -> int:
        """The true state's index (ground truth, as ``info["state_index"]``)."""
        return self.state.index

    def _observe(self) -> np.ndarray:
        self._obs, _ = observe(self.state, self.np_random, self.cfg)
        return self._obs

    def _info(self, **extra: Any) -> dict[str, Any]:
        return {"state": self.state, "state_index": self.state.index, **extra}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        start = (options or {}).get("state")
        if start is None:
            self._state = STATES[int(self.np_random.integers(N_STATES))]
        elif isinstance(start, BoxState):
            self._state = start
        else:
            self._state = STATES[int(start)]
        return self._observe(), self._info()

    def step(self, action: int):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an id in 0..{N_ACTIONS - 1}, got {action!r}")
        a = ACTIONS[int(action)]
        valid = self.state.is_valid(a)
        if valid:
            self._state = self.state.apply(a)
        return self._observe(), 0.0, False, False, self._info(valid=valid, action=a)

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            return None if self._obs is None else self._obs.copy()
        return None

    def close(self) -> None:
        self._obs = None
