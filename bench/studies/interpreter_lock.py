"""Issue 36: does a Python-bound step of two local-dispatch cells run in parallel?

Local dispatch runs a sweep's cells as threads of one process; a work pool runs each in a process
of its own. This times one Python-bound piece of work (rendering a dataset: pymunk settling and
drawing, the kind of work `generate_dataset`, `execute_plans` and `explore_data` do) once alone,
twice at once as two threads of this process, and twice at once as two processes. Run it on an
otherwise idle machine with at least two cores; wall-clock seconds, repetitions alternating:

    python bench/studies/interpreter_lock.py                 # 600 pairs, 2 repetitions
    python bench/studies/interpreter_lock.py --pairs 40 --reps 1

Two threads taking about twice as long as one copy alone (and two processes about as long) says
that the copies took turns at the interpreter lock: one core idle (docs/performance.md, section 11).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def render(pairs: int) -> None:
    """One copy of the work: the default task's dataset of ``pairs`` pairs and 100 holdout images."""
    from ace_tasks import generation
    from configs.loader import load_config
    from sim.task import get_task

    cfg = load_config("default", [f"dataset.n_pairs={pairs}", "dataset.n_holdout=100"])
    generation.build_dataset(cfg.sim, cfg.dataset, get_task(cfg.task, cfg.sim))


def timed(run) -> float:
    started = time.perf_counter()
    run()
    return time.perf_counter() - started


def two_threads(pairs: int) -> None:
    threads = [threading.Thread(target=render, args=(pairs,)) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def two_processes(pairs: int) -> None:
    procs = [subprocess.Popen([sys.executable, __file__, "--one", "--pairs", str(pairs)]) for _ in range(2)]
    if any(p.wait() for p in procs):
        raise SystemExit("a process copy failed")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=600, help="pairs of each copy's dataset")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)  # a process copy
    args = ap.parse_args()
    if args.one:
        render(args.pairs)
        return
    render(min(args.pairs, 20))  # imports and first-call costs out of the timings
    rows = []
    for rep in range(args.reps):
        row = {"rep": rep, "alone_s": timed(lambda: render(args.pairs)),
               "two_threads_s": timed(lambda: two_threads(args.pairs)),
               "two_processes_s": timed(lambda: two_processes(args.pairs))}  # the processes' imports included
        rows.append({k: round(v, 2) for k, v in row.items()})
        print(f"rep {rep}: one copy alone {row['alone_s']:.2f} s; two as threads {row['two_threads_s']:.2f} s; "
              f"two as processes {row['two_processes_s']:.2f} s", file=sys.stderr)
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
