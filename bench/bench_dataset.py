"""Benchmark: dataset generation speed (issue 2 / issue 7 item 1).

Measures observations per second for physics (pymunk settling) and rendering separately,
then the full generation of T_100 + holdout (default profile: 2 x 2500 + 2500 = 7500
observations). Target: the 7500 observations in under 60 s on a 2-core machine.

    python bench/bench_dataset.py            # full measurement
    python bench/bench_dataset.py --tiny     # a few hundred observations (CI smoke)
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np

from ace_tasks import generation
from configs.loader import load_config
from sim.box.render import render_scene
from sim.box.state import N_STATES, STATES
from sim.box.world import SettlingError, settle_state
from sim.task import get_task


def time_parts(cfg, n: int, repeats: int) -> tuple[float, float]:
    """Median seconds per observation for physics and for rendering."""
    phys, rend = [], []
    for r in range(repeats):
        rng = np.random.default_rng(r)
        states = [STATES[i] for i in rng.integers(0, N_STATES, n)]
        t0 = time.perf_counter()
        scenes = []
        for s in states:
            try:
                scenes.append(settle_state(s, rng, cfg.sim))
            except SettlingError:
                pass
        t1 = time.perf_counter()
        for sc in scenes:
            render_scene(sc, rng, cfg.sim)
        t2 = time.perf_counter()
        phys.append((t1 - t0) / n)
        rend.append((t2 - t1) / len(scenes))
    return statistics.median(phys), statistics.median(rend)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="a quick run for CI")
    ap.add_argument("--profile", default="default")
    args = ap.parse_args()
    cfg = load_config(args.profile)
    n_parts, repeats = (100, 1) if args.tiny else (1000, 3)
    phys, rend = time_parts(cfg, n_parts, repeats)
    ds = cfg.dataset
    if args.tiny:
        ds = ds.model_copy(update={"n_pairs": 100, "n_holdout": 100})
    t0 = time.perf_counter()
    _, redone_p = generation.generate_pairs(cfg.sim, ds, get_task(cfg.task, cfg.sim))
    t1 = time.perf_counter()
    _, redone_h = generation.generate_holdout(cfg.sim, ds, get_task(cfg.task, cfg.sim))
    t2 = time.perf_counter()
    n_obs = 2 * ds.n_pairs + ds.n_holdout
    total = t2 - t0
    print(f"machine: {platform.processor() or platform.machine()}, {__import__('os').cpu_count()} cores, "
          f"python {platform.python_version()}; profile {args.profile}, image {cfg.sim.image_size} px")
    print("| part | per observation | observations / s |")
    print("|---|---|---|")
    print(f"| physics (pymunk settle) | {phys * 1e3:.2f} ms | {1 / phys:.0f} |")
    print(f"| rendering | {rend * 1e3:.2f} ms | {1 / rend:.0f} |")
    print(f"| full generation ({n_obs} obs) | {total / n_obs * 1e3:.2f} ms | {n_obs / total:.0f} |")
    print(f"T_100 pairs: {t1 - t0:.1f} s, holdout: {t2 - t1:.1f} s, total {total:.1f} s "
          f"(target < 60 s for 7500); drops redone: {redone_p + redone_h}")


if __name__ == "__main__":
    main()
