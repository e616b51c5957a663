"""The pair dataset's configuration (``dataset``): T_100, its holdout and the nested subsamples."""

from __future__ import annotations

from pydantic import Field, field_validator

from configs.schema.base import PAPER_RATIOS, _Model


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
