"""The Mapping Module's configuration (``vae``): the VAE's architecture, loss weights and schedule."""

from __future__ import annotations

from pydantic import Field, model_validator

from configs.schema.base import _Model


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
        ((0, 1e-3), (40, 1e-4)),
        description="(first epoch, learning rate) steps (V2: 0:1e-3, 20:1e-4, 300:1e-5).",
    )
    beta_max: float = Field(2.0, ge=0.0, description="Final KL weight (V2: 2).")
    beta_max_epoch: int = Field(40, ge=0, description="Epoch at which beta reaches beta_max (V2: 400).")
    beta_steps: int = Field(20, ge=1, description="Steps of the beta ramp (V2: 100).")
    gamma: float = Field(100.0, ge=0.0, description="Weight of the action term (V2: 100).")
    dm_start: float = Field(0.0, ge=0.0, description="Initial d_m (V2: 0).")
    dm_step: float = Field(0.2, ge=0.0, description="Increase of d_m while the classes overlap (V2: 0.1).")
    dm_every: int = Field(1, ge=1, description="Epochs between d_m checks (V2: 5).")
    dm_always_grow: bool = Field(
        True,
        description="Grow d_m at every check even once the classes separate (V2 in practice, ref. 7.9).",
    )
    dm_gap_percentile: float = Field(
        0.0,
        ge=0.0,
        lt=50.0,
        description="Percentile for the gap (0 = hard min/max, as V2).",
    )
    rec_reference_size: int | None = Field(
        256,
        ge=16,
        description="Scale REC by (this / image size)^2 to keep V2's 256-px loss balance; null = off.",
    )
    steps_reference_pairs: int | None = Field(
        2500,
        ge=2,
        description="If set, an epoch is as many optimisation steps as one pass over this many pairs, whatever the data"
        " size, so every subsample (and an augmented set) gets the same optimisation; null = one pass (V2).",
    )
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
