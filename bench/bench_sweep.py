"""Wall-clock, CPU use and peak memory of one sweep run, as a user runs it (``ace run SWEEP``).

Runs the sweep in a subprocess, samples the resident memory of its whole process tree
(the sweep process, the embedded Prefect server, any workers; with ``--dispatch deployment``
also the stack's process workers and the flow runs they start, not the stack's servers) from
``/proc`` once a second, and prints wall-clock, peak tree RSS, peak single-process RSS and the sweep's
step counts (executed vs naive, from its JSON summary). Run it twice on the same
``ACE_HOME`` for cold vs fully cached (benchmark 5 of issue 7).

CPU use (issue 36): the machine's busy share of all its cores (``/proc/stat``, so the machine
must be otherwise idle), sampled every second, over the whole run and from its start to the
moment the last cell finished (the sweep's last "cells: n/n finished" line), and the seconds
in which less than all but half a core was busy.

    python bench/bench_sweep.py table1 --home /tmp/ace-bench      # cold (fresh home)
    python bench/bench_sweep.py table1 --home /tmp/ace-bench      # again: fully cached
    python bench/bench_sweep.py smoke_ratio --tiny                # CI: a fresh temporary home, cold then
                                                                  # cached ($PREFECT_API_URL's server if set)
    python bench/bench_sweep.py table1 --home /tmp/ace-bench --ledger  # where its steps' time went
    python bench/bench_sweep.py table1 --home /tmp/ace-fp32 --set compute.precision=fp32  # as without bf16
    ACE_HOME=/tmp/ace-stack ace stack up --workers 2 && eval "$(ace stack env)"
    python bench/bench_sweep.py table1 --dispatch deployment          # cells on the stack's workers (cold:
                                                                      # a fresh stack home)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

PAGE = os.sysconf("SC_PAGE_SIZE")


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(c) for c in text.split()]


def _rss_bytes(pid: int) -> int:
    try:
        return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * PAGE
    except (OSError, IndexError, ValueError):
        return 0


def tree_rss(*roots: int) -> tuple[int, int]:
    """(sum, max) resident bytes over the ``roots`` and all their descendants, now."""
    total, largest, stack = 0, 0, list(roots)
    while stack:
        pid = stack.pop()
        rss = _rss_bytes(pid)
        total, largest = total + rss, max(largest, rss)
        stack.extend(_children(pid))
    return total, largest


def cpu_jiffies() -> tuple[int, int]:
    """(busy, total) jiffies of all cores since boot (``/proc/stat``; idle and iowait are not busy)."""
    fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    total = sum(fields[:8])  # user nice system idle iowait irq softirq steal (guest is inside user)
    return total - fields[3] - fields[4], total


def busy_share(samples: list[tuple[float, int, int]], until: float | None = None) -> float:
    """The busy share of all cores (0-1) from the first sample to ``until`` (default: the last)."""
    kept = [s for s in samples if until is None or s[0] <= until] or samples[:1]
    (_, b0, t0), (_, b1, t1) = kept[0], kept[-1]
    return (b1 - b0) / (t1 - t0) if t1 > t0 else 0.0


def idle_seconds(samples: list[tuple[float, int, int]], until: float | None = None) -> float:
    """Seconds (between samples) in which less than all cores but half a core was busy."""
    cores = os.cpu_count() or 1
    out = 0.0
    for (ta, ba, ja), (tb, bb, jb) in zip(samples, samples[1:]):
        if until is not None and tb > until:
            break
        if jb > ja and (bb - ba) / (jb - ja) * cores < cores - 0.5:
            out += tb - ta
    return out


def last_cell_finished(stderr: str) -> float | None:
    """The wall-clock time (epoch seconds, today) of the sweep's last "cells: n/n finished" line."""
    import datetime
    import re

    last = None
    for m in re.finditer(r"^(\d\d):(\d\d):(\d\d\.\d+) \| INFO .* cells: (\d+)/(\d+) finished", stderr, re.M):
        if m.group(4) == m.group(5):
            today = datetime.datetime.now().replace(hour=int(m.group(1)), minute=int(m.group(2)), second=0,
                                                    microsecond=0)
            last = today.timestamp() + float(m.group(3))
    return last


def stack_workers() -> list[int]:
    """The pids of the process workers ``ace stack up`` started for ``$ACE_HOME`` (none without a
    stack): a deployment-dispatched cell runs in a child of one of them, outside the sweep's tree."""
    from ops.stack import read_state

    return [int(w["pid"]) for w in (read_state() or {}).get("workers", [])]


class MemorySampler(threading.Thread):
    """Samples the RSS of process trees (``pid``, the pids ``more()`` names at that moment, and
    their descendants, summed) every ``interval`` seconds until stopped, and the machine's CPU
    jiffies. ``more`` is asked each time: a stack revives a dead worker under a new pid."""

    def __init__(self, pid: int, interval: float = 1.0, more: Callable[[], list[int]] = list):
        super().__init__(daemon=True)
        self.pid, self.interval, self.more = pid, interval, more
        self.roots_seen: set[int] = set()
        self.peak_total = self.peak_single = 0
        self.cpu: list[tuple[float, int, int]] = []  # (time.time(), busy, total jiffies) each second
        self._stop_event = threading.Event()

    def run(self) -> None:
        while not self._stop_event.is_set():
            roots = [self.pid, *self.more()]
            self.roots_seen.update(roots[1:])
            total, single = tree_rss(*roots)
            self.peak_total, self.peak_single = max(self.peak_total, total), max(self.peak_single, single)
            self.cpu.append((time.time(), *cpu_jiffies()))
            self._stop_event.wait(self.interval)

    def stop(self) -> None:
        self._stop_event.set()
        self.join()


def run_sweep(sweep: str, home: Path, extra_env: dict[str, str] | None = None, keep_api: bool = False,
              dispatch: str | None = None, overrides: list[str] | None = None) -> dict:
    env = {**os.environ, "ACE_HOME": str(home), **(extra_env or {})}
    if not keep_api:
        env.pop("PREFECT_API_URL", None)  # the embedded defaults, as a newcomer runs it
    started = time.perf_counter()
    where = ["--dispatch", dispatch] if dispatch else []
    where += [arg for o in overrides or [] for arg in ("--set", o)]
    proc = subprocess.Popen([sys.executable, "-m", "ops.cli", "run", sweep, "--json", *where],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sampler = MemorySampler(proc.pid, more=stack_workers if dispatch == "deployment" else list)  # $ACE_HOME's
    sampler.start()
    out, err = proc.communicate()
    wall = time.perf_counter() - started
    sampler.stop()
    if proc.returncode != 0:
        sys.stderr.write(err[-4000:])
        raise SystemExit(f"ace run {sweep} failed with exit status {proc.returncode}")
    summary = json.loads(out[out.index("{"):]) if "{" in out else {}
    (home / f"bench_sweep_{Path(sweep).stem}.stderr").write_text(err)  # a name or a path
    last = last_cell_finished(err)
    return {
        "sweep": sweep,
        "wall_s": round(wall, 1),
        "cpu_busy_pct": round(100 * busy_share(sampler.cpu), 1),
        "to_last_cell_s": round(last - sampler.cpu[0][0], 1) if last and sampler.cpu else None,
        "cpu_busy_to_last_cell_pct": round(100 * busy_share(sampler.cpu, last), 1) if sampler.cpu else None,
        "idle_core_s_to_last_cell": round(idle_seconds(sampler.cpu, last), 1),
        "peak_tree_rss_gib": round(sampler.peak_total / 2**30, 2),
        "peak_process_rss_gib": round(sampler.peak_single / 2**30, 2),
        "steps_executed": summary.get("sweep/steps_executed"),
        "steps_naive": summary.get("sweep/steps_naive"),
        "cells": summary.get("cells"),
        "workers_sampled": len(sampler.roots_seen),
    }


def time_by_step(home: Path, since: float = 0.0, cells: str | None = None) -> list[tuple[str, int, float]]:
    """(step, executions, seconds) from a home's execution ledger, most expensive first.

    ``cells``: only the step keys that cells whose label starts with it called (from the
    calls ledger), wherever and whenever they executed: what a cold run of them computes.
    """
    keys = None
    if cells is not None:
        calls = (json.loads(line) for line in (home / "calls.jsonl").read_text().splitlines())
        keys = {c["key"] for c in calls if str(c.get("cell")).startswith(cells)}
    totals: dict[str, list[float]] = {}
    seen: set[str] = set()
    for line in (home / "ledger.jsonl").read_text().splitlines():
        entry = json.loads(line)
        if entry["at"] < since or (keys is not None and (entry["key"] not in keys or entry["key"] in seen)):
            continue
        seen.add(entry["key"])
        totals.setdefault(entry["step"], []).append(entry["seconds"])
    return sorted(((k, len(v), sum(v)) for k, v in totals.items()), key=lambda r: -r[2])


def print_time_by_step(home: Path, since: float = 0.0, cells: str | None = None) -> None:
    rows = time_by_step(home, since, cells)
    total = sum(r[2] for r in rows) or 1.0
    print(f"time inside the steps (execution ledger of {home}): {total:.0f} s in all")
    print("| step | executions | seconds | share |")
    print("|---|---|---|---|")
    for name, n, sec in rows:
        print(f"| {name} | {n} | {sec:.0f} | {100 * sec / total:.1f} % |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep", help="a sweep config name or path (e.g. table1, smoke_table1)")
    ap.add_argument("--home", type=Path, help="ACE_HOME to run in (reuse it for the cached run)")
    ap.add_argument("--tiny", action="store_true", help="CI mode: a fresh temporary home, cold then cached, "
                    "on $PREFECT_API_URL's server where one is set")
    ap.add_argument("--ledger", action="store_true", help="only print where the time of --home's ledger went")
    ap.add_argument("--dispatch", choices=("local", "deployment"), help="deployment: the cells on the work pool of "
                    "the stack this shell points at (ace stack env); its ACE_HOME, which must be fresh for a cold run")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="an override for every cell, as `ace run --set` (e.g. compute.precision=fp32: a CPU "
                    "without bf16 units, on one that has them)")
    args = ap.parse_args()
    if args.dispatch == "deployment":
        if "PREFECT_API_URL" not in os.environ or "ACE_HOME" not in os.environ or args.home or args.tiny:
            raise SystemExit("--dispatch deployment measures the stack this shell points at: set its variables "
                             "(eval \"$(ace stack env)\"), without --home or --tiny (the stack's ACE_HOME is used)")
    if args.ledger:
        from configs.loader import load_sweep

        print_time_by_step(args.home, cells=f"{load_sweep(args.sweep)[0].name}/")
        return
    started = time.time()
    if args.dispatch == "deployment":
        rows = [run_sweep(args.sweep, Path(os.environ["ACE_HOME"]), keep_api=True, dispatch="deployment",
                          overrides=args.set)]
    elif args.tiny or args.home is None:
        with tempfile.TemporaryDirectory(prefix="ace-bench-") as tmp:
            rows = [run_sweep(args.sweep, Path(tmp), keep_api=args.tiny, dispatch=args.dispatch, overrides=args.set)
                    for _ in range(2)]
    else:
        rows = [run_sweep(args.sweep, args.home, dispatch=args.dispatch, overrides=args.set)]
    print("| sweep | wall s | CPU busy: whole run / start to last cell (s) | seconds with a core idle | "
          "peak tree RSS GiB | peak process RSS GiB | steps executed / naive |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['sweep']} | {r['wall_s']} | {r['cpu_busy_pct']} % / {r['cpu_busy_to_last_cell_pct']} % "
              f"({r['to_last_cell_s']}) | {r['idle_core_s_to_last_cell']} | {r['peak_tree_rss_gib']} "
              f"| {r['peak_process_rss_gib']} | {r['steps_executed']} / {r['steps_naive']} |")
    print(json.dumps(rows))
    if args.home is not None and (args.home / "ledger.jsonl").exists():
        print_time_by_step(args.home, since=started)


if __name__ == "__main__":
    main()
