"""Folding v2's actions: the canonical fold lines, drawn with a robot's noise (docs/folding-v2.md).

A fold is a line on the table and a grasp: the gripper pinches the cloth at a point ``pick`` on
one side of the line and lays it at its mirror image ``place``, so the line is the perpendicular
bisector of pick -> place and every layer on the pick side is folded over it
(:func:`sim.folding.cloth.fold_over`). The robot knows :data:`FOLD_LINES`, 14 canonical lines
(sleeves, sides, halves, thirds, hem corners and shoulder diagonals, each of the shirt's two
sides or ends); each fold it makes is one of them with

- a **grasp offset**: the pick point is drawn uniformly from :func:`grasp_region` (the outer half of
  the lowest layer's flap, where no other layer lies if it can), where a robot takes a flap;
- **jitter**: the place turned about the pick by up to ``angle_deg`` and moved along the fold by up
  to twice ``offset``, which turns the line by that angle and shifts it by up to ``offset`` of the
  table (uniform);
- a **slip**: with probability ``slip`` one layer too few is grasped.

The recorded action is the pick and place in pixels of the ``resolution``-pixel camera frame;
:func:`execute` carries out a recorded (or a roadmap's mean) action with the same jitter and
slip. The zero-noise fold of a line (:func:`nominal_grasp`) is what the nominal states are
enumerated with (:mod:`sim.folding.nominal`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from sim.folding.cloth import Cloth, fold_over, pick_side

_DIAG = np.sqrt(0.5)
_SHOULDER = np.array([0.22, 0.11]) / np.hypot(0.22, 0.11)


@dataclass(frozen=True)
class FoldLine:
    """A canonical fold line: a point on it and the unit normal the flap moves along."""

    name: str
    point: tuple[float, float]
    normal: tuple[float, float]


FOLD_LINES: tuple[FoldLine, ...] = (
    FoldLine("left sleeve in", (0.32, 0.5), (1.0, 0.0)),
    FoldLine("right sleeve in", (0.68, 0.5), (-1.0, 0.0)),
    FoldLine("left side in", (0.41, 0.5), (1.0, 0.0)),
    FoldLine("right side in", (0.59, 0.5), (-1.0, 0.0)),
    FoldLine("left half over", (0.5, 0.5), (1.0, 0.0)),
    FoldLine("right half over", (0.5, 0.5), (-1.0, 0.0)),
    FoldLine("hem up", (0.5, 0.525), (0.0, -1.0)),
    FoldLine("top down", (0.5, 0.525), (0.0, 1.0)),
    FoldLine("bottom third up", (0.5, 0.64), (0.0, -1.0)),
    FoldLine("top third down", (0.5, 0.41), (0.0, 1.0)),
    FoldLine("left hem corner up", (0.41, 0.77), (_DIAG, -_DIAG)),
    FoldLine("right hem corner up", (0.59, 0.77), (-_DIAG, -_DIAG)),
    FoldLine("left shoulder in", (0.43, 0.16), (float(_SHOULDER[0]), float(_SHOULDER[1]))),
    FoldLine("right shoulder in", (0.57, 0.16), (float(-_SHOULDER[0]), float(_SHOULDER[1]))),
)
LINE_IDS: dict[str, int] = {line.name: i for i, line in enumerate(FOLD_LINES)}
MIN_GRASP_AREA = 1e-3  # of the table: about 4 camera pixels of 64 x 64


@dataclass(frozen=True)
class Noise:
    """How far a robot's fold is from its canonical line (the defaults are issue 33's)."""

    offset: float = 0.01  # line shift, share of the table (uniform +-)
    angle_deg: float = 3.0  # line turn, degrees (uniform +-)
    slip: float = 0.05  # probability that one layer too few is grasped

    @classmethod
    def none(cls) -> Noise:
        return cls(0.0, 0.0, 0.0)


def mirror(point: np.ndarray, line_point: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """``point`` reflected over the line through ``line_point`` with unit ``normal``."""
    return point - 2.0 * float((point - line_point) @ normal) * normal


def grasp_region(cloth: Cloth, line: FoldLine) -> BaseGeometry:
    """Where the robot takes the flap: on the pick side, the lowest layer that has cloth there (so
    that every layer on the pick side folds), in the outer half of that layer's flap (farther from
    the line than half its farthest point), and where no other layer lies on it if such a place of
    at least :data:`MIN_GRASP_AREA` exists (a robot pinches one layer more surely than a stack). Empty
    when no cloth lies on the pick side."""
    point, normal = np.asarray(line.point), np.asarray(line.normal)
    side = pick_side(point, normal)
    for i, layer in enumerate(cloth.layers):
        flap = layer.intersection(side)
        if flap.area > 1e-6:
            xy = shapely.get_coordinates(flap)
            reach = float(-((xy - point) @ normal).min())
            outer = flap.intersection(pick_side(point - 0.5 * reach * normal, normal))
            above = cloth.covers_above(i)
            if above is None:
                return outer
            single = outer.difference(above)
            return single if single.area >= MIN_GRASP_AREA else outer
    return side.intersection(cloth.outline)  # no cloth (to speak of) on the pick side


def nominal_grasp(cloth: Cloth, line: FoldLine) -> tuple[np.ndarray, np.ndarray] | None:
    """The zero-noise fold of ``line``: pick at the grasp region's representative point (a point
    inside it, shapely's, deterministic), place at its mirror. None if no cloth is on the pick side."""
    region = grasp_region(cloth, line)
    if region.is_empty or region.area <= 0:
        return None
    p = np.array(region.representative_point().coords[0])
    return p, mirror(p, np.asarray(line.point), np.asarray(line.normal))


def sample_grasp(cloth: Cloth, line: FoldLine, rng: np.random.Generator,
                 tries: int = 8) -> tuple[np.ndarray, np.ndarray] | None:
    """A grasp offset: a pick drawn uniformly from :func:`grasp_region` (64 candidates at a time from
    its bounding box), place at its mirror over the canonical line. None if the region is empty."""
    region = grasp_region(cloth, line)
    if region.is_empty or region.area <= 0:
        return None
    x0, y0, x1, y1 = region.bounds
    for _ in range(tries):
        xy = rng.uniform((x0, y0), (x1, y1), (64, 2))
        inside = shapely.contains_xy(region, xy[:, 0], xy[:, 1])
        if inside.any():
            p = xy[int(np.argmax(inside))]
            return p, mirror(p, np.asarray(line.point), np.asarray(line.normal))
    return nominal_grasp(cloth, line)


def jitter(pick: np.ndarray, place: np.ndarray, noise: Noise,
           rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The fold a robot makes of the commanded ``pick`` -> ``place``: the place turned about the pick
    by up to ``angle_deg`` and moved by up to twice ``offset`` along the fold's direction (which
    shifts the fold line by up to ``offset`` and turns it by the same angle)."""
    turn = np.deg2rad(rng.uniform(-noise.angle_deg, noise.angle_deg))
    shift = rng.uniform(-noise.offset, noise.offset)
    d = place - pick
    c, s = np.cos(turn), np.sin(turn)
    d = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
    length = float(np.linalg.norm(d))
    if length > 0:
        d = d * (length + 2.0 * shift) / length
    return pick, pick + d


def execute(cloth: Cloth, pick: np.ndarray, place: np.ndarray, noise: Noise,
            rng: np.random.Generator) -> tuple[Cloth | None, bool]:
    """Carry out the commanded fold with the robot's jitter and slip: the new configuration (None
    when the fold is invalid: nothing changes) and whether a layer slipped."""
    p, q = jitter(np.asarray(pick, float), np.asarray(place, float), noise, rng)
    slipped = bool(rng.random() < noise.slip)
    return fold_over(cloth, tuple(p), tuple(q), slip=int(slipped)), slipped


def to_pixels(point: np.ndarray, resolution: int) -> tuple[int, int]:
    """Table coordinates -> pixel (column, row) of the ``resolution``-pixel camera frame."""
    return tuple(int(v) for v in np.clip(np.floor(np.asarray(point) * resolution), 0, resolution - 1))  # type: ignore[return-value]


def from_pixels(pixel, resolution: int) -> np.ndarray:
    """Pixel (column, row) -> table coordinates of its centre."""
    return (np.asarray(pixel, float) + 0.5) / resolution


def binned(code, resolution: int, bins: int) -> tuple[int, int, int, int]:
    """A recorded action's bins: pick column, pick row, place column, place row at ``bins`` a side."""
    return tuple(min(int(v) * bins // resolution, bins - 1) for v in code)  # type: ignore[return-value]
