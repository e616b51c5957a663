"""Benchmark: the folding task's simulator and data generation (issue 17; target: F_100 < 60 s).

Measures the state enumeration (breadth-first over the folds, a cold cache), one fold with its
count map, one rendered observation, and the full generation of F_100 (1150 pairs) and its holdout
(configs/tshirt.yaml: 2 x 1150 + 1000 = 3300 observations) in one process. With ``--pictures``
it also writes the documentation's pictures (docs/images/folding-*.png): the start and the five
goal folds, and one observation of each under the nuisance.

    python bench/bench_folding.py              # full measurement
    python bench/bench_folding.py --pictures   # and the docs' pictures
    python bench/bench_folding.py --tiny       # CI: a few dozen observations
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from ace_tasks import generation
from configs.loader import load_config
from configs.schema import FoldingConfig
from sim import folding
from sim.folding import task as folding_task
from sim.folding.cloth import count_map
from sim.task import get_task

DOCS = Path(__file__).resolve().parents[1] / "docs" / "images"


def _median_seconds(fn, n: int, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        times.append((time.perf_counter() - t0) / n)
    return statistics.median(times)


def pictures(task) -> list[Path]:
    """The start and goal folds, clean (no nuisance) and as the camera sees them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from configs.schema import SimConfig

    clean_sim = SimConfig(image_size=128, brightness=(1.0, 1.0), temperature=(0.0, 0.0), gradient=0.0, noise_std=0.0)
    clean = folding.make_task(task.cfg.model_copy(update={"shift": 0.0, "rotation_deg": 0.0}), clean_sim)
    states = (0, *task.goal_states())
    names = ["start:the flat shirt",
             *(f"fold {i + 1}:" + ":".join(seq) for i, seq in enumerate(folding_task.GOAL_FOLDS))]
    fig, axes = plt.subplots(2, 6, figsize=(15, 5.6))
    rng = np.random.default_rng(0)
    for k, (s, name) in enumerate(zip(states, names)):
        axes[0, k].imshow(clean.observe(s, rng))
        axes[0, k].set_title("\n".join(name.split(":")), fontsize=8)
        axes[1, k].imshow(task.observe(s, rng))
        axes[1, k].set_title(f"observed ({task.sim.image_size} px)", fontsize=8)
    for ax in axes.ravel():
        ax.axis("off")
    fig.suptitle("The folding task's start and five goal folds: top, the configuration; bottom, one observation "
                 "(shift, rotation, lighting, noise)", fontsize=10)
    DOCS.mkdir(parents=True, exist_ok=True)
    out = DOCS / "folding-goals.png"
    fig.savefig(out, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return [out]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="a quick run for CI")
    ap.add_argument("--pictures", action="store_true", help="also write docs/images/folding-*.png")
    args = ap.parse_args()
    cfg = load_config("tshirt")
    folding_task.enumerate_states.cache_clear()
    t0 = time.perf_counter()
    task = get_task(cfg.task, cfg.sim)
    enum_s = time.perf_counter() - t0
    cloth = task.configuration(0)  # type: ignore[attr-defined]
    n = 20 if args.tiny else 300
    fold_s = _median_seconds(lambda: count_map(task.apply(cloth, 2)), n)  # type: ignore[attr-defined]
    rng = np.random.default_rng(0)
    render_s = _median_seconds(lambda: task.observe(int(rng.integers(task.n_states)), rng), n)
    ds = cfg.dataset.model_copy(update={"n_pairs": 40, "n_holdout": 20}) if args.tiny else cfg.dataset
    t0 = time.perf_counter()
    data = generation.build_dataset(cfg.sim, ds, task=task)
    gen_s = time.perf_counter() - t0
    n_obs = 2 * len(data.pairs) + len(data.holdout)
    print(f"machine: {platform.machine()}, {platform.python_version()}; folding task "
          f"{FoldingConfig() == cfg.task.folding and 'defaults' or cfg.task.folding}")
    print("| part | time | |")
    print("|---|---|---|")
    print(f"| state enumeration ({task.n_states} states, {task.n_actions} folds) | {enum_s:.2f} s | cold |")
    print(f"| one fold + its count map | {1e3 * fold_s:.2f} ms | median of 3 x {n} |")
    print(f"| one observation ({cfg.sim.image_size} px) | {1e3 * render_s:.2f} ms | median of 3 x {n} |")
    print(f"| F_100 + holdout: {len(data.pairs)} pairs + {len(data.holdout)} holdout = {n_obs} observations | "
          f"{gen_s:.1f} s | target < 60 s |")
    if args.pictures:
        for path in pictures(task):
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
