"""Lighting shared by both tasks' renderers: one random lighting per image (brightness, colour
temperature, a directional gradient and shadow strength), drawn from the ``sim`` section's ranges."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from configs.schema import SimConfig


@dataclass(frozen=True)
class Lighting:
    """The random lighting of one image."""

    brightness: float
    temperature: float  # > 0 warmer (more red, less blue)
    gradient: float  # relative brightness change across the image
    angle: float  # direction the light comes from, radians (0 = from the left)
    shadow: float  # darkening under a box's shadow


def sample_lighting(rng: np.random.Generator, cfg: SimConfig) -> Lighting:
    return Lighting(
        brightness=float(rng.uniform(*cfg.brightness)),
        temperature=float(rng.uniform(*cfg.temperature)),
        gradient=float(rng.uniform(0.0, cfg.gradient)),
        angle=float(rng.uniform(-np.pi / 3, np.pi / 3) + (np.pi if rng.random() < 0.5 else 0.0)),
        shadow=float(rng.uniform(*cfg.shadow)),
    )
