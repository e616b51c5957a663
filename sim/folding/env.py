"""Gymnasium environment of the folding task (the closed loop and Explore act through it)."""

from __future__ import annotations

from typing import Any

from sim.folding.task import FoldingTask
from sim.state_env import StateIndexEnv


class FoldingEnv(StateIndexEnv):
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
    task: FoldingTask

    def _info(self, **extra: Any) -> dict[str, Any]:
        return {"state_index": self.state_index, "configuration": self.task.configuration(self.state_index), **extra}

    def step(self, action: int):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be a fold id in 0..{self.task.n_actions - 1}, got {action!r}")
        result = self.task.apply(self.task.configuration(self.state_index), int(action))
        nxt = -1 if result is None else self.task.state_of(result)
        valid = nxt >= 0 and nxt != self.state_index
        if valid:
            self._state = nxt  # continue from the state's representative configuration
        return self._observe(), 0.0, False, False, self._info(valid=valid, action=int(action))
