"""Gymnasium environment of folding v2 (the closed loop and Explore act through it)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from sim.folding.cloth import Cloth
from sim.folding.lines import Noise, execute
from sim.folding.lines_task import FoldLinesTask
from sim.state_env import StateIndexEnv


class FoldLinesEnv(StateIndexEnv):
    """Pick-and-place folds of a T-shirt with a robot's noise, observed top-down as RGB images.

    ## Action Space
    ``Discrete(bins ** 4)``: a binned (pick, place) id (:mod:`sim.folding.lines_task`); the robot
    grasps in the pick bin where a canonical fold would (``task.command``) and folds with its
    jitter and slip (:func:`sim.folding.lines.execute`).

    ## Observation Space
    ``Box(0, 255, (H, W, 3), uint8)``, H = W = ``sim.image_size``.

    ## Starting State
    ``options={"state": s}``: state s's nominal configuration; otherwise the end of a random
    episode of 0 to 3 folds.

    ## Episode End
    Never on its own (the caller decides). The configuration a fold actually leaves carries on (no
    snapping), even one that leaves the label as it was. ``info["valid"]`` says, as the transition
    table does, whether the fold made another state; ``info["moved"]`` whether the cloth moved at all
    (an id whose pick misses the cloth, or a grasp that holds nothing, changes nothing).

    ``info`` carries the true ``state_index`` (the configuration's label), ``configuration`` and
    whether a layer ``slipped``: ground truth for scoring only (``valid`` and ``moved`` as the
    other tasks' envs report them).
    """

    task: FoldLinesTask

    def __init__(self, task: FoldLinesTask, render_mode: str | None = "rgb_array", noise: Noise | None = None):
        super().__init__(task, render_mode)  # the spaces, rendering and closing of the other tasks' envs
        self.noise = Noise() if noise is None else noise
        self._cloth: Cloth | None = None

    @property
    def state_index(self) -> int:
        """The current configuration's label (ground truth)."""
        self.configuration  # noqa: B018 - raises before reset()
        assert self._state is not None
        return self._state

    @property
    def configuration(self) -> Cloth:
        if self._cloth is None:
            raise RuntimeError("call reset() first")
        return self._cloth

    def _carry_on(self, cloth: Cloth) -> None:
        self._cloth = cloth
        self._state = int(self.task.labels([cloth])[0])

    def _observe(self) -> np.ndarray:
        obs, _ = self.task.render_scene(self.configuration, self.np_random)
        self._obs = obs
        return obs

    def _info(self, **extra: Any) -> dict[str, Any]:
        return {"state_index": self.state_index, "configuration": self.configuration, **extra}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        gym.Env.reset(self, seed=seed)  # seeding only: StateIndexEnv.reset draws a state index
        start = (options or {}).get("state")
        if start is None:
            self._carry_on(self.task.random_end(self.np_random))
        else:
            self._cloth, self._state = self.task.configuration(int(start)), int(start)
        return self._observe(), self._info()

    def step(self, action: int):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an id in 0..{self.task.n_actions - 1}, got {action!r}")
        grasp = self.task.command(self.configuration, int(action))
        result, slipped = (None, False) if grasp is None else execute(self.configuration, np.asarray(grasp[0]),
                                                                      np.asarray(grasp[1]), self.noise, self.np_random)
        before = self.state_index
        if result is not None:
            self._carry_on(result)
        valid = result is not None and self.state_index != before  # the table's sense: another state
        return self._observe(), 0.0, False, False, self._info(valid=valid, moved=result is not None,
                                                               action=int(action), slipped=slipped)
