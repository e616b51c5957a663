"""The ACE components (``ace``) and the frameworks of the paper's Table I that combine them."""

from __future__ import annotations

import typing
from typing import Literal, NamedTuple

from pydantic import Field

from configs.schema.base import _Model


class LPMConfig(_Model):
    """Latent Prediction Model: an MLP (z, u) -> next z (paper Sec. V: two hidden layers of 100)."""

    hidden: tuple[int, ...] = Field((100, 100), min_length=1, description="Hidden layer widths (paper: 100, 100).")
    use_reverse: bool = Field(
        True,
        description="Also train on each action pair reversed (B -> A with pick and place swapped).",
    )
    epochs: int = Field(300, ge=1, description="Training epochs (full-batch-free Adam, batch below).")
    batch_size: int = Field(64, ge=1, description="Transitions per batch.")
    lr: float = Field(1e-3, gt=0.0, description="Adam learning rate.")
    reliability_factor: float = Field(  # the sixth study's choice, docs/selection.md
        0.5,
        gt=0.0,
        description="LPM-R: reliable if the L1 distance to T_z is below factor * epsilon; Connect's match radius too "
        "(paper: 1 on box stacking, 1.5 on folding, which the folding profiles keep).",
    )


class SMConfig(_Model):
    """Suggestion Module: Siamese net, contrastive loss, HDBSCAN (paper Sec. IV-A)."""

    latent_dim: int = Field(12, ge=2, description="Siamese latent dimension (paper: 12).")
    channels: tuple[int, int] = Field((16, 32), description="Channels of the two conv layers.")
    epochs: int = Field(100, ge=1, description="Training epochs (paper: 100).")
    max_pairs: int = Field(
        2000,
        ge=2,
        description="Bound on the training pairs, half similar and half dissimilar (sampled).",
    )
    use_reverse: bool = Field(
        False,
        description="Also label each action pair's second image with the reverse action (paper: no).",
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
        "descending",
        description="Order of the candidates in the radius by distance (paper: 'descent sort').",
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
    on Table I in docs/performance.md (section 7). ``mm_epochs`` 8 since issue 36 (15 before):
    docs/training-budget.md's rule, on validation pairs, found no loss (candidate 1)."""

    mm: Literal["retrain", "continue"] = Field("continue", description="Continue training the MM, or retrain it.")
    mm_epochs: int = Field(8, ge=1, description="Epochs of continued training (mm: continue).")


class ACEConfig(_Model):
    """The ACE components and the Integration Algorithm (Algorithm 4)."""

    lpm: LPMConfig = LPMConfig()
    sm: SMConfig = SMConfig()
    augment: AugmentConfig = AugmentConfig()
    explore: ExploreConfig = ExploreConfig()
    update: UpdateConfig = UpdateConfig()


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
