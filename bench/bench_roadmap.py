"""Benchmark: roadmaps for the whole w grid plus scoring, vs a pairwise reference clustering.

Latents are synthetic but shaped like the real thing: 2500 pairs of the default dataset
plan (1625 action pairs; similar pairs share a state), each of the 288 states a centre in
16-d, each observation its centre plus noise; 2500 holdout latents, 1000 test pairs.

The reference clusters point by point as the public IROS code does (grow a component by
every point at L1 distance < eps), vectorised per point with numpy, once per w. The
project cuts one single-linkage tree at every w. Partitions are asserted equal.
Targets: grid + scoring < 5 s, for each roadmap method (the v2 grid includes V2's c_max
optimisation); clustering >= 50x faster than the reference.

    python bench/bench_roadmap.py [--tiny]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ace_tasks import grid as roadmap_grid
from ace_tasks import scoring
from ace_tasks.roadmap import LinkageTree, points_of, similar_pair_stats
from configs.loader import load_config
from sim.box.state import ACTIONS, N_STATES, transition_table
from sim.collection import plan_pairs
from sim.task import get_task

BOX = get_task("box_stacking", None)  # the box task's actions and truth (symbolic)


def reference_components(points: np.ndarray, eps: float) -> np.ndarray:
    n = len(points)
    labels = np.full(n, -1)
    k = 0
    for seed in range(n):
        if labels[seed] >= 0:
            continue
        labels[seed] = k
        frontier = [seed]
        while frontier:
            i = frontier.pop()
            near = np.nonzero((labels < 0) & (np.abs(points - points[i]).sum(1) < eps))[0]
            labels[near] = k
            frontier.extend(near.tolist())
        k += 1
    return labels


def synthetic(n_pairs: int, n_holdout: int, seed: int = 0):
    cfg = load_config("default", [f"dataset.n_pairs={n_pairs}"])
    is_action, s1, aid = plan_pairs(cfg.dataset, BOX)
    s2 = np.where(is_action, transition_table()[s1, np.maximum(aid, 0)], s1)
    rng = np.random.default_rng(seed)
    centres = rng.normal(0, 1.0, (N_STATES, 16))
    obs = lambda s: centres[s] + rng.normal(0, 0.08, (len(s), 16))  # noqa: E731
    action = np.array([ACTIONS[u] if u >= 0 else (-1, -1, -1, -1) for u in aid])
    hold_states = rng.integers(0, N_STATES, n_holdout)
    return obs(s1), obs(s2), is_action, action, s1, s2, obs(hold_states), hold_states, cfg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true")
    args = ap.parse_args()
    n_pairs, n_hold, n_test = (300, 300, 100) if args.tiny else (2500, 2500, 1000)
    z1, z2, is_action, action, s1, s2, hz, hs, cfg = synthetic(n_pairs, n_hold)
    pts = points_of(z1, z2)
    states = scoring.point_states(s1, s2)
    mu0, sigma0 = similar_pair_stats(z1, z2, is_action)
    grid = cfg.roadmap.w_grid.values
    pairs = scoring.sample_eval_pairs(n_hold, n_test, 0, 2610)

    t0 = time.perf_counter()
    res = roadmap_grid.evaluate_grid(pts, states, is_action, action, mu0, sigma0, hz, hs, pairs, cfg.roadmap,
                                     cfg.eval.max_paths, task=BOX)
    total = time.perf_counter() - t0
    v2_cfg = cfg.roadmap.model_copy(update={"method": "v2"})
    t0 = time.perf_counter()
    v2 = roadmap_grid.evaluate_grid(pts, states, is_action, action, mu0, sigma0, hz, hs, pairs, v2_cfg,
                                    cfg.eval.max_paths, task=BOX)
    v2_total = time.perf_counter() - t0

    t0 = time.perf_counter()
    tree = LinkageTree(pts)
    ours = [tree.cut(mu0 + w * sigma0) for w in grid]
    ours_t = time.perf_counter() - t0
    ref_grid = grid if not args.tiny else grid[::4]
    t0 = time.perf_counter()
    ref = [reference_components(pts, mu0 + w * sigma0) for w in ref_grid]
    ref_t = (time.perf_counter() - t0) * len(grid) / len(ref_grid)
    for w, r in zip(ref_grid, ref):
        assert np.array_equal(ours[grid.index(w)], r), f"partitions differ at w={w}"

    best = max(r["test_pct_any"] for r in res["rows"] if "skipped" not in r)
    print(f"{len(pts)} latent points, {len(grid)} values of w, {n_test} test pairs (best % any {best:.1f})")
    print("| what | seconds |")
    print("|---|---|")
    print(f"| whole grid, epsilon: clustering + roadmaps + selection features + scoring ({len(grid)} w) | "
          f"{total:.2f} |")
    print(f"| whole grid, v2: average linkage + V2's c_max optimisation + the same ({len(v2['rows'])} w) | "
          f"{v2_total:.2f} |")
    print(f"| clustering only, project (one linkage tree, {len(grid)} cuts) | {ours_t:.3f} |")
    print(f"| clustering only, pairwise reference (x{len(grid)} w) | {ref_t:.2f} |")
    print(f"clustering speed-up {ref_t / ours_t:.0f}x (target >= 50x); grid + scoring {total:.2f} s, v2 "
          f"{v2_total:.2f} s (target < 5 s each); "
          "partitions equal")


if __name__ == "__main__":
    main()
