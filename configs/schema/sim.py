"""The box-stacking simulator's configuration (``sim``; the folding task reads its appearance ranges too)."""

from __future__ import annotations

from pydantic import Field, field_validator

from configs.schema.base import _Model


class SimConfig(_Model):
    """The box-stacking simulator: physics, image and appearance."""

    image_size: int = Field(64, ge=16, le=512, description="Output images are image_size x image_size RGB.")
    supersample: int = Field(2, ge=1, le=4, description="Render at this multiple of the size, then box-filter down.")
    box_size: float = Field(0.64, gt=0.3, le=0.66, description="Box edge in pitches; <= 0.66 keeps columns apart.")
    jitter: float = Field(0.17, ge=0.0, le=0.17, description="Max horizontal drop offset, in pitches (paper: ~17%).")
    distinctness: float = Field(
        1.0,
        ge=0.0,
        le=2.0,
        description="How different the materials look (0 same, 1 base palette, 2 pushed apart).",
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
        20,
        ge=1,
        description="Fresh drop offsets tried for a scene that does not settle, before failing.",
    )

    @field_validator("brightness", "temperature", "shadow")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if v[0] > v[1]:
            raise ValueError(f"range must be (low, high), got {v}")
        return v
