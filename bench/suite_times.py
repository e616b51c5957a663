"""The time a pytest run spent per test group, from its ``--durations=0`` lines (setup, call and
teardown summed), beside the run's wall-clock: how docs/performance.md's suite table is made.

    python -m pytest -n 2 --durations=0 ... > run.log; python bench/suite_times.py run.log [more.log ...]

Groups: each folder of tests/ (ace_tasks, configs, flows, ops, sim), tests/test_bench.py
(bench), tests/test_types.py (mypy) and the other top-level tests (structure). Under xdist the
sum is worker time, not wall-clock: two workers overlap.
"""

from __future__ import annotations

import re
import sys
from collections import defaultdict
from pathlib import Path

LINE = re.compile(r"^(\d+\.\d+)s (setup|call|teardown)\s+(tests/\S+?)::")
WALL = re.compile(r"=+ .*?in (\d+\.\d+)s")
SLOWEST = 6


def group(path: str) -> str:
    parts = path.split("/")
    if len(parts) > 2:
        return parts[1]
    return {"tests/test_bench.py": "bench", "tests/test_types.py": "mypy"}.get(path, "structure")


def times(log: Path) -> tuple[dict[str, float], dict[str, float], float | None]:
    per_group: dict[str, float] = defaultdict(float)
    per_test: dict[str, float] = defaultdict(float)
    wall = None
    for line in log.read_text(errors="replace").splitlines():
        if m := LINE.match(line):
            per_group[group(m[3])] += float(m[1])
            per_test[line.split(maxsplit=2)[2]] += float(m[1])
        elif (m := WALL.match(line)) and ("passed" in line or "failed" in line):
            wall = float(m[1])
    return per_group, per_test, wall


def main() -> None:
    runs = [(Path(p).name, *times(Path(p))) for p in sys.argv[1:]]
    groups = sorted({g for _, per_group, _, _ in runs for g in per_group})
    print("| group | " + " | ".join(name for name, *_ in runs) + " |")
    print("|---|" + "---:|" * len(runs))
    for g in groups:
        print(f"| {g} | " + " | ".join(f"{per_group.get(g, 0.0):.0f}" for _, per_group, _, _ in runs) + " |")
    print("| **worker time** | " + " | ".join(f"**{sum(pg.values()):.0f}**" for _, pg, _, _ in runs) + " |")
    print("| **wall-clock** | " + " | ".join(f"**{w:.0f}**" if w else "?" for *_, w in runs) + " |")
    for name, _, per_test, _ in runs:
        top = sorted(per_test.items(), key=lambda kv: -kv[1])[:SLOWEST]
        print(f"\n{name}, longest tests: " + "; ".join(f"{t.split('::')[-1][:60]} {s:.0f} s" for t, s in top))


if __name__ == "__main__":
    main()
