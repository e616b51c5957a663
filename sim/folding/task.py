"""The simulated T-shirt folding task: canonical folds, the state set, rendering (docs/folding.md).

The robot of the paper folds a T-shirt by pick-and-place; here :mod:`sim.folding.cloth` folds a 2-D
outline geometrically. The task is made discrete the way the paper discretises its actions:
pick and place are pixels, binned at ``bins`` per image side (7 bins: 14 % of the image; the
paper ~15 %), and the robot's folds are the :data:`FOLDS`, each a pick bin and a place bin (its
pixel coordinates are the bins' centres, the paper's "mean actions of each bin").

States are the configurations reachable from the flat shirt in at most ``max_folds`` folds of
:data:`FOLDS`, two configurations being one state when the IoU of their layer-count maps is at
least ``iou_threshold`` (0.9: the closest two distinct states of the default task reach 0.873,
tests/sim/test_folding.py). A fold that would leave that set (a fourth fold), pick off the
cloth, move nothing (or too little to make another state) or push cloth off the table is
invalid and changes nothing. Fully folded states can be dead ends (no valid fold left). After a fold
the simulator continues from the state's representative configuration (the first one found),
as the box task continues from its symbolic state.

Observations are top-down images of the table: the shirt under a random small shift and
rotation, shaded darker where more layers lie, with darker fold edges, random lighting (the
``sim`` section's ranges, shared with box stacking) and sensor noise.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from configs.schema import FoldingConfig, SimConfig
from sim.collection import TableCollection
from sim.folding.cloth import Cloth, count_iou, count_iou_many, count_map, coverage, fold
from sim.lighting import sample_lighting

CLOTH_COLOUR = np.array([0.24, 0.42, 0.70])  # a blue shirt
TABLE_COLOUR = np.array([0.80, 0.76, 0.68])  # light felt
LAYER_SHADE = 0.17  # each layer beyond the first darkens the cloth by this share
EDGE_SHADE = 0.72  # brightness of the edge of the top layer (fold edges, outline)


@dataclass(frozen=True)
class Fold:
    """One of the robot's folds: a pick bin and a place bin, given at 7 bins per side."""

    name: str
    pick: tuple[int, int]  # (column, row) of the pick bin
    place: tuple[int, int]


# Bins (column, row) at 7 per side; their centres are (i + 0.5) / 7 of the image.
FOLDS: tuple[Fold, ...] = (
    Fold("left sleeve in", (1, 2), (3, 2)),
    Fold("right sleeve in", (5, 2), (3, 2)),
    Fold("left half over", (2, 4), (4, 4)),
    Fold("right half over", (4, 4), (2, 4)),
    Fold("hem up", (3, 5), (3, 2)),
    Fold("top down", (3, 2), (3, 4)),
    Fold("left hem corner up", (2, 5), (4, 3)),
    Fold("right hem corner up", (4, 5), (2, 3)),
)
_FOLD_BINS = 7

# The evaluation protocol's five goal folds (paper Sec. VI: one start, five goals), from the flat
# shirt (state 0): two mirror-image half folds (which a roadmap must tell apart, like the paper's
# folds 1 and 2), two two-step folds and a three-step one.
GOAL_FOLDS: tuple[tuple[str, ...], ...] = (
    ("left half over",),
    ("right half over",),
    ("left sleeve in", "right sleeve in"),
    ("left hem corner up", "right hem corner up"),
    ("left sleeve in", "right sleeve in", "hem up"),
)


# Goals for choosing settings (execution.pairs: validation), none of them a goal fold above.
VALIDATION_FOLDS: tuple[tuple[str, ...], ...] = (
    ("hem up",),
    ("top down",),
    ("left sleeve in", "hem up"),
    ("right sleeve in", "hem up"),
)


def bin_centre(index: int, bins: int) -> float:
    """Centre of bin ``index`` of ``bins`` along a side of the unit table."""
    return (index + 0.5) / bins


def fold_points(f: Fold, bins: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """Pick and place of a fold on the unit table: the centres of the bins holding its nominal points."""
    def snap(b: tuple[int, int]) -> tuple[float, float]:
        nominal = [bin_centre(i, _FOLD_BINS) for i in b]
        return tuple(bin_centre(min(int(v * bins), bins - 1), bins) for v in nominal)  # type: ignore[return-value]
    return snap(f.pick), snap(f.place)


@dataclass(frozen=True)
class FoldingStates:
    """The enumerated state set: representatives, their count maps, fold depth, transitions."""

    configurations: tuple[Cloth, ...]
    maps: np.ndarray  # (n, r, r) uint8
    depth: np.ndarray  # (n,) folds from the flat shirt
    table: np.ndarray  # (n, n_folds) successor index or -1


@functools.lru_cache(maxsize=4)
def enumerate_states(cfg: FoldingConfig) -> FoldingStates:
    """Breadth-first from the flat shirt over :data:`FOLDS`, merging configurations by count IoU."""
    points = [fold_points(f, cfg.bins) for f in FOLDS]
    configs, maps, depth = [Cloth.flat()], [count_map(Cloth.flat(), cfg.resolution)], [0]
    rows: dict[int, list[int]] = {}
    frontier = [0]
    while frontier:
        nxt = []
        for s in frontier:
            row = []
            for pick, place in points:
                result = fold(configs[s], pick, place)
                if result is None:
                    row.append(-1)
                    continue
                m = count_map(result, cfg.resolution)
                iou = count_iou_many(m, np.stack(maps))
                j = int(np.argmax(iou))
                if iou[j] >= cfg.iou_threshold:
                    row.append(j if j != s else -1)  # a fold that changes nothing visible is invalid
                elif depth[s] + 1 > cfg.max_folds:
                    row.append(-1)  # beyond the task's state set
                else:
                    configs.append(result)
                    maps.append(m)
                    depth.append(depth[s] + 1)
                    row.append(len(configs) - 1)
                    nxt.append(len(configs) - 1)
            rows[s] = row
        frontier = nxt
    table = np.array([rows[s] for s in range(len(configs))], dtype=np.int16)
    out = FoldingStates(tuple(configs), np.stack(maps), np.array(depth, np.int16), table)
    for a in (out.maps, out.depth, out.table):
        a.setflags(write=False)
    return out


class FoldingTask(TableCollection):
    """The folding task behind the :class:`sim.task.Task` interface. Built without a ``sim`` config
    it is symbolic only; rendering then refuses with a clear error."""

    name = "folding"
    state_note = ""
    action_legend = "the folds"
    redo_label: str | None = None

    def __init__(self, cfg: FoldingConfig, sim: SimConfig | None, env: Callable[[FoldingTask], gym.Env]):
        """``env`` builds the environment that carries folds out (:class:`sim.folding.env.FoldingEnv`;
        given by :func:`sim.folding.make_task`, so that the env imports the task and not the reverse)."""
        self.cfg = cfg
        self._sim = sim
        self._env = env
        self._states = enumerate_states(self.cfg)
        self.n_states = len(self._states.configurations)
        self.n_actions = len(FOLDS)
        self._points = [fold_points(f, self.cfg.bins) for f in FOLDS]
        bins = {(self._bin(p), self._bin(q)): u for u, (p, q) in enumerate(self._points)}
        self._by_bins = bins

    # --- symbolic side ----------------------------------------------------------------
    def transition_table(self) -> np.ndarray:
        return self._states.table

    def reverse_action(self, u: int) -> int | None:
        p, q = self._points[u]
        return self._by_bins.get((self._bin(q), self._bin(p)))

    def configuration(self, state: int) -> Cloth:
        return self._states.configurations[state]

    def goal_states(self, folds: tuple[tuple[str, ...], ...] = GOAL_FOLDS) -> tuple[int, ...]:
        """The states of ``folds`` (:data:`GOAL_FOLDS`), each folded from the flat shirt (state 0)."""
        ids = {f.name: u for u, f in enumerate(FOLDS)}
        out = []
        for sequence in folds:
            s = 0
            for name in sequence:
                s = int(self.transition_table()[s, ids[name]])
                if s < 0:
                    raise ValueError(f"goal fold {sequence} is not valid in this task's state set")
            out.append(s)
        return tuple(out)

    def goal_protocol(self, split: str = "test") -> tuple[int, tuple[int, ...]]:
        """From the flat shirt (state 0) to each goal fold (the paper's protocol), or to each of
        :data:`VALIDATION_FOLDS` (``split="validation"``)."""
        return 0, self.goal_states(GOAL_FOLDS if split == "test" else VALIDATION_FOLDS)

    @property
    def sim(self) -> SimConfig:
        if self._sim is None:
            raise ValueError("this folding task was built without a sim config (symbolic only): "
                             "build it with get_task(task, sim) to render")
        return self._sim

    def depth(self, state: int) -> int:
        return int(self._states.depth[state])

    def state_of(self, cloth: Cloth) -> int:
        """Index of the state ``cloth`` is (count IoU >= threshold), or -1."""
        iou = count_iou_many(count_map(cloth, self.cfg.resolution), self._states.maps)
        j = int(np.argmax(iou))
        return j if iou[j] >= self.cfg.iou_threshold else -1

    def equivalent(self, a: Cloth, b: Cloth) -> bool:
        """Ground truth: whether two configurations are the same (count IoU >= threshold)."""
        r = self.cfg.resolution
        return count_iou(count_map(a, r), count_map(b, r)) >= self.cfg.iou_threshold

    def apply(self, cloth: Cloth, u: int) -> Cloth | None:
        """Fold ``cloth`` with fold ``u`` in the simulator; None if invalid (nothing changes)."""
        pick, place = self._points[u]
        return fold(cloth, pick, place)

    # --- actions in pixels --------------------------------------------------------------
    def _bin(self, point: tuple[float, float]) -> tuple[int, int]:
        b = self.cfg.bins
        return tuple(min(max(int(v * b), 0), b - 1) for v in point)  # type: ignore[return-value]

    def action_code(self, u: int) -> tuple[int, int, int, int]:
        """Pick x, pick y, place x, place y of fold ``u`` in pixels of the ``resolution``-pixel
        camera frame (its bins' centres); the rendered image size does not change it."""
        (px, py), (qx, qy) = self._points[u]
        s = self.cfg.resolution
        return int(px * s), int(py * s), int(qx * s), int(qy * s)

    def record_action(self, u: int, rng: np.random.Generator) -> tuple[int, int, int, int]:
        """Pick and place pixels as a robot logs them: scattered within the bins around their centres."""
        s, b = self.cfg.resolution, self.cfg.bins
        spread = self.cfg.action_noise * s / b
        code = np.asarray(self.action_code(u), float) + rng.uniform(-spread, spread, 4)
        return tuple(int(v) for v in np.clip(np.floor(code), 0, s - 1))  # type: ignore[return-value]

    def action_of_code(self, pixels) -> int | None:
        """The fold whose pick and place bins hold these pixels (the SM's binning), or None."""
        s = self.cfg.resolution
        px, py, qx, qy = (float(v) / s for v in pixels)
        return self._by_bins.get((self._bin((px, py)), self._bin((qx, qy))))

    def codes(self) -> np.ndarray:
        return np.array([self.action_code(u) for u in range(self.n_actions)], dtype=np.int64)

    def code_high(self) -> int:
        return self.cfg.resolution - 1

    def action_features(self) -> np.ndarray:
        """The four bins (pick column and row, place column and row), each one-hot over ``bins``."""
        b = self.cfg.bins
        out = np.zeros((self.n_actions, 4 * b), dtype=np.float32)
        for u, (p, q) in enumerate(self._points):
            for k, v in enumerate((*self._bin(p), *self._bin(q))):
                out[u, k * b + v] = 1.0
        return out

    def reverse_ids(self) -> np.ndarray:
        return np.array([-1 if (r := self.reverse_action(u)) is None else r for u in range(self.n_actions)], np.int64)

    def sample_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """The last states of ``n`` random folding sequences from the flat shirt: each draws a length
        0..max_folds and folds with uniformly random valid folds (stopping early at a dead end)."""
        table = self.transition_table()
        out = np.empty(n, np.int16)
        for i in range(n):
            s = 0
            for _ in range(int(rng.integers(0, self.cfg.max_folds + 1))):
                valid = np.nonzero(table[s] >= 0)[0]
                if not len(valid):
                    break
                s = int(table[s, valid[rng.integers(len(valid))]])
            out[i] = s
        return out

    def state_arrays(self, states: np.ndarray) -> np.ndarray:
        """16 x 16 layer-count maps (the ``resolution`` maps, max-pooled)."""
        maps = self._states.maps[np.asarray(states, np.int64)]
        r = self.cfg.resolution
        k = max(r // 16, 1)
        return maps.reshape(len(maps), r // k, k, r // k, k).max(axis=(2, 4)).astype(np.int8)

    def describe_action(self, u: int) -> str:
        return FOLDS[u].name

    def describe_code(self, code: tuple[int, ...]) -> str:
        u = self.action_of_code(code)
        return "?" if u is None else self.describe_action(u)

    def describe_state(self, state: int) -> str:
        return f"folded x{self.depth(state)} #{state}"

    # --- observations -------------------------------------------------------------------
    def observe(self, state: int, rng: np.random.Generator) -> np.ndarray:
        return render_cloth(self.configuration(state), rng, self.sim, self.cfg)

    def render(self, state: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        return self.observe(state, rng), 0

    def make_env(self) -> gym.Env:
        return self._env(self)


@functools.lru_cache(maxsize=8)
def _pixel_grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    c = (np.arange(n) + 0.5) / n
    x, y = np.meshgrid(c, c)
    return x.ravel(), y.ravel()


def render_cloth(cloth: Cloth, rng: np.random.Generator, sim: SimConfig, cfg: FoldingConfig) -> np.ndarray:
    """A top-down RGB ``uint8 (H, W, 3)`` image of ``cloth`` with random pose, lighting and noise."""
    light = sample_lighting(rng, sim)
    angle = np.deg2rad(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg))
    shift = rng.uniform(-cfg.shift, cfg.shift, 2)
    k, size = sim.supersample, sim.image_size
    n = size * k
    u, v = _pixel_grid(n)
    # pixel -> table: undo the shirt's shift and rotation about the table centre
    c, s = np.cos(-angle), np.sin(-angle)
    du, dv = u - 0.5 - shift[0], v - 0.5 - shift[1]
    x, y = 0.5 + c * du - s * dv, 0.5 + s * du + c * dv
    flat_count = np.zeros(n * n, np.int16)
    flat_top = np.full(n * n, -1, np.int16)
    for i, layer in enumerate(cloth.layers):
        inside = coverage(layer, x, y)
        flat_count += inside
        flat_top[inside] = i
    count, top = flat_count.reshape(n, n), flat_top.reshape(n, n)
    weave = 1.0 + 0.04 * np.sin(2 * np.pi * 40 * u.reshape(n, n)) * np.sin(2 * np.pi * 40 * v.reshape(n, n))
    img = np.empty((n, n, 3), np.float32)
    img[:] = TABLE_COLOUR * weave[..., None]
    shade = np.clip(1.0 - LAYER_SHADE * (count - 1), 0.35, 1.0)
    on = count > 0
    img[on] = CLOTH_COLOUR * shade[on][:, None]
    edge = np.zeros((n, n), bool)
    edge[1:, :] |= top[1:, :] != top[:-1, :]
    edge[:, 1:] |= top[:, 1:] != top[:, :-1]
    img[edge] *= EDGE_SHADE
    t = light.temperature
    tint = np.array([1.0 + t, 1.0 + 0.2 * t, 1.0 - t], np.float32)
    ax, ay = u.reshape(n, n), 1.0 - v.reshape(n, n)
    ramp = light.brightness * (1.0 + light.gradient * (0.5 - np.cos(light.angle) * ax - 0.3 * ay))
    img *= ramp[..., None] * tint
    img = img.reshape(size, k, size, k, 3).sum(axis=(1, 3)) / (k * k)
    img += rng.normal(0.0, sim.noise_std, img.shape).astype(np.float32)
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
