"""The simulated T-shirt folding task (docs/folding.md).

- :mod:`sim.folding.cloth`: the cloth as polygon layers (shapely), geometric folds, layer-count maps.
- :mod:`sim.folding.task`: the task: canonical folds, the enumerated states, pixel actions in bins,
  rendering, the goal folds of the closed-loop protocol.
- :mod:`sim.folding.env`: :class:`~sim.folding.env.FoldingEnv`, its Gymnasium environment.

Folding v2 (issue 33, docs/folding-v2.md; ``folding.model: fold_lines``, not yet the default):

- :mod:`sim.folding.lines`: the 14 canonical fold lines, drawn with a robot's jitter, grasp
  offsets and slips; pixel actions and their bins.
- :mod:`sim.folding.nominal`: the nominal states (a zero-noise enumeration) and the label rule.
- :mod:`sim.folding.episodes`: episodes of folds from the flat shirt and the pairs they give.
- :mod:`sim.folding.audit`: the checks that need no training (coverage, oracle, random and
  ground-truth-roadmap planners in closed loop).
- :mod:`sim.folding.lines_task`: v2 behind the Task interface (binned pick-and-place ids, labels as
  states, episodes as data); :mod:`sim.folding.lines_env`: its environment (no snapping).
"""

from __future__ import annotations

from configs.schema import FoldingConfig, SimConfig
from sim.folding.env import FoldingEnv
from sim.folding.lines_env import FoldLinesEnv
from sim.folding.lines_task import FoldLinesTask
from sim.folding.task import FoldingTask


def make_task(cfg: FoldingConfig, sim: SimConfig | None) -> FoldingTask | FoldLinesTask:
    """The folding task ``cfg.model`` names, with its environment."""
    if cfg.model == "fold_lines":
        return FoldLinesTask(cfg, sim, env=FoldLinesEnv)
    return FoldingTask(cfg, sim, env=FoldingEnv)
