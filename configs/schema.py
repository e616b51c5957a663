"""Typed configuration: one pydantic model per concern, composed into ``ExperimentConfig``.

Every model forbids unknown keys, so a typo fails loudly. Configs are frozen: derived
quantities are properties, never runtime mutation (reference section 7.8).
YAML profiles in this folder hold values only; see :mod:`configs.loader`.
"""

from __future__ import annotations

import math
import typing
from typing import Literal, NamedTuple

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from configs.task_schema import ExecConfig, TaskConfig

# The subsample ratios of the paper (Sec. "Evaluation Criteria"): T_100 ... T_30.
PAPER_RATIOS = (1.0, 0.8, 0.75, 0.6, 0.5, 0.4, 0.3)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SimConfig(_Model):
    """The box-stacking simulator: physics, image and appearance."""

    image_size: int = Field(64, ge=16, le=512, description="Output images are image_size x image_size RGB.")
    supersample: int = Field(2, ge=1, le=4, description="Render at this multiple of the size, then box-filter down.")
    box_size: float = Field(0.64, gt=0.3, le=0.66, description="Box edge in pitches; <= 0.66 keeps columns apart.")
    jitter: float = Field(0.17, ge=0.0, le=0.17, description="Max horizontal drop offset, in pitches (paper: ~17%).")
    distinctness: float = Field(
        1.0, ge=0.0, le=2.0, description="How different the materials look (0 same, 1 base palette, 2 pushed apart)."
    )
    brightness: tuple[float, float] = Field((0.75, 1.15), description="Range of the global brightness factor.")
    temperature: tuple[float, float] = Field((-0.08, 0.12), description="Range of the tint (> 0 warmer).")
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


class VAEConfig(_Model):
    """Mapping Module: architecture, loss weights and schedule (reference section 2).

    The defaults are the compressed CPU profile; ``configs/faithful.yaml`` holds the public
    V2 schedule (500+ epochs)."""

    latent_dim: int = Field(16, ge=2, description="Latent dimension (paper: 16).")
    base_channels: int = Field(32, ge=4, description="Channels of the first conv; doubled every second stage.")
    fc_dim: int = Field(256, ge=8, description="Width of the fully connected layer.")
    dropout: float = Field(0.0, ge=0.0, lt=1.0, description="Dropout after the fully connected layers (V2: 0.3).")
    batch_size: int = Field(64, ge=2, description="Pairs per batch (V2: 64).")
    lr_schedule: tuple[tuple[int, float], ...] = Field(
        ((0, 1e-3), (40, 1e-4)), description="(first epoch, learning rate) steps (V2: 0:1e-3, 20:1e-4, 300:1e-5)."
    )
    beta_max: float = Field(2.0, ge=0.0, description="Final KL weight (V2: 2).")
    beta_max_epoch: int = Field(40, ge=0, description="Epoch at which beta reaches beta_max (V2: 400).")
    beta_steps: int = Field(20, ge=1, description="Steps of the beta ramp (V2: 100).")
    gamma: float = Field(100.0, ge=0.0, description="Weight of the action term (V2: 100).")
    dm_start: float = Field(0.0, ge=0.0, description="Initial d_m (V2: 0).")
    dm_step: float = Field(0.2, ge=0.0, description="Increase of d_m while the classes overlap (V2: 0.1).")
    dm_every: int = Field(1, ge=1, description="Epochs between d_m checks (V2: 5).")
    dm_always_grow: bool = Field(
        True, description="Grow d_m at every check even once the classes separate (V2 in practice, ref. 7.9)."
    )
    dm_gap_percentile: float = Field(
        0.0, ge=0.0, lt=50.0, description="Percentile for the gap (0 = hard min/max, as V2)."
    )
    rec_reference_size: int | None = Field(
        256, ge=16, description="Scale REC by (this / image size)^2 to keep V2's 256-px loss balance; null = off."
    )
    steps_reference_pairs: int | None = Field(2500, ge=2, description=(
        "If set, an epoch is as many optimisation steps as one pass over this many pairs, whatever the data"
        " size, so every subsample (and an augmented set) gets the same optimisation; null = one pass (V2)."))
    max_epochs: int = Field(60, ge=1, description="Hard cap on epochs (V2: 1000).")
    min_epochs: int = Field(45, ge=1, description="No early stop before this many epochs (V2: 501).")
    patience: int = Field(20, ge=1, description="Epochs without a better validation loss before stopping (V2: 300).")
    stop_when_separated: bool = Field(True, description="Stop after min_epochs once gap > 0 (V2's usual exit).")
    val_fraction: float = Field(0.15, ge=0.0, lt=0.5, description="Share of pairs for validation (V2: 15%).")
    split_seed: int = Field(1122, ge=0, description="Seed of the train/validation split (V2: 1122).")

    @model_validator(mode="after")
    def _schedule(self) -> VAEConfig:
        if not self.lr_schedule or self.lr_schedule[0][0] != 0:
            raise ValueError("lr_schedule must start at epoch 0")
        if list(self.lr_schedule) != sorted(self.lr_schedule):
            raise ValueError("lr_schedule epochs must increase")
        if self.min_epochs > self.max_epochs:
            raise ValueError(f"min_epochs ({self.min_epochs}) exceeds max_epochs ({self.max_epochs})")
        return self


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
        "cmax", description="cmax: V2's most edges with <= max_components graph components; lcc: smallest w whose "
        "largest component holds lcc_share of T_z; hdbscan: best agreement with an HDBSCAN partition; heldout: "
        "held-out training pairs land on one node (similar) or on an edge with their action (action pairs).",
    )
    connect_rule: Literal["cmax", "lcc", "hdbscan", "heldout"] | None = Field(None, description=(
        "The rule where Connect adds shortcuts (C-LSR, ACE-LSR), same constants; null: `rule` everywhere (the "
        "fifth selection study's choice, docs/selection.md)."))
    max_components: int = Field(10, ge=1, description="cmax: at most this many graph components (V2: 20).")
    lcc_share: float = Field(0.8, gt=0.0, le=1.0, description="lcc: share of T_z in the largest component.")
    hdbscan_min_cluster_size: int = Field(10, ge=2, description="hdbscan: HDBSCAN's min_cluster_size.")
    heldout_share: float = Field(0.2, gt=0.0, lt=1.0, description="heldout: share of the training pairs held out.")
    heldout_weight: float = Field(0.5, ge=0.0, le=1.0, description="heldout: weight of the action pairs' rate "
                                  "(1 - it: the similar pairs').")
    seed: int = Field(0, ge=0, description="Seed of the held-out split.")
    before_shortcuts: bool = Field(False, description="cmax and lcc count the roadmap before Connect's shortcuts "
                                   "(planning keeps them); no effect without Connect (docs/selection.md).")
    compare: bool = Field(
        False, description="Also measure every other rule's features and log each rule's choice (the selection "
        "study, docs/selection.md); false measures only what the configured rule needs.",
    )


class RoadmapConfig(_Model):
    """Building the LSR (reference section 3)."""

    method: Literal["epsilon", "v2"] = Field(
        "v2", description="v2: the public V2 code's average-linkage clustering (the default since the selection "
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


class LPMConfig(_Model):
    """Latent Prediction Model: an MLP (z, u) -> next z (paper Sec. V: two hidden layers of 100)."""

    hidden: tuple[int, ...] = Field((100, 100), min_length=1, description="Hidden layer widths (paper: 100, 100).")
    use_reverse: bool = Field(
        True, description="Also train on each action pair reversed (B -> A with pick and place swapped)."
    )
    epochs: int = Field(300, ge=1, description="Training epochs (full-batch-free Adam, batch below).")
    batch_size: int = Field(64, ge=1, description="Transitions per batch.")
    lr: float = Field(1e-3, gt=0.0, description="Adam learning rate.")
    reliability_factor: float = Field(0.5, gt=0.0, description=(  # the sixth study's choice, docs/selection.md
        "LPM-R: reliable if the L1 distance to T_z is below factor * epsilon; Connect's match radius too "
        "(paper: 1 on box stacking, 1.5 on folding, which the folding profiles keep)."))


class SMConfig(_Model):
    """Suggestion Module: Siamese net, contrastive loss, HDBSCAN (paper Sec. IV-A)."""

    latent_dim: int = Field(12, ge=2, description="Siamese latent dimension (paper: 12).")
    channels: tuple[int, int] = Field((16, 32), description="Channels of the two conv layers.")
    epochs: int = Field(100, ge=1, description="Training epochs (paper: 100).")
    max_pairs: int = Field(
        2000, ge=2, description="Bound on the training pairs, half similar and half dissimilar (sampled)."
    )
    use_reverse: bool = Field(
        False, description="Also label each action pair's second image with the reverse action (paper: no)."
    )
    margin: float = Field(1.0, gt=0.0, description="Contrastive margin for dissimilar pairs (Euclidean).")
    batch_size: int = Field(64, ge=2, description="Pairs per batch.")
    lr: float = Field(1e-3, gt=0.0, description="Adam learning rate.")
    min_cluster_size: int = Field(5, ge=2, description="HDBSCAN min_cluster_size.")
    min_samples: int | None = Field(None, ge=1, description="HDBSCAN min_samples (null: min_cluster_size).")
    group_by: Literal["action", "pick"] = Field("action", description="Similar records: same action, or same pick.")


class AugmentConfig(_Model):
    """Algorithm 1 (Augment) and the A_b baseline."""

    radius_factor: float = Field(1.0, gt=0.0, description="Search radius r = factor * mu_0 (paper: r = mu_0).")
    order: Literal["descending", "ascending"] = Field(
        "descending", description="Order of the candidates in the radius by distance (paper: 'descent sort')."
    )


class ExploreConfig(_Model):
    """Algorithm 3 (Explore) and the E_b baseline."""

    n_steps: int = Field(500, ge=1, description="Exploration actions attempted (paper: n_e = 500).")
    no_undo: bool = Field(True, description="Never propose the reverse of the last executed action (paper).")
    seed: int = Field(4242, ge=0, description="Seed of the initial states and the rendering noise (plus the run seed).")


class UpdateConfig(_Model):
    """Algorithm 4's "update models" for the MM, after Augment (the paper does not say how).

    ``retrain`` trains a new MM from scratch on the augmented set, with the full schedule;
    ``continue`` goes on training the MM of T_o on it for ``mm_epochs`` more epochs, its
    schedules (learning rate, beta, d_m) going on where they stopped. Measured side by side
    on Table I in docs/performance.md (section 7)."""

    mm: Literal["retrain", "continue"] = Field("continue", description="Continue training the MM, or retrain it.")
    mm_epochs: int = Field(15, ge=1, description="Epochs of continued training (mm: continue).")


class ACEConfig(_Model):
    """The ACE components and the Integration Algorithm (Algorithm 4)."""

    lpm: LPMConfig = LPMConfig()
    sm: SMConfig = SMConfig()
    augment: AugmentConfig = AugmentConfig()
    explore: ExploreConfig = ExploreConfig()
    update: UpdateConfig = UpdateConfig()
    repetitions: int = Field(1, ge=1, description="Rounds of the Integration Algorithm (paper: 1).")


class Components(NamedTuple):
    """What a framework of Table I runs on top of eps-LSR."""

    augment: Literal["none", "ace", "baseline"]
    explore: Literal["none", "ace", "baseline"]
    connect: bool


FRAMEWORKS: dict[str, Components] = {
    "eps-lsr": Components("none", "none", False),
    "ab-lsr": Components("baseline", "none", False),
    "a-lsr": Components("ace", "none", False),
    "c-lsr": Components("none", "none", True),
    "eb-lsr": Components("none", "baseline", False),
    "e-lsr": Components("none", "ace", False),
    "ace-lsr": Components("ace", "ace", True),
}
if typing.TYPE_CHECKING:  # a type checker sees names; pydantic validates against the table above
    Framework = str
    Target = str
else:
    Framework = Literal[tuple(FRAMEWORKS)]
    Target = Literal[("dataset", *FRAMEWORKS)]  # what a run runs: only the dataset, or a framework


class ComputeConfig(_Model):
    """How the models compute. Part of every model step's cache key and of the MLflow params:
    the floats of a convolution depend on the thread count (ace_tasks/compute.py), so it is
    fixed here rather than taken from the machine, and a sweep cell and a single run of the
    same config give the same numbers on any machine with the same device."""

    threads: int = Field(1, ge=1, le=256, description="Torch threads per model step (a sweep: cores // threads cells).")
    precision: Literal["auto", "fp32", "bf16"] = Field(
        "auto",  # bf16 passed its accuracy guard (docs/performance.md, "Precision")
        description="MM and SM training: fp32, or bf16 mixed precision (autocast, channels-last; weights, "
        "losses and latents stay fp32); auto = bf16 where the GPU or CPU has native bf16 units, else fp32 "
        "(resolved before any cache key, see ace_tasks/compute.py).",
    )


class MlflowConfig(_Model):
    """Where runs are logged (the tracking URI itself comes from the environment)."""

    experiment: str = Field("ace-lsr", min_length=1, description="MLflow experiment name.")


class ExperimentConfig(_Model):
    """Everything one run needs; the flow takes this model as its parameter."""

    name: str = Field("default", min_length=1, description="Profile name, shown in run names.")
    framework: Target = Field(
        "eps-lsr", description="What to run: only the dataset, or a framework of the paper's Table I."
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
        None, ge=1, description="Cells run at once; null = one per CPU core (torch threads split between them)."
    )
    dispatch: Literal["local", "deployment"] = Field(
        "local", description="Where cells run: local = in the sweep's process; deployment = each cell is a flow run "
        "of the ace-run/cell deployment on the work pool, taken by any worker (ace stack, docker-compose). How a "
        "sweep runs, not what it computes: not part of its key.",
    )

    @field_validator("frameworks", "ratios", "seeds")
    @classmethod
    def _unique(cls, v: tuple) -> tuple:
        if len(set(v)) != len(v):
            raise ValueError(f"values must be unique, got {list(v)}")
        return v
