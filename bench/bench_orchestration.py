"""Benchmark: what Prefect and MLflow add to a sweep, against the same steps in a plain loop.

Both sides run every cell of a sweep, one cell at a time, in a fresh ``ACE_HOME``, each in
its own Python process (so both pay imports and start-up):

- orchestrated: ``ace run SWEEP`` with ``max_concurrency: 1``: Prefect (embedded server),
  the step cache, the ledgers, MLflow runs, metrics, artifacts and the sweep report;
- plain: the same pipeline under :func:`flows.plan.direct`: each step function called
  directly, a step with the same inputs run once (an in-memory memo), nothing logged.

Repetitions alternate the two; medians are quoted. The overhead per step call is
(orchestrated - plain) / step calls; ``--per-call-for N --cold-seconds T`` turns it into
the overhead share of a sweep of N step calls whose cold run took T seconds (for a sweep
too long to run twice, e.g. ``table1``). Target (issue 7): <= 5 % on ``table1``.

    python bench/bench_orchestration.py smoke_table1 --repeats 3
    python bench/bench_orchestration.py --tiny        # CI: one repetition, both sides at once (so its
                                                      # figures are no measurement), $PREFECT_API_URL's
                                                      # server if set
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]


def _sequential_copy(sweep: str, folder: Path) -> Path:
    """The sweep file with ``max_concurrency: 1`` (the plain loop is one cell at a time too)."""
    from configs.loader import read_profile, resolve_profile

    src = resolve_profile(sweep)
    raw = read_profile(src)
    raw["sweep"]["max_concurrency"] = 1
    raw["sweep"]["profile"] = str(resolve_profile(raw["sweep"].get("profile", "default"), src.parent))
    out = folder / f"{src.stem}_sequential.yaml"
    out.write_text(yaml.safe_dump(raw))
    return out


def _env(home: Path, keep_api: bool) -> dict[str, str]:
    """``keep_api`` (--tiny): use $PREFECT_API_URL where one is set (the test session's server)."""
    env = {**os.environ, "ACE_HOME": str(home), "PYTHONPATH": str(REPO)}
    if not keep_api:
        env.pop("PREFECT_API_URL", None)  # the embedded server, as a newcomer runs it
    return env


def orchestrated(sweep_file: Path, home: Path, keep_api: bool = False) -> dict:
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "ops.cli", "run", str(sweep_file), "--json"],
                         env=_env(home, keep_api), cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if out.returncode:
        raise SystemExit(f"ace run failed:\n{out.stderr[-3000:]}")
    summary = json.loads(out.stdout[out.stdout.index("{"):])
    return {"wall_s": wall, "flow_s": summary["sweep/wall_seconds"], "calls": summary["sweep/steps_naive"],
            "executed": summary["sweep/steps_executed"]}


def plain(sweep_file: Path, home: Path, keep_api: bool = False) -> dict:
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, str(Path(__file__)), "--plain-loop", str(sweep_file)],
                         env=_env(home, keep_api), cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if out.returncode:
        raise SystemExit(f"plain loop failed:\n{out.stderr[-3000:]}")
    return {"wall_s": wall, **json.loads(out.stdout.strip().splitlines()[-1])}


def _plain_loop(sweep_file: str) -> None:
    """Run in the child process: every cell's pipeline with steps called directly."""
    from configs.loader import load_sweep
    from flows.ace_flow import pipeline
    from flows.plan import direct
    from storage import settings

    settings.configure_environment()
    _, cells = load_sweep(sweep_file)
    t0 = time.perf_counter()
    with direct() as memo:
        for cfg in cells:
            pipeline(cfg, run_id="")
    print(json.dumps({"loop_s": time.perf_counter() - t0, "executed": len(memo)}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep", nargs="?", default="smoke_table1")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tiny", action="store_true", help="one repetition, both sides at once, and $PREFECT_API_URL's "
                    "server if set (CI: that it runs, not what it measures)")
    ap.add_argument("--per-call-for", type=int, help="step calls of a larger sweep to extrapolate to")
    ap.add_argument("--cold-seconds", type=float, help="that sweep's measured cold wall-clock")
    ap.add_argument("--plain-loop", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.plain_loop:
        _plain_loop(args.plain_loop)
        return
    repeats = 1 if args.tiny else args.repeats
    rows_o, rows_p = [], []
    with tempfile.TemporaryDirectory(prefix="ace-orch-") as tmp:
        sweep_file = _sequential_copy(args.sweep, Path(tmp))
        if args.tiny:  # CI: that both sides run, not what they take; they run at once, in homes of their own
            with ThreadPoolExecutor(2) as pool:
                both = pool.submit(orchestrated, sweep_file, Path(tmp) / "o0", True), \
                    pool.submit(plain, sweep_file, Path(tmp) / "p0", True)
                rows_o.append(both[0].result())
                rows_p.append(both[1].result())
        else:
            for r in range(repeats):
                rows_o.append(orchestrated(sweep_file, Path(tmp) / f"o{r}"))
                rows_p.append(plain(sweep_file, Path(tmp) / f"p{r}"))
    med = lambda rows, k: statistics.median(x[k] for x in rows)  # noqa: E731
    o_wall, p_wall, o_flow, p_loop = med(rows_o, "wall_s"), med(rows_p, "wall_s"), med(rows_o, "flow_s"), \
        med(rows_p, "loop_s")
    calls = rows_o[0]["calls"]
    print(f"sweep {args.sweep}, one cell at a time, {repeats} repetitions (medians); {calls} step calls, "
          f"{rows_o[0]['executed']} executed orchestrated, {rows_p[0]['executed']} in the plain loop")
    print("| | orchestrated (Prefect + MLflow) | plain loop | ratio |")
    print("|---|---|---|---|")
    print(f"| process wall-clock s | {o_wall:.1f} | {p_wall:.1f} | {o_wall / p_wall:.2f} |")
    print(f"| sweep / loop body s | {o_flow:.1f} | {p_loop:.1f} | {o_flow / p_loop:.2f} |")
    per_call = (o_flow - p_loop) / calls
    fixed = (o_wall - o_flow) - (p_wall - p_loop)
    print(f"orchestration overhead per step call {per_call:.3f} s; extra fixed start-up {fixed:.1f} s "
          f"(embedded Prefect server, MLflow)")
    if args.per_call_for and args.cold_seconds:
        extra = per_call * args.per_call_for + fixed
        print(f"extrapolated to {args.per_call_for} step calls and a {args.cold_seconds:.0f} s cold run: "
              f"{extra:.0f} s = {100 * extra / args.cold_seconds:.1f} % overhead (target <= 5 %)")


if __name__ == "__main__":
    main()
