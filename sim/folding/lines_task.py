"""Folding v2 behind the :class:`sim.task.Task` interface (``folding.model: fold_lines``; the design:
docs/folding-v2.md, "The design chosen for the interface").

- **States**: the nominal states (:func:`sim.folding.nominal.enumerate_nominal`: 578) and one
  more, *no state* (label -1, index ``n_states - 1``). A configuration's state is its label
  (:func:`sim.folding.nominal.label_many`); two configurations are equivalent when their labels
  are equal.
- **Actions**: one id per binned (pick, place) at ``bins`` a side (7: 2401 ids). Its code is its
  bins' centres in pixels of the :data:`FRAME`-pixel camera frame; a recorded pick and place is
  binned to its id (:func:`sim.folding.lines.binned`). A pair's id is the binning of what the
  robot recorded, never the canonical line that made it (ground truth).
- **Executing an id on a configuration** (the env; the table below): the robot grasps in the pick
  bin where a canonical fold would: the mean of the commanded (pick, place) of every pixel of
  every line's grasp region on *that* configuration that bins to the id (the paper's "bin means",
  taken from the geometry rather than from the data); any other id at its bins' centres, if that
  pick lies on the cloth (an arbitrary fold, as a robot carries out what it is told); an id whose
  pick misses the cloth is invalid. The env then folds with the robot's noise (:func:`sim.folding.lines.execute`)
  and carries on from the configuration the fold actually left (no snapping).
- **The transition table** (scoring only): ``T[s, u]`` is the state that executing ``u`` without
  noise on state ``s``'s nominal configuration leads to (no state included), for the ids a
  canonical grasp gives there; -1 where it changes nothing visible, for every other id (an
  arbitrary fold, which the env does carry out, is taken as no transition: computing all 2401
  ids of 578 states would take half an hour) and in the row of no state.
- **Data** (:meth:`FoldLinesTask.draw_pairs`): episodes of folds from the flat shirt
  (:func:`sim.folding.episodes.collect`); the holdout is the ends of random episodes of 0 to 3
  folds, each from its own generator.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import shapely

from configs.schema import DatasetConfig, FoldingConfig, SimConfig
from sim.cache import source_key, stored
from sim.collection import SPLIT_EPISODE, HoldoutDraw, PairDraw, seeded
from sim.folding import episodes, nominal
from sim.folding.cloth import Cloth, count_map, fold_over
from sim.folding.lines import FOLD_LINES, LINE_IDS, binned, grasp_region
from sim.folding.task import render_cloth

FRAME = 64  # pixels a side of the camera frame the robot records picks and places in


def action_id(code: Sequence[int], bins: int) -> int:
    """The id of a recorded (pick x, pick y, place x, place y) in pixels: its four bins."""
    pc, pr, qc, qr = binned(code, FRAME, bins)
    return ((pc * bins + pr) * bins + qc) * bins + qr


def bin_code(u: int, bins: int) -> tuple[int, int, int, int]:
    """The four bins (pick column, pick row, place column, place row) of id ``u``."""
    u, qr = divmod(u, bins)
    u, qc = divmod(u, bins)
    pc, pr = divmod(u, bins)
    return pc, pr, qc, qr


def episode_seed(seed: int) -> int:
    """The seed :func:`sim.folding.episodes.collect` draws a dataset's episodes with: derived from the
    data seed, so that its generators (``[episode_seed, 1, e]``) are not the renderer's
    (``[seed, 1, i]``, :func:`sim.collection.seeded`). bench/folding_task.py's seeds 0-4 are
    ``collect``'s own, so its statistics are of the same process on other draws."""
    return int(np.random.SeedSequence([seed, SPLIT_EPISODE, 1]).generate_state(1)[0])


@functools.lru_cache(maxsize=4)
def _pixel_centres() -> np.ndarray:
    c = (np.arange(FRAME) + 0.5) / FRAME
    x, y = np.meshgrid(c, c)
    return np.stack([x.ravel(), y.ravel()], 1)


def commands(cloth: Cloth, bins: int) -> dict[int, tuple[tuple[float, float], tuple[float, float]]]:
    """Every id some canonical line's grasp gives on ``cloth``, with the pick and place the robot
    makes of it there: the means, over the pixels of those grasp regions whose commanded fold bins
    to the id as the data record it (the pick's pixel and its mirror's pixel, :func:`action_id`),
    of the pixel (the pick) and its mirror over the line (the place)."""
    xy = _pixel_centres()
    picks, places = [], []
    for line in FOLD_LINES:
        region = grasp_region(cloth, line)
        if region.is_empty or region.area <= 0:
            continue
        inside = shapely.contains_xy(region, xy[:, 0], xy[:, 1])
        if not inside.any():
            continue
        pick = xy[inside]
        normal, point = np.asarray(line.normal), np.asarray(line.point)
        picks.append(pick)
        places.append(pick - 2.0 * ((pick - point) @ normal)[:, None] * normal)
    if not picks:
        return {}
    pick, place = np.concatenate(picks), np.concatenate(places)
    pixels = np.clip(np.floor(np.concatenate([pick, place], 1) * FRAME), 0, FRAME - 1).astype(np.int64)
    b = np.minimum(pixels * bins // FRAME, bins - 1)  # sim.folding.lines.binned, for many at once
    ids = ((b[:, 0] * bins + b[:, 1]) * bins + b[:, 2]) * bins + b[:, 3]
    out = {}
    for u in np.unique(ids):
        m = ids == u
        out[int(u)] = (tuple(pick[m].mean(0).tolist()), tuple(place[m].mean(0).tolist()))
    return out  # type: ignore[return-value]


@functools.lru_cache(maxsize=2)
def nominal_actions(bins: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`compute_nominal_actions`, kept in the process and on disk (:mod:`sim.cache`: 48 s
    of one core the first time)."""
    key = source_key(("sim.folding.cloth", "sim.folding.lines", "sim.folding.nominal", __name__), bins)
    table, given = stored("nominal-actions", key, lambda: compute_nominal_actions(bins))
    for a in (table, given):
        a.setflags(write=False)
    return table, given


def compute_nominal_actions(bins: int) -> tuple[np.ndarray, np.ndarray]:
    """The transition table ``(n_nominal + 1, bins ** 4) int16`` of :meth:`FoldLinesTask.transition_table`
    (its last row: no state) and the ``(bins ** 4,) bool`` ids some canonical grasp gives on some
    nominal state (:meth:`FoldLinesTask.action_set`)."""
    states = nominal.enumerate_nominal(nominal.DEPTH, nominal.MERGE, nominal.RESOLUTION)
    table = np.full((states.n_states + 1, bins ** 4), -1, np.int16)
    given = np.zeros(bins ** 4, bool)
    keys, maps = [], []
    for s, cloth in enumerate(states.configurations):
        for u, (pick, place) in commands(cloth, bins).items():
            given[u] = True
            result = fold_over(cloth, pick, place)
            if result is not None:
                keys.append((s, u))
                maps.append(count_map(result, states.resolution))
    labels = _labels_of_maps(np.stack(maps), states)
    for (s, u), t in zip(keys, labels):
        if t != s:  # a fold that changes nothing visible is invalid
            table[s, u] = t
    return table, given


def _labels_of_maps(maps: np.ndarray, states: nominal.NominalStates) -> np.ndarray:
    """Each count map's state index (no state: ``states.n_states``), in batches."""
    out = np.empty(len(maps), np.int64)
    for i in range(0, len(maps), 2048):
        iou = states.iou(maps[i:i + 2048])
        best = iou.argmax(1)
        out[i:i + 2048] = np.where(iou[np.arange(len(best)), best] >= nominal.THRESHOLD, best, states.n_states)
    return out


class FoldLinesTask:
    """Folding v2 (module docstring). Built without a ``sim`` config it is symbolic only."""

    name = "folding"
    state_note = ""
    action_legend = "pick bin -> place bin (column, row)"
    redo_label: str | None = None

    def __init__(self, cfg: FoldingConfig, sim: SimConfig | None, env: Callable[[FoldLinesTask], gym.Env]):
        self.cfg = cfg
        self._sim = sim
        self._env = env
        self.bins = cfg.bins
        self.nominal = nominal.enumerate_nominal(nominal.DEPTH, nominal.MERGE, nominal.RESOLUTION)
        self.no_state = self.nominal.n_states
        self.n_states = self.nominal.n_states + 1
        self.n_actions = self.bins ** 4
        self.collection = episodes.Collection()

    @property
    def sim(self) -> SimConfig:
        if self._sim is None:
            raise ValueError("this folding task was built without a sim config (symbolic only): "
                             "build it with get_task(task, sim) to render")
        return self._sim

    # --- ground truth -------------------------------------------------------------------
    def transition_table(self) -> np.ndarray:
        return nominal_actions(self.bins)[0]

    def labels(self, cloths: Sequence[Cloth]) -> np.ndarray:
        """``(n,) int16`` the state of each configuration (no state: :attr:`no_state`)."""
        return self._labels(self._maps(cloths))

    def _maps(self, cloths: Sequence[Cloth]) -> np.ndarray:
        """The configurations' count maps at the nominal states' resolution."""
        r = self.nominal.resolution
        return np.stack([count_map(c, r) for c in cloths]) if len(cloths) else np.zeros((0, r, r), np.uint8)

    def _labels(self, maps: np.ndarray) -> np.ndarray:
        return _labels_of_maps(maps, self.nominal).astype(np.int16) if len(maps) else np.zeros(0, np.int16)

    def configuration(self, state: int) -> Cloth:
        """State ``state``'s nominal configuration (no state has none)."""
        if not 0 <= state < self.no_state:
            raise ValueError(f"state {state} has no configuration (nominal states: 0..{self.no_state - 1})")
        return self.nominal.configurations[state]

    def goal_states(self, folds: tuple[tuple[str, ...], ...] = episodes.GOALS) -> tuple[int, ...]:
        """The nominal states of ``folds`` (:data:`sim.folding.episodes.GOALS`), each from the flat shirt."""
        out = []
        for sequence in folds:
            s = 0
            for name in sequence:
                s = int(self.nominal.table[s, LINE_IDS[name]])
                if s < 0:
                    raise ValueError(f"goal fold {sequence} is not among the nominal states")
            out.append(s)
        return tuple(out)

    def goal_protocol(self, split: str = "test") -> tuple[int, tuple[int, ...]]:
        """From the flat shirt (state 0) to each goal fold (the paper's protocol), or
        (``split="validation"``) to the end of each of the eight other strategies
        (:data:`sim.folding.episodes.OTHER_STRATEGIES`: reachable, none a goal fold's state; the
        data show them as often as the goals), for choosing settings without reading a test goal."""
        return 0, self.goal_states(episodes.GOALS if split == "test" else episodes.OTHER_STRATEGIES)

    # --- actions ------------------------------------------------------------------------
    def action_code(self, u: int) -> tuple[int, int, int, int]:
        """The centres of id ``u``'s bins, in pixels of the :data:`FRAME`-pixel camera frame."""
        return tuple(int((b + 0.5) * FRAME / self.bins) for b in bin_code(u, self.bins))  # type: ignore[return-value]

    def action_of_code(self, code) -> int | None:
        """The id of a code in the camera frame, or None for a code outside it."""
        pixels = [int(v) for v in code]
        return action_id(pixels, self.bins) if all(0 <= v < FRAME for v in pixels) else None

    def record_action(self, u: int, rng: np.random.Generator) -> tuple[int, ...]:
        return self.action_code(u)

    def codes(self) -> np.ndarray:
        return np.array([self.action_code(u) for u in range(self.n_actions)], dtype=np.int64)

    def code_high(self) -> int:
        return FRAME - 1

    def action_features(self) -> np.ndarray:
        """The four bins, each one-hot over ``bins``."""
        b = self.bins
        out = np.zeros((self.n_actions, 4 * b), np.float32)
        for k in range(4):
            out[np.arange(self.n_actions), k * b + (np.arange(self.n_actions) // b ** (3 - k)) % b] = 1.0
        return out

    def reverse_action(self, u: int) -> int | None:
        return None  # the robot has no unfold

    def reverse_ids(self) -> np.ndarray:
        return np.full(self.n_actions, -1, np.int64)

    def action_set(self) -> np.ndarray:
        """The ids some canonical grasp gives on some nominal state (192 at 7 bins): the robot's repertoire."""
        return nominal_actions(self.bins)[1]

    def command(self, cloth: Cloth, u: int) -> tuple[tuple[float, float], tuple[float, float]] | None:
        """The pick and place the robot makes of id ``u`` on ``cloth``: where a canonical fold's grasp
        would be (:func:`commands`), else the centres of its bins if the pick's lies on the cloth
        (an arbitrary fold, carried out as commanded); None if the pick misses the cloth."""
        grasp = commands(cloth, self.bins).get(int(u))
        if grasp is not None:
            return grasp
        pc, pr, qc, qr = ((b + 0.5) / self.bins for b in bin_code(u, self.bins))
        return ((pc, pr), (qc, qr)) if cloth.layers_at((pc, pr)) else None

    def describe_action(self, u: int) -> str:
        return self.describe_code(self.action_code(u))

    def describe_code(self, code: tuple[int, ...]) -> str:
        pc, pr, qc, qr = binned(code, FRAME, self.bins)
        return f"({pc},{pr})->({qc},{qr})"

    def describe_state(self, state: int) -> str:
        if state == self.no_state:
            return "no state"
        return f"folded x{int(self.nominal.depth[state])} #{state}"

    # --- data ---------------------------------------------------------------------------
    def sample_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """The states of the ends of ``n`` random episodes of 0 to 3 folds."""
        return self.labels([self.random_end(rng) for _ in range(n)])

    def random_end(self, rng: np.random.Generator) -> Cloth:
        k = int(rng.integers(0, self.collection.max_folds + 1))
        return episodes.run_episode([None] * k, self.collection, FRAME, rng).configurations[-1]

    def state_arrays(self, states: np.ndarray) -> np.ndarray:
        """16 x 16 layer-count maps of the states' nominal configurations (zeros for no state)."""
        states = np.asarray(states, np.int64)
        maps = np.zeros((len(states), 16, 16), np.int8)
        known = states < self.no_state
        if known.any():
            maps[known] = _pool16(self.nominal.maps[states[known]])
        return maps

    def draw_pairs(self, cfg: DatasetConfig) -> PairDraw:
        """:func:`sim.folding.episodes.collect`'s pairs: the actual configurations, the recorded
        picks and places, their ids, the labels of both ends and the configurations' count maps."""
        plan = episodes.collect(episode_seed(cfg.seed), cfg.n_pairs, cfg.action_fraction, self.collection, FRAME)
        maps = self._maps(plan.configurations)  # each configuration's map once: its label and its picture
        labels, grids = self._labels(maps), _pool16(maps)
        is_action = plan.fold >= 0
        action = np.full((cfg.n_pairs, 4), -1, np.int64)
        action[is_action] = np.array([plan.folds[k].code for k in plan.fold[is_action]], np.int64).reshape(-1, 4)
        ids = np.full(cfg.n_pairs, -1, np.int16)
        ids[is_action] = [action_id(c, self.bins) for c in action[is_action]]
        scenes1 = [plan.configurations[i] for i in plan.first]
        scenes2 = [plan.configurations[i] for i in plan.second]
        return PairDraw(is_action, action, ids, labels[plan.first], labels[plan.second], grids[plan.first],
                        grids[plan.second], scenes1, scenes2)

    def draw_holdout(self, cfg: DatasetConfig) -> HoldoutDraw:
        """The ends of ``n_holdout`` random episodes of 0 to 3 folds, each from its own generator."""
        scenes = [self.random_end(seeded(cfg.seed, SPLIT_EPISODE, i)) for i in range(cfg.n_holdout)]
        maps = self._maps(scenes)
        return HoldoutDraw(self._labels(maps), _pool16(maps), scenes)

    # --- observations -------------------------------------------------------------------
    def observe(self, state: int, rng: np.random.Generator) -> np.ndarray:
        return render_cloth(self.configuration(state), rng, self.sim, self.cfg)

    def render(self, state: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        return self.observe(state, rng), 0

    def render_scene(self, scene: Cloth | int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        """A configuration (or a state's nominal one) rendered."""
        cloth = scene if isinstance(scene, Cloth) else self.configuration(int(scene))
        return render_cloth(cloth, rng, self.sim, self.cfg), 0

    def make_env(self) -> gym.Env:
        return self._env(self)


def _pool16(maps: np.ndarray) -> np.ndarray:
    """Count maps max-pooled to 16 x 16, int8."""
    r = maps.shape[1]
    k = max(r // 16, 1)
    return maps.reshape(len(maps), r // k, k, r // k, k).max(axis=(2, 4)).astype(np.int8)
