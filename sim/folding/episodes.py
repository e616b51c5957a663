"""Folding v2's data collection: episodes of folds from the flat shirt, as a robot records them.

An episode starts from the flat shirt and makes up to ``max_folds`` folds with the robot's noise
(:mod:`sim.folding.lines`), never snapping: each fold acts on the configuration the last one
actually left. Most episodes fold at random (a length drawn from ``lengths``: by default always
three folds, the enumeration's depth; each fold a random canonical line whose pick side holds
cloth); a share ``strategy_share`` follows the :data:`STRATEGIES` (the five :data:`GOALS` and eight
other folding sequences) in turn, the first showing of each as it is and later ones with each
step replaced by a random line with probability ``substitute``. A fold that changes nothing (a
grasp that held nothing, a fold off the table) is retried, up to ``retries`` times: a strategy's
line as it is, a random fold with another random line.

Every fold is an action pair (before, after, the commanded pick and place in pixels); a similar
pair re-photographs the end of an episode (``similar_from="ends"``; or any configuration it went
through: ``"all"``), a strategy's twice as often as a random one's (``strategy_weight``), rendered
twice (each render has its own pose: the nudge).
The ground-truth line of each fold and whether a layer slipped are kept for scoring only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from sim.folding.cloth import Cloth
from sim.folding.lines import FOLD_LINES, LINE_IDS, Noise, execute, grasp_region, sample_grasp, to_pixels

# The closed-loop protocol's five goal folds, each from the flat shirt: a mirror-image pair that a
# roadmap must tell apart (the paper's folds 1 and 2), then three three-fold goals, each of which
# its first two folds reach in either order (they commute).
GOALS: tuple[tuple[str, ...], ...] = (
    ("left hem corner up", "left half over"),
    ("right hem corner up", "right half over"),
    ("left sleeve in", "right sleeve in", "hem up"),
    ("left hem corner up", "right hem corner up", "top down"),
    ("left shoulder in", "right shoulder in", "hem up"),
)
# Eight other folding sequences a person might show the robot.
OTHER_STRATEGIES: tuple[tuple[str, ...], ...] = (
    ("left sleeve in", "right sleeve in", "top third down"),
    ("left sleeve in", "right sleeve in", "bottom third up"),
    ("top down", "left half over"),
    ("top down", "right half over"),
    ("left side in", "right side in", "hem up"),
    ("left side in", "right side in", "bottom third up"),
    ("right sleeve in", "left sleeve in", "left half over"),
    ("left hem corner up", "right hem corner up", "hem up"),
)
STRATEGIES: tuple[tuple[str, ...], ...] = GOALS + OTHER_STRATEGIES


@dataclass(frozen=True)
class Collection:
    """How the episodes are drawn (the defaults are docs/folding-v2.md's, fixed from data statistics)."""

    max_folds: int = 3
    lengths: tuple[float, ...] = (0.0, 0.0, 1.0)  # P(1 fold), P(2 folds), ... of a random episode
    strategy_share: float = 0.15
    substitute: float = 0.5
    retries: int = 5
    similar_from: Literal["ends", "all"] = "ends"  # which configurations similar pairs re-photograph
    strategy_weight: float = 2.0  # how much likelier a strategy episode's configuration is re-photographed
    noise: Noise = field(default_factory=Noise)


@dataclass(frozen=True)
class Fold:
    """One fold an episode made."""

    line: int  # the canonical line (ground truth)
    code: tuple[int, int, int, int]  # commanded pick x, y and place x, y in pixels
    slipped: bool


@dataclass(frozen=True)
class Episode:
    """The configurations an episode went through (the flat shirt first) and its folds."""

    configurations: tuple[Cloth, ...]
    folds: tuple[Fold, ...]
    strategy: int  # index into STRATEGIES, or -1 for a random episode


def _random_line(cloth: Cloth, rng: np.random.Generator) -> int | None:
    """A uniformly random canonical line with cloth on its pick side."""
    lines = [k for k, line in enumerate(FOLD_LINES) if grasp_region(cloth, line).area > 1e-6]
    return int(lines[rng.integers(len(lines))]) if lines else None


def fold_once(cloth: Cloth, line: int, noise: Noise, resolution: int,
              rng: np.random.Generator) -> tuple[Cloth, Fold] | None:
    """One fold of canonical ``line`` with a drawn grasp and the robot's noise; None if nothing changed."""
    grasp = sample_grasp(cloth, FOLD_LINES[line], rng)
    if grasp is None:
        return None
    pick, place = grasp
    result, slipped = execute(cloth, pick, place, noise, rng)
    if result is None:
        return None
    return result, Fold(line, (*to_pixels(pick, resolution), *to_pixels(place, resolution)), slipped)


def run_episode(plan: list[int | None], cfg: Collection, resolution: int, rng: np.random.Generator,
                strategy: int = -1) -> Episode:
    """Fold the flat shirt along ``plan`` (a line id per step; None: a random line), retrying a fold
    that changed nothing (a slip that held nothing) as it was meant: a strategy's line again, with
    a new grasp, and a random step with another random line; the episode ends early where no fold
    works."""
    configs, folds = [Cloth.flat()], []
    for wanted in plan:
        done, line = None, wanted
        for _ in range(cfg.retries):
            if line is None:
                line = _random_line(configs[-1], rng)
                if line is None:
                    break  # no line has cloth to take
            done = fold_once(configs[-1], line, cfg.noise, resolution, rng)
            if done is not None:
                break
            line = wanted
        if done is None:
            break
        configs.append(done[0])
        folds.append(done[1])
    return Episode(tuple(configs), tuple(folds), strategy)


def draw_episode(cfg: Collection, resolution: int, rng: np.random.Generator, turn: int) -> Episode:
    """A random episode, or (with probability ``strategy_share``) a strategy with substitutions: the
    ``turn``-th strategy episode of a collection follows strategy ``turn mod 13`` (a person shows
    each strategy in turn, so each is shown about equally often: the first time as it is, later
    times with substitutions)."""
    if rng.random() < cfg.strategy_share:
        k = turn % len(STRATEGIES)
        substitute = 0.0 if turn < len(STRATEGIES) else cfg.substitute  # each is shown once as it is
        plan = [None if rng.random() < substitute else LINE_IDS[name] for name in STRATEGIES[k]]
        return run_episode(plan[: cfg.max_folds], cfg, resolution, rng, strategy=k)
    n = 1 + int(rng.choice(len(cfg.lengths), p=np.asarray(cfg.lengths) / np.sum(cfg.lengths)))
    return run_episode([None] * min(n, cfg.max_folds), cfg, resolution, rng)


@dataclass(frozen=True)
class PairPlan:
    """The pairs of a collection, before rendering: which configurations each pair shows.

    Pair i shows ``configurations[first[i]]`` and ``configurations[second[i]]``; an action pair
    records ``folds[fold[i]]`` (``fold[i] = -1`` for a similar pair, which shows one configuration
    twice)."""

    configurations: tuple[Cloth, ...]
    folds: tuple[Fold, ...]
    first: np.ndarray
    second: np.ndarray
    fold: np.ndarray
    episodes: int
    strategy: np.ndarray  # by configuration: its episode's strategy (index into STRATEGIES), -1 for random


def collect(seed: int, n_pairs: int, action_fraction: float, cfg: Collection, resolution: int) -> PairPlan:
    """Episodes (each from its own generator, seeded by (seed, episode)) until they made
    ``round(action_fraction * n_pairs)`` folds, the last one cut; the other pairs are similar pairs of
    configurations drawn from the episodes' ends (``similar_from="ends"``; the cut episode's end
    among them) or from every configuration they went through (``"all"``), a strategy episode's
    ``strategy_weight`` times as likely as a random one's (a person photographs what they showed
    more than what a robot tried); then the pairs shuffled."""
    n_action = round(action_fraction * n_pairs)
    configs: list[Cloth] = []
    folds: list[Fold] = []
    first, second, ends, strategy = [], [], [], []
    e = turn = 0
    while len(folds) < n_action:
        episode = draw_episode(cfg, resolution, np.random.default_rng([seed, 1, e]), turn)
        e += 1
        turn += episode.strategy >= 0
        base = len(configs)
        configs.extend(episode.configurations)
        strategy.extend([episode.strategy] * len(episode.configurations))
        ends.append(len(configs) - 1)
        for i, f in enumerate(episode.folds[: n_action - len(folds)]):
            first.append(base + i)
            second.append(base + i + 1)
            folds.append(f)
    rng = np.random.default_rng([seed, 2])
    pool = np.array(ends if cfg.similar_from == "ends" else range(len(configs)))
    p = np.where(np.asarray(strategy)[pool] >= 0, cfg.strategy_weight, 1.0)
    similar = pool[rng.choice(len(pool), size=n_pairs - n_action, p=p / p.sum())]
    order = rng.permutation(n_pairs)
    fold = np.concatenate([np.arange(n_action), np.full(len(similar), -1)])[order]
    return PairPlan(tuple(configs), tuple(folds), np.concatenate([first, similar])[order].astype(np.int64),
                    np.concatenate([second, similar])[order].astype(np.int64), fold.astype(np.int64), e,
                    np.array(strategy, np.int64))
