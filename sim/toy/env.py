"""Gymnasium environment of the toy task (the closed loop and Explore act through it)."""

from __future__ import annotations

from sim.state_env import StateIndexEnv
from sim.toy.task import ToyTask


class ToyEnv(StateIndexEnv):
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
    task: ToyTask

    def step(self, action: int):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be a move id in 0..{self.task.n_actions - 1}, got {action!r}")
        nxt = int(self.task.transition_table()[self.state_index, int(action)])
        valid = nxt >= 0
        if valid:
            self._state = nxt
        return self._observe(), 0.0, False, False, self._info(valid=valid, action=int(action))
