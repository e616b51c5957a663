"""The simulated T-shirt folding task (docs/folding.md).

- :mod:`sim.folding.cloth`: the cloth as polygon layers (shapely), geometric folds, layer-count maps.
- :mod:`sim.folding.task`: the task: canonical folds, the enumerated states, pixel actions in bins,
  rendering, the goal folds of the closed-loop protocol.
- :mod:`sim.folding.env`: :class:`~sim.folding.env.FoldingEnv`, its Gymnasium environment.
"""

from __future__ import annotations

from configs.schema import FoldingConfig, SimConfig
from sim.folding.env import FoldingEnv
from sim.folding.task import FoldingTask


def make_task(cfg: FoldingConfig, sim: SimConfig | None) -> FoldingTask:
    """The folding task with its environment."""
    return FoldingTask(cfg, sim, env=FoldingEnv)
