"""Typed configuration of the tasks beside box stacking (the simulated T-shirt folding task) and
of executing plans in closed loop.

``FoldingConfig`` is what :class:`sim.folding.FoldingTask` is built from. Appearance ranges
that both tasks share (brightness, tint, gradient, sensor noise) are read from
:class:`configs.schema.SimConfig`, so one ``sim`` section serves both.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

TaskName = Literal["box_stacking", "folding", "toy"]


class ExecConfig(BaseModel):
    """Closed-loop execution of plans in the simulator (ace_tasks/closed_loop.py)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    n_pairs: int = Field(200, ge=0, description="Box stacking: test pairs executed (the first ones; 0: no execution).")
    max_steps: int = Field(10, ge=1, le=100, description="Actions a trial may take before it stops.")
    fold_trials: int = Field(
        10,
        ge=1,
        description="Folding: trials per goal fold, each with fresh nuisance (paper: 5 on the robot).",
    )
    replan: Literal["every_step", "on_deviation", "at_end"] = Field(
        "at_end",
        description="Plan afresh only when a plan is done and the robot is not at the goal, when the new "
        "observation leaves the plan, or after every action (ace_tasks.closed_loop.RoadmapPlanner; chosen on "
        "validation pairs, docs/studies/07-closed-loop-box-stacking.md).",
    )
    at_goal: Literal["node", "latent"] = Field(
        "node",
        description="The robot is at the goal when its observation's nearest node is the goal image's; "
        "latent: also when the two latents are within the roadmap's epsilon (ace_tasks.closed_loop.RoadmapPlanner).",
    )
    pairs: Literal["test", "validation"] = Field(
        "test",
        description="Execute the first test pairs (reported) or validation pairs (for choosing settings "
        "without reading a test pair); folding: the five goal folds or the validation goals "
        "(sim.task.Task.goal_protocol).",
    )


class FoldingConfig(BaseModel):
    """The folding simulator: discretisation, the state set and the rendering nuisance."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: Literal["eight_folds", "fold_lines"] = Field(
        "eight_folds",
        description="eight_folds: eight fold actions over 146 states, snapped after each fold (docs/folding.md; "
        "the small variant the tests use); fold_lines: folding v2, 14 canonical lines with a robot's noise, no "
        "snapping, binned pick-and-place actions (docs/folding-v2.md; not frozen yet, so not the default).",
    )
    bins: int = Field(7, ge=3, le=20, description="Pick/place bins per image side (7: 14 % of the image; paper ~15 %).")
    max_folds: int = Field(3, ge=1, le=4, description="States are at most this many folds from the flat shirt.")
    iou_threshold: float = Field(
        0.9,
        gt=0.5,
        lt=1.0,
        description="Two configurations are one state when their layer-count IoU is at least this.",
    )
    resolution: int = Field(64, ge=16, le=256, description="Raster of the layer-count maps the IoU compares.")
    shift: float = Field(0.03, ge=0.0, le=0.1, description="Max shift of the shirt in the image, share of its side.")
    rotation_deg: float = Field(5.0, ge=0.0, le=20.0, description="Max rotation of the shirt in the image, degrees.")
    action_noise: float = Field(
        0.3,
        ge=0.0,
        lt=0.5,
        description="Recorded pick/place pixels scatter this share of a bin around its centre.",
    )

    @model_validator(mode="after")
    def _settings_of_the_model(self) -> FoldingConfig:
        eight_folds_only = {"max_folds", "iou_threshold", "resolution", "action_noise"} & self.model_fields_set
        if self.model == "fold_lines" and self.bins > 13:
            raise ValueError(f"folding.bins {self.bins} with model fold_lines makes {self.bins ** 4} action ids, more "
                             "than int16 action ids hold (at most 13 bins a side)")
        if self.model == "fold_lines" and eight_folds_only:
            raise ValueError(f"folding.{', folding.'.join(sorted(eight_folds_only))} set the eight-fold model only; "
                             "folding v2 (model: fold_lines) takes its states, label rule and noise from "
                             "sim/folding/nominal.py and lines.py (docs/folding-v2.md)")
        return self


class TaskConfig(BaseModel):
    """Which simulated task a run is on (``task: folding`` in YAML is short for ``task: {name: folding}``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: TaskName = Field("box_stacking", description="box_stacking (Table I), folding (the paper's Sec. VI), or toy "
                                                      "(a token on a ring: tests and a first look).")
    folding: FoldingConfig = FoldingConfig()

    @model_validator(mode="before")
    @classmethod
    def _from_name(cls, value):
        return {"name": value} if isinstance(value, str) else value
