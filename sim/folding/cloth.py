"""Geometric cloth folding: a 2-D T-shirt as a stack of polygon layers, folded by pick-and-place.

The folding model of the geometric laundry-folding literature (g-folds): a fold is given by a
pick point and a place point on the table; the fold line is the perpendicular bisector of
pick -> place. The gripper pinches the cloth at the pick point from above, so it holds the
topmost layer under that point and everything above it: of those layers, the part on the pick
side of the line is mirrored over the line and laid on top, in reverse order (the layer that
was on top of the moving stack is now the lowest of the folded flap). Layers below the pinched
one stay. This is what lets a fold be undone: picking the flap where it was placed and putting
it back where it was picked moves only the flap.

Folding v2's :func:`fold_over` pinches the whole stack under the pick instead, so every layer on
the pick side folds, and models a slip (docs/folding-v2.md).

A fold is invalid (``None``) when the pick is off the cloth, when pick and place coincide,
when it moves less than :data:`MIN_MOVED_AREA` of cloth, or when the result leaves the table
(the unit square, which is also the camera's view).

Coordinates: the table is the unit square, x to the right, y downwards (image convention);
the flat shirt's outline is :data:`SHIRT_OUTLINE`. Polygon work is shapely's.

Configurations are compared by their layer-count maps (how many layers cover each cell of a
``resolution`` x ``resolution`` raster): :func:`count_iou` is sum(min) / sum(max) of two maps,
the IoU generalised to counts (1 for equal maps, 0 for disjoint ones).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import shapely
import shapely.errors
from shapely import affinity
from shapely.geometry import Point, Polygon, box
from shapely.geometry.base import BaseGeometry

# The flat T-shirt, symmetric about x = 0.5 (neck at the top, hem at the bottom).
SHIRT_OUTLINE: tuple[tuple[float, float], ...] = (
    (0.43, 0.16), (0.50, 0.21), (0.57, 0.16),  # neckline
    (0.68, 0.19), (0.88, 0.33), (0.81, 0.45), (0.68, 0.38),  # right shoulder and sleeve
    (0.68, 0.86), (0.32, 0.86),  # hem
    (0.32, 0.38), (0.19, 0.45), (0.12, 0.33), (0.32, 0.19),  # left sleeve and shoulder
)
TABLE = box(0.0, 0.0, 1.0, 1.0)
MIN_MOVED_AREA = 1e-3  # of the unit table: about 4 pixels of a 64 x 64 image
_EPS = 1e-9
_GRID = 1e-9  # fold_over's precision grid (shapely's grid_size), far below a pixel (1/64)


@dataclass(frozen=True)
class Cloth:
    """A folded configuration: cloth layers bottom first, each a (multi)polygon on the table."""

    layers: tuple[BaseGeometry, ...]

    @classmethod
    def flat(cls) -> Cloth:
        return cls((Polygon(SHIRT_OUTLINE),))

    @functools.cached_property
    def outline(self) -> BaseGeometry:
        """The area the cloth covers, seen from above (computed once: a configuration is immutable)."""
        return shapely.union_all(self.layers)

    def covers_above(self, i: int) -> BaseGeometry | None:
        """The area the layers above layer ``i`` (later in the stack) cover, None if there are none;
        each computed once per configuration (the grasp region of every line asks)."""
        if i + 1 >= len(self.layers):
            return None
        if i not in self._above:
            self._above[i] = shapely.union_all(self.layers[i + 1:])
        return self._above[i]

    @functools.cached_property
    def _above(self) -> dict[int, BaseGeometry]:
        return {}

    def layers_at(self, point: tuple[float, float]) -> list[int]:
        """Indices of the layers covering ``point`` (bottom first)."""
        p = Point(point)
        return [i for i, layer in enumerate(self.layers) if layer.covers(p)]

    def area(self) -> float:
        """Total cloth area (all layers): a fold never changes it."""
        return float(sum(layer.area for layer in self.layers))


def reflect(geom: BaseGeometry, point: np.ndarray, normal: np.ndarray) -> BaseGeometry:
    """Mirror ``geom`` over the line through ``point`` with unit ``normal``."""
    nx, ny = normal
    d = 2.0 * float(point @ normal)
    return affinity.affine_transform(
        geom, [1 - 2 * nx * nx, -2 * nx * ny, -2 * nx * ny, 1 - 2 * ny * ny, d * nx, d * ny]
    )


def pick_side(point: np.ndarray, normal: np.ndarray, reach: float = 4.0) -> Polygon:
    """The half-plane {x : (x - point) . normal < 0} (the pick side), as a large polygon."""
    tangent = np.array([-normal[1], normal[0]])
    a, b = point + reach * tangent, point - reach * tangent
    return Polygon([tuple(a), tuple(b), tuple(b - reach * normal), tuple(a - reach * normal)])


def fold(cloth: Cloth, pick: tuple[float, float], place: tuple[float, float]) -> Cloth | None:
    """The configuration after folding ``cloth`` from ``pick`` to ``place``, or None if invalid."""
    p, q = np.asarray(pick, float), np.asarray(place, float)
    length = float(np.linalg.norm(q - p))
    if length < _EPS:
        return None
    held = cloth.layers_at(pick)
    if not held:
        return None  # off the cloth
    lowest = max(held)  # the topmost layer under the pick: the gripper pinches from above
    normal = (q - p) / length
    mid = (p + q) / 2
    side = pick_side(mid, normal)
    stay, moved = list(cloth.layers[:lowest]), []
    for layer in cloth.layers[lowest:]:
        stay.append(layer.difference(side))
        moved.append(layer.intersection(side))
    if sum(m.area for m in moved) < MIN_MOVED_AREA:
        return None
    flap = [reflect(m, mid, normal) for m in reversed(moved)]
    layers = tuple(_clean(g) for g in (*stay, *flap) if g.area > _EPS)
    result = Cloth(tuple(g for g in layers if not g.is_empty))
    if not TABLE.buffer(1e-6).covers(result.outline):
        return None  # off the table (and out of the camera's view)
    return result


def fold_over(cloth: Cloth, pick: tuple[float, float], place: tuple[float, float], slip: int = 0,
              strict: bool = False) -> Cloth | None:
    """Folding v2's fold: the gripper pinches the whole stack under ``pick``, so every layer from the
    lowest one there up is folded over (its part on the pick side); ``slip`` layers of that stack,
    from the bottom, slip out of the grasp and stay (``slip=1``: one layer too few grasped, the real
    robot's main failure; a stack of one layer then holds nothing). None if invalid, also when the
    polygon work fails (:class:`shapely.errors.GEOSException`): the robot's fold failed (``strict``
    raises it instead, for counting such failures)."""
    held = cloth.layers_at(pick)
    if len(held) <= slip:
        return None  # off the cloth, or nothing held
    try:
        return _fold_from(cloth, held[slip], pick, place)
    except shapely.errors.GEOSException:
        if strict:
            raise
        return None


def _fold_from(cloth: Cloth, lowest: int, pick, place) -> Cloth | None:
    """Mirror the pick-side parts of layers ``lowest`` and up over the bisector of pick -> place, on
    a 1e-9 precision grid (no slivers from repeated clipping)."""
    p, q = np.asarray(pick, float), np.asarray(place, float)
    length = float(np.linalg.norm(q - p))
    if length < _EPS:
        return None
    normal = (q - p) / length
    mid = (p + q) / 2
    side = pick_side(mid, normal)
    stay, moved = list(cloth.layers[:lowest]), []
    for layer in cloth.layers[lowest:]:
        stay.append(layer.difference(side, grid_size=_GRID))
        moved.append(layer.intersection(side, grid_size=_GRID))
    if sum(m.area for m in moved) < MIN_MOVED_AREA:
        return None
    flap = [shapely.set_precision(reflect(m, mid, normal), _GRID) for m in reversed(moved)]
    layers = tuple(_clean(g) for g in (*stay, *flap) if g.area > _EPS)
    result = Cloth(tuple(g for g in layers if not g.is_empty))
    if not TABLE.buffer(1e-6).covers(result.outline):
        return None  # off the table (and out of the camera's view)
    return result


def _clean(geom: BaseGeometry) -> BaseGeometry:
    """Keep only the areal parts of a clipping result (drop slivers' lines and points)."""
    if geom.geom_type in ("Polygon", "MultiPolygon"):
        return geom
    parts = [g for g in getattr(geom, "geoms", []) if g.geom_type in ("Polygon", "MultiPolygon")]
    return shapely.union_all(parts) if parts else Polygon()


def cell_centres(resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """x and y of the centres of a resolution x resolution raster of the table (row-major)."""
    c = (np.arange(resolution) + 0.5) / resolution
    x, y = np.meshgrid(c, c)
    return x.ravel(), y.ravel()


def coverage(geom: BaseGeometry, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Boolean mask of the points (x, y) inside ``geom``."""
    if geom.is_empty:
        return np.zeros(x.shape, bool)
    return shapely.contains_xy(geom, x, y)


def count_map(cloth: Cloth, resolution: int = 64) -> np.ndarray:
    """Layers over each cell centre, ``uint8 (resolution, resolution)``, rows = y."""
    x, y = cell_centres(resolution)
    counts = np.zeros(x.shape, np.uint8)
    for layer in cloth.layers:
        counts += coverage(layer, x, y)
    return counts.reshape(resolution, resolution)


def count_iou(a: np.ndarray, b: np.ndarray) -> float:
    """sum(min) / sum(max) of two layer-count maps (the IoU of their counts); 1.0 for two empty maps."""
    a, b = np.asarray(a, np.int32), np.asarray(b, np.int32)
    top = np.maximum(a, b).sum()
    return 1.0 if top == 0 else float(np.minimum(a, b).sum() / top)


def count_iou_many(a: np.ndarray, maps: np.ndarray) -> np.ndarray:
    """:func:`count_iou` of one map against a stack of maps ``(n, r, r)``."""
    a = np.asarray(a, np.int32)[None]
    m = np.asarray(maps, np.int32)
    top = np.maximum(a, m).sum(axis=(1, 2))
    low = np.minimum(a, m).sum(axis=(1, 2))
    return np.where(top == 0, 1.0, low / np.maximum(top, 1))
