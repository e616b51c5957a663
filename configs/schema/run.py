"""What one run and one sweep are: the composed ``ExperimentConfig``, ``SweepConfig``, and the
sections that say how a run computes and where it is logged (``compute``, ``mlflow``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from configs.schema.ace import FRAMEWORKS, ACEConfig, Components, Framework, Target
from configs.schema.base import _Model
from configs.schema.data import DatasetConfig
from configs.schema.mapping import VAEConfig
from configs.schema.roadmap import EvalConfig, RoadmapConfig
from configs.schema.sim import SimConfig
from configs.schema.task import ExecConfig, TaskConfig


class ComputeConfig(_Model):
    """How the models compute. Part of every model step's cache key and of the MLflow params:
    the floats of a convolution depend on the thread count (ace_tasks/compute.py), so it is
    fixed here rather than taken from the machine, and a sweep cell and a single run of the
    same config give the same numbers on any machine with the same device."""

    threads: int = Field(
        1, ge=1, le=256, description="Torch threads per model step (a sweep: cores // threads cells, and a spare one)."
    )
    precision: Literal["auto", "fp32", "bf16"] = Field(
        "auto",  # bf16 passed its accuracy guard (docs/performance.md, "Precision")
        description="MM and SM training: fp32, or bf16 mixed precision (autocast, channels-last; weights, "
        "losses and latents stay fp32); auto = bf16 where the GPU or CPU has native bf16 units, else fp32 "
        "(resolved before any cache key, see ace_tasks/compute.py).",
    )
    channels_last: bool = Field(
        False,
        description="fp32 training on a channels-last model too (bf16 always is): faster on CPU (oneDNN), "
        "other floats than the default layout's (docs/performance.md, issue 36).",
    )


class MlflowConfig(_Model):
    """Where runs are logged (the tracking URI itself comes from the environment)."""

    experiment: str = Field("ace-lsr", min_length=1, description="MLflow experiment name.")


class ExperimentConfig(_Model):
    """Everything one run needs; the flow takes this model as its parameter."""

    name: str = Field("default", min_length=1, description="Profile name, shown in run names.")
    framework: Target = Field(
        "eps-lsr",
        description="What to run: only the dataset, or a framework of the paper's Table I.",
    )
    ratio: float = Field(0.5, gt=0.0, le=1.0, description="Subsample ratio of T_100 to train on (0.5 = T_50).")
    seed: int = Field(0, ge=0, description="Seed of the models (the paper reports 3 MM seeds).")
    sim: SimConfig = SimConfig()
    dataset: DatasetConfig = DatasetConfig()
    vae: VAEConfig = VAEConfig()
    roadmap: RoadmapConfig = RoadmapConfig()
    eval: EvalConfig = EvalConfig()
    ace: ACEConfig = ACEConfig()
    task: TaskConfig = TaskConfig()
    execution: ExecConfig = ExecConfig()
    compute: ComputeConfig = ComputeConfig()
    mlflow: MlflowConfig = MlflowConfig()

    @property
    def components(self) -> Components:
        """The framework's ACE components (eps-LSR: none)."""
        return FRAMEWORKS.get(self.framework, FRAMEWORKS["eps-lsr"])

    @model_validator(mode="after")
    def _enough_pairs(self) -> ExperimentConfig:
        smallest = min(self.dataset.ratios)
        if round(smallest * self.dataset.n_pairs) < 2:
            raise ValueError(
                f"dataset.ratios: the smallest ratio {smallest} of {self.dataset.n_pairs} pairs "
                "leaves fewer than 2 pairs"
            )
        return self

    @model_validator(mode="after")
    def _ratio_is_drawn(self) -> ExperimentConfig:
        if self.framework == "dataset":
            return self
        if not any(abs(r - self.ratio) < 1e-9 for r in self.dataset.ratios):
            raise ValueError(f"ratio: {self.ratio} is not one of dataset.ratios {list(self.dataset.ratios)}")
        size = self.sim.image_size
        if size < 16 or size & (size - 1):
            raise ValueError(f"sim.image_size: the MM needs a power of two >= 16, got {size}")
        return self


class SweepConfig(_Model):
    """A sweep: every framework x ratio x seed over one base profile (``configs/experiments/``).

    Each cell is the base profile with ``overrides`` (dotted ``key=value``, as ``--set``)
    and its own framework, ratio and seed.
    """

    name: str = Field(min_length=1, description="Sweep name: the MLflow parent run's name.")
    profile: str = Field("default", min_length=1, description="Base profile (name or path) of every cell.")
    frameworks: tuple[Framework, ...] = Field(min_length=1, description="Frameworks of Table I to run.")
    ratios: tuple[float, ...] = Field(min_length=1, description="Subsample ratios (each one of dataset.ratios).")
    seeds: tuple[int, ...] = Field(min_length=1, description="Model seeds.")
    overrides: tuple[str, ...] = Field((), description="key=value overrides applied to every cell.")
    max_concurrency: int | None = Field(
        None,
        ge=1,
        description="Cells run at once; null = one per CPU core (cores // compute.threads) and one more.",
    )
    dispatch: Literal["local", "deployment"] = Field(
        "local",
        description="Where cells run: local = in the sweep's process; deployment = each cell is a flow run "
        "of the ace-run/cell deployment on the work pool, taken by any worker (ace stack, docker-compose). How a "
        "sweep runs, not what it computes: not part of its key.",
    )

    @field_validator("frameworks", "ratios", "seeds")
    @classmethod
    def _unique(cls, v: tuple) -> tuple:
        if len(set(v)) != len(v):
            raise ValueError(f"values must be unique, got {list(v)}")
        return v
