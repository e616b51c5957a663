"""Folding v2's ground truth: the nominal states and the label of any configuration.

The nominal states are the configurations the canonical folds (:data:`sim.folding.lines.FOLD_LINES`,
each at its zero-noise grasp) make from the flat shirt in at most ``depth`` folds, breadth-first;
two configurations are one state when the count IoU of their layer-count maps
(:func:`sim.folding.cloth.count_iou`) is at least ``merge``. ``table[s, k]`` is the state line k
makes from state s (-1: invalid there, a fold that merges back into s, or no state: it leads
beyond ``depth``).

A configuration's label (:func:`label`) is its nearest nominal state by count IoU when that IoU is
at least the threshold, else -1 (no state); the margin between the best and the second-best
IoU says how close the call was. The threshold is calibrated on the robot's noise
(docs/folding-v2.md, bench/folding_task.py), not chosen as a round number.
"""


from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sim.cache import source_key, stored
from sim.folding.cloth import Cloth, count_map, fold_over
from sim.folding.lines import FOLD_LINES, nominal_grasp

DEPTH = 3  # the enumeration's depth: the longest episode (episodes are capped at it)
MERGE = 0.95  # about the median count IoU of a noisy fold sequence with its own state (0.945)
RESOLUTION = 32  # of the count maps (a 1 % jitter is a third of a cell)
THRESHOLD = 0.729  # the label rule's: the 1st percentile of that IoU on calibration seeds (bench/folding_task.py)

def levels(maps: np.ndarray, layers: int) -> np.ndarray:
    """``(n, layers * r * r) float32``: for each layer count k in 1..layers, where a map has at least
    k layers. sum(min(a, b)) of two maps is the dot product of their levels (up to the larger count
    either can have), which makes the count IoU of many maps against many one matrix product."""
    flat = np.asarray(maps).reshape(len(maps), -1)
    k = np.arange(1, layers + 1, dtype=flat.dtype)
    return (flat[:, None, :] >= k[None, :, None]).reshape(len(flat), -1).astype(np.float32)


def totals(maps: np.ndarray) -> np.ndarray:
    """``(n,) float32``: each map's sum (its cloth area in cells, layers counted)."""
    return np.asarray(maps).reshape(len(maps), -1).sum(1).astype(np.float32)


def iou_matrix(a_levels: np.ndarray, a_totals: np.ndarray, b_levels: np.ndarray,
               b_totals: np.ndarray) -> np.ndarray:
    """Count IoU ``(len(a), len(b))``: sum(min) / sum(max), sum(max) = sum(a) + sum(b) - sum(min)."""
    low = a_levels @ b_levels.T
    top = a_totals[:, None] + b_totals[None, :] - low
    return low / np.maximum(top, 1.0)


@dataclass(frozen=True)
class NominalStates:
    """The enumerated states: representatives, count maps (and their levels), fold depth, and the
    transitions over the canonical lines."""

    configurations: tuple[Cloth, ...]
    maps: np.ndarray  # (n, r, r) uint8
    depth: np.ndarray  # (n,) folds from the flat shirt
    table: np.ndarray  # (n, len(FOLD_LINES)) successor state or -1
    levels: np.ndarray  # levels(maps, 2 ** max depth): no configuration of the states has more layers
    totals: np.ndarray  # totals(maps)

    @property
    def n_states(self) -> int:
        return len(self.configurations)

    @property
    def resolution(self) -> int:
        return int(self.maps.shape[1])

    def n_transitions(self) -> int:
        return int((self.table >= 0).sum())

    def iou(self, maps: np.ndarray) -> np.ndarray:
        """Count IoU ``(len(maps), n_states)`` of configurations' maps against every state."""
        layers = self.levels.shape[1] // self.resolution ** 2
        return iou_matrix(levels(maps, layers), totals(maps), self.levels, self.totals)


def _frontier_folds(configs: list[Cloth], frontier: list[int], resolution: int) -> list[tuple]:
    """Every canonical line's zero-noise fold of every frontier state: (state, line, result, map)."""
    results = []
    for s in frontier:
        for k, line in enumerate(FOLD_LINES):
            grasp = nominal_grasp(configs[s], line)
            result = None if grasp is None else fold_over(configs[s], tuple(grasp[0]), tuple(grasp[1]))
            if result is not None:
                results.append((s, k, result, count_map(result, resolution)))
    return results


@functools.lru_cache(maxsize=4)
def enumerate_nominal(depth: int, merge: float, resolution: int) -> NominalStates:
    """:func:`enumerate_states`, kept in the process and on disk (:mod:`sim.cache`: 15-20 s of one
    core the first time)."""
    key = source_key(("sim.folding.cloth", "sim.folding.lines", "sim.folding.nominal"), depth, merge, resolution)
    out = stored("nominal-states", key, lambda: enumerate_states(depth, merge, resolution))
    for a in (out.maps, out.depth, out.table, out.levels, out.totals):
        a.setflags(write=False)
    return out


def enumerate_states(depth: int, merge: float, resolution: int) -> NominalStates:
    """Breadth-first from the flat shirt over the canonical lines at their zero-noise grasps, one
    depth at a time: every fold of the frontier, then each result, in order, is the earlier state
    (or new state of this depth) it has the highest IoU with if that reaches ``merge``, else a new
    state (up to ``depth``; beyond it, no state)."""
    layers = 2 ** depth  # a fold at most doubles the layers anywhere
    flat = Cloth.flat()
    configs, maps, depths = [flat], [count_map(flat, resolution)], [0]
    table = {0: [-1] * len(FOLD_LINES)}
    frontier = [0]
    while frontier:
        results = _frontier_folds(configs, frontier, resolution)
        if not results:
            break
        known = np.stack(maps)
        new_maps = np.stack([r[3] for r in results])
        new_levels, new_totals = levels(new_maps, layers), totals(new_maps)
        to_known = iou_matrix(new_levels, new_totals, levels(known, layers), totals(known))
        added_levels = np.empty_like(new_levels)  # of the results that became states at this depth
        added_totals = np.empty_like(new_totals)
        n_added = 0
        frontier = []
        for i, (s, k, result, m) in enumerate(results):
            j, best = int(np.argmax(to_known[i])), float(to_known[i].max())
            if n_added:
                among = iou_matrix(new_levels[i:i + 1], new_totals[i:i + 1], added_levels[:n_added],
                                   added_totals[:n_added])[0]
                if among.max() > best:
                    j, best = len(known) + int(np.argmax(among)), float(among.max())
            if best >= merge:
                table[s][k] = j if j != s else -1  # a fold that changes nothing visible is invalid
            elif depths[s] + 1 <= depth:
                added_levels[n_added], added_totals[n_added] = new_levels[i], new_totals[i]
                n_added += 1
                table[s][k] = len(configs)
                table[len(configs)] = [-1] * len(FOLD_LINES)
                frontier.append(len(configs))
                configs.append(result)
                maps.append(m)
                depths.append(depths[s] + 1)
    stack = np.stack(maps)
    out = NominalStates(tuple(configs), stack, np.array(depths, np.int16),
                        np.array([table[s] for s in range(len(configs))], dtype=np.int32), levels(stack, layers),
                        totals(stack))
    for a in (out.maps, out.depth, out.table, out.levels, out.totals):
        a.setflags(write=False)
    return out


@dataclass(frozen=True)
class Label:
    """A configuration's label and how clear it was."""

    state: int  # the nearest nominal state, or -1 (below the threshold)
    nearest: int  # the nearest nominal state, whatever its IoU
    iou: float  # with the nearest
    margin: float  # best minus second-best IoU


def label_many(cloths: Sequence[Cloth | None], states: NominalStates, threshold: float) -> list[Label]:
    """The nominal state each configuration is (:class:`Label`); a None configuration is no state."""
    real = [c for c in cloths if c is not None]
    iou = states.iou(np.stack([count_map(c, states.resolution) for c in real])) if real else np.zeros((0, 1))
    out, r = [], 0
    for c in cloths:
        if c is None:
            out.append(Label(-1, -1, 0.0, 0.0))
            continue
        row, r = iou[r], r + 1
        order = np.argsort(-row, kind="stable")[:2]
        best = float(row[order[0]])
        second = float(row[order[1]]) if len(order) > 1 else 0.0
        out.append(Label(int(order[0]) if best >= threshold else -1, int(order[0]), best, best - second))
    return out


def label(cloth: Cloth | None, states: NominalStates, threshold: float) -> Label:
    """:func:`label_many` of one configuration."""
    return label_many([cloth], states, threshold)[0]
