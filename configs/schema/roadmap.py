"""Building the roadmap and evaluating plans on it (``roadmap``, ``eval``): the w grids, the rule
that chooses w, and the planning evaluation."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from configs.schema.base import _Model


class WGrid(_Model):
    """The grid of w for epsilon = mu_0 + w * sigma_0 (inclusive of both ends)."""

    start: float = Field(-1.5, description="Smallest w (paper: -0.65; lower here, see docs/calibration.md).")
    stop: float = Field(1.0, description="Largest w (paper: -0.05; wider here, see ACE-SPEC section 3).")
    step: float = Field(0.1, gt=0.0, description="Grid step (paper: 0.1).")

    @model_validator(mode="after")
    def _ordered(self) -> WGrid:
        if self.stop < self.start:
            raise ValueError(f"stop ({self.stop}) is below start ({self.start})")
        return self

    @property
    def values(self) -> tuple[float, ...]:
        n = int(math.floor((self.stop - self.start) / self.step + 1e-9)) + 1
        return tuple(round(self.start + i * self.step, 6) for i in range(n))


class V2Grid(WGrid):
    """The w grid of method v2, with its own defaults (average-linkage merge heights are larger)."""

    start: float = Field(0.0, description="Smallest w.")
    stop: float = Field(4.0, description="Largest w.")
    step: float = Field(0.25, gt=0.0, description="Grid step.")


class SelectionConfig(_Model):
    """The label-free rule that chooses w (ace_tasks/selection.py), frozen on validation pairs only
    (docs/selection.md): cmax 10 (second study, 7 frameworks: mean gap 3.6 pp, lcc 0.8 11.5), on
    the grids with Connect's shortcuts too (fifth study, C and ACE, data seed 3, validation % any and
    closed-loop success: cmax 10 +12.4 pp over lcc 0.8, which the fourth study had chosen there)."""

    rule: Literal["cmax", "lcc", "hdbscan", "heldout"] = Field(
        "cmax",
        description="cmax: V2's most edges with <= max_components graph components; lcc: smallest w whose "
        "largest component holds lcc_share of T_z; hdbscan: best agreement with an HDBSCAN partition; heldout: "
        "held-out training pairs land on one node (similar) or on an edge with their action (action pairs).",
    )
    connect_rule: Literal["cmax", "lcc", "hdbscan", "heldout"] | None = Field(
        None,
        description="The rule where Connect adds shortcuts (C-LSR, ACE-LSR), same constants; null: `rule` "
        "everywhere (the fifth selection study's choice, docs/selection.md).",
    )
    max_components: int = Field(10, ge=1, description="cmax: at most this many graph components (V2: 20).")
    lcc_share: float = Field(0.8, gt=0.0, le=1.0, description="lcc: share of T_z in the largest component.")
    hdbscan_min_cluster_size: int = Field(10, ge=2, description="hdbscan: HDBSCAN's min_cluster_size.")
    heldout_share: float = Field(0.2, gt=0.0, lt=1.0, description="heldout: share of the training pairs held out.")
    heldout_weight: float = Field(
        0.5,
        ge=0.0,
        le=1.0,
        description="heldout: weight of the action pairs' rate (1 - it: the similar pairs').",
    )
    seed: int = Field(0, ge=0, description="Seed of the held-out split.")
    before_shortcuts: bool = Field(
        False,
        description="cmax and lcc count the roadmap before Connect's shortcuts (planning keeps them); no effect "
        "without Connect (docs/selection.md).",
    )
    compare: bool = Field(
        False,
        description="Also measure every other rule's features and log each rule's choice (the selection "
        "study, docs/selection.md); false measures only what the configured rule needs.",
    )


class RoadmapConfig(_Model):
    """Building the LSR (reference section 3)."""

    method: Literal["epsilon", "v2"] = Field(
        "v2",
        description="v2: the public V2 code's average-linkage clustering (the default since the selection "
        "study, docs/selection.md); epsilon: single-linkage eps-LSR (the ACE paper's, 'as in [iros]'). Both cut "
        "at mu_0 + w * sigma_0.",
    )
    w_grid: WGrid = WGrid()
    v2_grid: V2Grid = V2Grid()
    directed: bool = Field(False, description="Plan on directed evidence only; false: the undirected view (LSR).")
    selection: SelectionConfig = SelectionConfig()


class EvalConfig(_Model):
    """Planning evaluation (reference section 4)."""

    n_test_pairs: int = Field(1000, ge=1, description="Start/goal pairs from the holdout (paper: 1000).")
    n_val_pairs: int = Field(300, ge=0, description="Validation pairs from holdout images unused by any test pair.")
    seed: int = Field(2610, ge=0, description="Seed of the start/goal pairs (same for every method).")
    max_paths: int = Field(1000, ge=1, description="Cap on shortest paths enumerated per case (logged when it cuts).")
    n_plan_images: int = Field(4, ge=0, description="Plans drawn in the plan picture.")
