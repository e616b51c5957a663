"""Typed configuration: one pydantic model per concern, composed into ``ExperimentConfig``.

Every model forbids unknown keys, so a typo fails loudly. Configs are frozen: derived
quantities are properties, never runtime mutation (reference section 7.8).
YAML profiles in this folder hold values only; see :mod:`configs.loader`.

Import every name from here (``from configs.schema import SimConfig``); the modules of this
package hold one concern each:

- :mod:`configs.schema.base`: ``_Model`` (the frozen, extra-forbidding base), ``PAPER_RATIOS``
- :mod:`configs.schema.sim`: ``SimConfig`` (``sim``)
- :mod:`configs.schema.data`: ``DatasetConfig`` (``dataset``)
- :mod:`configs.schema.mapping`: ``VAEConfig`` (``vae``, the Mapping Module)
- :mod:`configs.schema.roadmap`: ``WGrid``, ``V2Grid``, ``SelectionConfig``, ``RoadmapConfig``
  (``roadmap``), ``EvalConfig`` (``eval``)
- :mod:`configs.schema.ace`: ``LPMConfig``, ``SMConfig``, ``AugmentConfig``, ``ExploreConfig``,
  ``UpdateConfig``, ``ACEConfig`` (``ace``); ``Components``, ``FRAMEWORKS``, ``Framework``,
  ``Target`` (the frameworks of Table I)
- :mod:`configs.schema.task`: ``TaskName``, ``TaskConfig``, ``FoldingConfig`` (``task``),
  ``ExecConfig`` (``execution``)
- :mod:`configs.schema.run`: ``ComputeConfig`` (``compute``), ``MlflowConfig`` (``mlflow``),
  ``ExperimentConfig`` (one run), ``SweepConfig`` (a sweep)

Every module here is listed in :data:`flows.keys.CONFIG_MODULES` (its classes' field declarations
are data, not code, in a step's cache key): a new module is added there too.
"""

from configs.schema.ace import (
    FRAMEWORKS,
    ACEConfig,
    AugmentConfig,
    Components,
    ExploreConfig,
    Framework,
    LPMConfig,
    SMConfig,
    Target,
    UpdateConfig,
)
from configs.schema.base import PAPER_RATIOS
from configs.schema.data import DatasetConfig
from configs.schema.mapping import VAEConfig
from configs.schema.roadmap import EvalConfig, RoadmapConfig, SelectionConfig, V2Grid, WGrid
from configs.schema.run import ComputeConfig, ExperimentConfig, MlflowConfig, SweepConfig
from configs.schema.sim import SimConfig
from configs.schema.task import ExecConfig, FoldingConfig, TaskConfig, TaskName

__all__ = [
    "PAPER_RATIOS",
    "SimConfig",
    "DatasetConfig",
    "VAEConfig",
    "WGrid",
    "V2Grid",
    "SelectionConfig",
    "RoadmapConfig",
    "EvalConfig",
    "LPMConfig",
    "SMConfig",
    "AugmentConfig",
    "ExploreConfig",
    "UpdateConfig",
    "ACEConfig",
    "Components",
    "FRAMEWORKS",
    "Framework",
    "Target",
    "TaskName",
    "TaskConfig",
    "FoldingConfig",
    "ExecConfig",
    "ComputeConfig",
    "MlflowConfig",
    "ExperimentConfig",
    "SweepConfig",
]
