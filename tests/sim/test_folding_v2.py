"""Folding v2's simulator: the fold model, the canonical lines with noise, the nominal states and
their labels, the episodes (sim.folding.cloth.fold_over, lines, nominal, episodes)."""

import numpy as np
import pytest
import shapely.errors

from sim.folding import audit
from sim.folding.cloth import Cloth, count_iou, count_map, fold, fold_over
from sim.folding.episodes import GOALS, STRATEGIES, Collection, collect, run_episode
from sim.folding.lines import (
    FOLD_LINES,
    LINE_IDS,
    Noise,
    binned,
    execute,
    grasp_region,
    nominal_grasp,
    sample_grasp,
)
from sim.folding.nominal import DEPTH, MERGE, RESOLUTION, THRESHOLD, enumerate_nominal, label_many


@pytest.fixture(scope="module")
def states():
    """The nominal states (about 20 s on one core: the tests that need them are marked slow)."""
    return enumerate_nominal(DEPTH, MERGE, RESOLUTION)


def _noisy_folds(n_episodes: int, seed: int, noise: Noise | None = None):
    """(before, after) of random noisy folds along random episodes of up to three folds."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_episodes):
        cloth = Cloth.flat()
        for _ in range(3):
            k = int(rng.integers(len(FOLD_LINES)))
            grasp = sample_grasp(cloth, FOLD_LINES[k], rng)
            if grasp is None:
                break
            result, _ = execute(cloth, grasp[0], grasp[1], noise or Noise(), rng)
            if result is None:
                continue
            out.append((cloth, result))
            cloth = result
    return out


def test_every_layer_on_the_pick_side_folds_and_a_slip_leaves_the_lowest():
    flat = Cloth.flat()
    half = fold_over(flat, (0.35, 0.6), (0.65, 0.6))  # left half over the centre line
    assert len(half.layers) == 2 and half.outline.bounds[0] == pytest.approx(0.5, abs=1e-6)
    again = fold_over(half, (0.6, 0.8), (0.6, 0.3))  # hem up: both layers of the bottom fold
    assert len(again.layers) == 4
    slipped = fold_over(half, (0.6, 0.8), (0.6, 0.3), slip=1)  # the lowest held layer stays
    assert len(slipped.layers) == 3
    assert fold_over(flat, (0.35, 0.6), (0.65, 0.6), slip=1) is None  # one layer, nothing held


def test_area_is_conserved_by_noisy_folds():
    pairs = _noisy_folds(60, 0)
    assert len(pairs) > 100
    assert all(abs(after.area() - before.area()) < 1e-6 for before, after in pairs)


def test_a_fold_and_its_reverse_restore_the_shirt():
    """The reverse pinches only the flap where it lies (cloth.fold); v2's robot has no such action
    (its grasp at the place takes both layers there), so this checks the geometry, not an action."""
    flat = Cloth.flat()
    for line in FOLD_LINES:
        pick, place = nominal_grasp(flat, line)
        folded = fold_over(flat, tuple(pick), tuple(place))
        back = fold(folded, tuple(place), tuple(pick))  # pinch the flap where it lies, lay it back
        assert count_iou(count_map(back, 64), count_map(flat, 64)) > 0.999, line.name


def test_geometry_failures_are_under_one_percent():
    rng = np.random.default_rng(1)
    failures = attempts = 0
    for before, _ in _noisy_folds(80, 2):
        k = int(rng.integers(len(FOLD_LINES)))
        grasp = sample_grasp(before, FOLD_LINES[k], rng)
        if grasp is None:
            continue
        attempts += 1
        try:
            fold_over(before, tuple(grasp[0]), tuple(grasp[1]), strict=True)
        except shapely.errors.GEOSException:
            failures += 1
    assert attempts > 100 and failures / attempts < 0.01


def test_grasps_lie_on_the_flap_and_mirror_over_the_line():
    flat = Cloth.flat()
    rng = np.random.default_rng(3)
    for line in FOLD_LINES:
        region = grasp_region(flat, line)
        pick, place = sample_grasp(flat, line, rng)
        assert region.buffer(1e-9).contains(shapely.geometry.Point(pick)), line.name
        mid, normal = (pick + place) / 2, np.asarray(line.normal)
        assert float((mid - np.asarray(line.point)) @ normal) == pytest.approx(0.0, abs=1e-9)
        assert float((place - pick) @ normal) > 0  # the flap moves along the normal


@pytest.mark.slow  # the enumeration: about 20 s
def test_nominal_states_and_their_labels(states):
    """The counts of the enumeration; and no two states share a count map (each labels itself)."""
    assert (states.n_states, states.n_transitions()) == (578, 1572)
    assert np.bincount(states.depth).tolist() == [1, 14, 98, 465]
    own = label_many(list(states.configurations), states, THRESHOLD)
    assert [lab.state for lab in own] == list(range(states.n_states))


@pytest.mark.slow  # the enumeration: about 20 s
def test_goals_and_strategies_are_nominal_sequences(states):
    assert len(GOALS) == 5 and len(STRATEGIES) == 13 and len(set(STRATEGIES)) == 13
    ends = []
    for sequence in STRATEGIES:
        s = 0
        for name in sequence:
            s = int(states.table[s, LINE_IDS[name]])
            assert s >= 0, sequence
        ends.append(s)
    assert len(set(ends[:5])) == 5


def test_collections_are_deterministic_per_seed_and_differ_between_seeds():
    cfg = Collection()
    a, b, c = (collect(seed, 120, 0.65, cfg, 64) for seed in (0, 0, 1))
    assert [f.code for f in a.folds] == [f.code for f in b.folds]
    assert np.array_equal(a.first, b.first) and np.array_equal(a.second, b.second) and np.array_equal(a.fold, b.fold)
    assert all(np.array_equal(count_map(x, 32), count_map(y, 32)) for x, y in zip(a.configurations, b.configurations))
    assert [f.code for f in a.folds] != [f.code for f in c.folds]
    assert (a.fold >= 0).sum() == round(0.65 * 120) and len(a.fold) == 120


def test_a_strategy_step_that_changed_nothing_is_tried_again_as_it_is():
    """A slip from one layer holds nothing: the step is retried with its own line (a new grasp),
    never swapped for a random one; with every grasp slipping, the episode ends there."""
    plan = [LINE_IDS[name] for name in GOALS[2]]
    slippery = Collection(noise=Noise(slip=0.5))
    retried = 0
    for seed in range(30):
        rng = np.random.default_rng(seed)
        episode = run_episode(plan, slippery, 64, rng, strategy=2)
        assert [f.line for f in episode.folds] == plan[: len(episode.folds)]
        retried += len(episode.folds) < len(plan) or any(f.slipped for f in episode.folds)
    assert retried  # the draws did slip
    never = run_episode(plan, Collection(noise=Noise(slip=1.0)), 64, np.random.default_rng(0))
    assert never.folds == () and len(never.configurations) == 1


def test_similar_pairs_re_photograph_episode_ends_a_strategy_s_more_often():
    def similar(weight: float):
        plan = collect(0, 600, 0.65, Collection(strategy_weight=weight), 64)
        shown = plan.first[plan.fold < 0]
        assert np.array_equal(shown, plan.second[plan.fold < 0])  # one configuration, twice
        starts = set(plan.first[plan.fold >= 0].tolist())
        ends = {i for i in shown.tolist() if i not in starts}  # no fold of its episode starts there
        assert ends == set(shown.tolist())
        return plan.strategy[shown] >= 0

    assert similar(1e9).all()  # only strategies' ends
    even, twice = similar(1.0).mean(), similar(2.0).mean()
    assert 0.05 < even < twice < 0.5  # about 15 % of the episodes are strategies'


def test_recorded_actions_bin_within_the_image():
    plan = collect(0, 200, 0.65, Collection(), 64)
    for f in plan.folds:
        assert all(0 <= v < 64 for v in f.code) and all(0 <= b < 7 for b in binned(f.code, 64, 7))


@pytest.mark.slow  # the enumeration: about 20 s
def test_the_label_threshold_is_the_first_percentile_of_noisy_iou_on_calibration_seeds(states):
    configs, target = audit.noisy_sequences(states, 800, 1000, Noise(slip=0.0))
    own = states.iou(np.stack([count_map(c, RESOLUTION) for c in configs]))[np.arange(len(configs)), target]
    assert round(float(np.percentile(own, 1)), 3) == THRESHOLD


@pytest.mark.slow  # the enumeration: about 20 s
def test_at_most_two_percent_of_noisy_configurations_are_mislabelled(states):
    configs, target = audit.noisy_sequences(states, 800, 2000, Noise(slip=0.0))  # other seeds
    labels = np.array([lab.state for lab in label_many(configs, states, THRESHOLD)])
    assert len(configs) > 1500 and np.mean(labels != target) <= 0.02
