"""The frozen base of every config model, and the paper's constants that defaults are made of."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

# The subsample ratios of the paper (Sec. "Evaluation Criteria"): T_100 ... T_30.
PAPER_RATIOS = (1.0, 0.8, 0.75, 0.6, 0.5, 0.4, 0.3)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
