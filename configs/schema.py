"""Typed configuration: one pydantic model per concern, composed into ``ExperimentConfig``.

Every model forbids unknown keys, so a typo fails loudly. Configs are frozen: derived
quantities are properties, never runtime mutation (reference section 7.8).
YAML profiles in this folder hold values only; see :mod:`configs.loader`.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

# The subsample ratios of the paper (Sec. "Evaluation Criteria"): T_100 ... T_30.
PAPER_RATIOS = (1.0, 0.8, 0.75, 0.6, 0.5, 0.4, 0.3)

Fraction = Annotated[float, Field(ge=0.0, le=1.0)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SimConfig(_Model):
    """The box-stacking simulator: physics, image and appearance."""

    image_size: int = Field(64, ge=16, le=512, description="Output images are image_size x image_size RGB.")
    supersample: int = Field(2, ge=1, le=4, description="Render at this multiple of the size, then box-filter down.")
    box_size: float = Field(0.64, gt=0.3, le=0.66, description="Box edge in cell pitches (<= 0.66 keeps columns apart).")
    jitter: float = Field(0.17, ge=0.0, le=0.17, description="Max horizontal drop offset in cell pitches (paper: ~17%).")
    distinctness: Fraction = Field(0.5, description="How different the four box materials look (1 easy, 0 identical).")
    brightness: tuple[float, float] = Field((0.75, 1.15), description="Range of the global brightness factor.")
    temperature: tuple[float, float] = Field((-0.08, 0.12), description="Range of the colour temperature tint (>0 warmer).")
    gradient: float = Field(0.25, ge=0.0, le=1.0, description="Max relative brightness change across the image.")
    shadow: tuple[float, float] = Field((0.15, 0.35), description="Range of the shadow darkening.")
    noise_std: float = Field(0.02, ge=0.0, le=0.5, description="Std of Gaussian sensor noise, in [0, 1] intensity.")
    dt: float = Field(1.0 / 240.0, gt=0.0, le=0.05, description="Fixed physics time step in seconds.")
    max_steps: int = Field(600, ge=10, description="Physics steps allowed for the scene to come to rest.")
    friction: float = Field(0.9, ge=0.0, description="Friction of boxes and table.")
    max_settle_attempts: int = Field(
        20, ge=1, description="Fresh drop offsets tried for a scene that does not settle, before failing."
    )

    @field_validator("brightness", "temperature", "shadow")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if v[0] > v[1]:
            raise ValueError(f"range must be (low, high), got {v}")
        return v


class DatasetConfig(_Model):
    """The pair dataset T_100, its holdout and the nested subsamples."""

    n_pairs: int = Field(2500, ge=2, description="Pairs in T_100 (paper: 2500).")
    action_fraction: float = Field(0.65, gt=0.0, lt=1.0, description="Share of action pairs (rest: similar pairs).")
    n_holdout: int = Field(2500, ge=2, description="Holdout observations for evaluation (paper: 2500).")
    ratios: tuple[float, ...] = Field(PAPER_RATIOS, description="Subsample ratios to draw (1.0 = T_100).")
    seed: int = Field(0, ge=0, description="Seed of the rendered data (fixed across methods and MM seeds).")
    subsample_seed: int = Field(1122, ge=0, description="Seed of the nested subsample order.")

    @field_validator("ratios")
    @classmethod
    def _ratios(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not v or any(not 0.0 < r <= 1.0 for r in v):
            raise ValueError(f"ratios must lie in (0, 1], got {list(v)}")
        return tuple(sorted(set(v), reverse=True))


class MlflowConfig(_Model):
    """Where runs are logged (the tracking URI itself comes from the environment)."""

    experiment: str = Field("ace-lsr", min_length=1, description="MLflow experiment name.")


class ExperimentConfig(_Model):
    """Everything one run needs; the flow takes this model as its parameter."""

    name: str = Field("default", min_length=1, description="Profile name, shown in run names.")
    sim: SimConfig = SimConfig()
    dataset: DatasetConfig = DatasetConfig()
    mlflow: MlflowConfig = MlflowConfig()

    @model_validator(mode="after")
    def _enough_pairs(self) -> ExperimentConfig:
        smallest = min(self.dataset.ratios)
        if round(smallest * self.dataset.n_pairs) < 2:
            raise ValueError(
                f"dataset.ratios: the smallest ratio {smallest} of {self.dataset.n_pairs} pairs leaves fewer than 2 pairs"
            )
        return self
