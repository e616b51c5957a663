"""Folding geometry with known answers (sim.folding.cloth)."""

import numpy as np
import pytest
from shapely.geometry import box

from sim.folding.cloth import Cloth, count_iou, count_map, fold

CENTRE_LEFT, CENTRE_RIGHT = (0.4, 0.6), (0.6, 0.6)  # their bisector is the shirt's centre line x = 0.5


def test_a_fold_along_the_centre_line_halves_the_visible_area_and_doubles_the_layers_under_it():
    flat = Cloth.flat()
    folded = fold(flat, CENTRE_LEFT, CENTRE_RIGHT)
    assert folded is not None
    assert folded.outline.area == pytest.approx(flat.outline.area / 2, rel=1e-6)
    assert folded.area() == pytest.approx(flat.area(), rel=1e-9)  # a fold keeps the cloth
    counts = count_map(folded)
    flat_counts = count_map(flat)
    assert counts.max() == 2
    right = flat_counts[:, 32:] > 0  # cells right of the centre line that the flat shirt covers
    assert (counts[:, 32:][right] == 2).mean() > 0.97  # symmetric shirt: nearly all doubled
    assert counts[:, :32].sum() == 0


def test_a_fold_and_its_mirrored_fold_restore_the_outline():
    flat = Cloth.flat()
    folded = fold(flat, CENTRE_LEFT, CENTRE_RIGHT)
    back = fold(folded, CENTRE_RIGHT, CENTRE_LEFT)  # pick the flap where it was laid, put it back
    assert back is not None
    assert back.outline.symmetric_difference(flat.outline).area < 1e-9
    assert count_iou(count_map(back), count_map(flat)) == 1.0


def test_invalid_folds_are_none():
    flat = Cloth.flat()
    assert fold(flat, (0.05, 0.05), (0.5, 0.5)) is None  # pick off the cloth
    assert fold(flat, (0.5, 0.5), (0.5, 0.5)) is None  # pick = place
    assert fold(flat, (0.5, 0.5), (0.5, 0.5 + 1e-12)) is None
    assert fold(flat, (0.5, 0.3), (0.5, -0.5)) is None  # the flap would leave the table


def test_the_gripper_moves_the_pinched_layer_and_those_above_only():
    two = Cloth((box(0.2, 0.2, 0.8, 0.8), box(0.5, 0.2, 0.8, 0.8)))  # a flap on the right half
    on_flap = fold(two, (0.7, 0.5), (0.3, 0.5))  # pinch the flap: only it moves (over x = 0.5)
    assert on_flap is not None and len(on_flap.layers) == 2
    assert on_flap.layers[0].equals(box(0.2, 0.2, 0.8, 0.8))
    assert on_flap.layers[1].symmetric_difference(box(0.2, 0.2, 0.5, 0.8)).area < 1e-12
    below = fold(Cloth((box(0.2, 0.2, 0.8, 0.8), box(0.6, 0.2, 0.8, 0.8))), (0.3, 0.5), (0.7, 0.5))
    assert below is not None  # pinching the base layer moves every layer on the pick side
    assert np.isclose(below.outline.area, 0.3 * 0.6)


def test_count_iou():
    a = np.array([[1, 2], [0, 1]])
    assert count_iou(a, a) == 1.0
    assert count_iou(a, np.zeros_like(a)) == 0.0
    assert count_iou(a, np.array([[1, 1], [0, 1]])) == pytest.approx(3 / 4)
    assert count_iou(np.zeros((2, 2)), np.zeros((2, 2))) == 1.0
