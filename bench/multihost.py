"""Several hosts, measured side by side in one run (docs/performance.md, "Several hosts").

Hosts A, B and C are network namespaces with their own address, name, ACE_HOME and checkout
copy, sharing the services (tests/multihost/cluster.py: moto's S3 server with credentials,
PostgreSQL, the Prefect and MLflow servers). It measures:

1. a small cold sweep (toy profile, eps-LSR, two seeds) through the work pool on 1 worker
   (B's worker paused) and another of the same size (two other seeds: cold too) on 2 workers;
2. the second sweep again on host C, warm, from a fresh ACE_HOME: into its own MLflow
   experiment (steps executed: 0 expected) and into a fresh one (only the logging steps run),
   each time against the cold run's; then a larger sweep shaped like table1 (7 frameworks x 2
   seeds), cold on both workers and warm on host C (how a warm run's cost grows with the sweep);
3. S3 requests and bytes per computed step (the 1-worker run, host A's requests) and per
   cached step call (the first warm run, host C's), from the S3 server's request log;
4. one cold ``ace run toy`` on host C with step state in the bucket against one in ACE_HOME.

    python bench/multihost.py            # as root; about 10 minutes on 2 cores
"""

from __future__ import annotations

import json
import os
import re
import signal
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.multihost.cluster import cluster  # noqa: E402

LINE = re.compile(r'^(\S+) .*"(GET|PUT|HEAD|POST|DELETE) /([^ ?]*)(\?\S*)? HTTP')


TABLE1 = ["eps-lsr", "ab-lsr", "a-lsr", "c-lsr", "eb-lsr", "e-lsr", "ace-lsr"]


def sweep_file(folder: Path, name: str, seeds: list[int], frameworks: list[str] = ["eps-lsr"]) -> Path:  # noqa: B006
    path = folder / f"{name}.yaml"
    path.write_text(f"sweep:\n  name: {name}\n  profile: toy\n  frameworks: [{', '.join(frameworks)}]\n"
                    f"  ratios: [0.5]\n  seeds: {seeds}\n")
    return path


def requests(log: Path, address: str, start: int) -> list[tuple[str, str]]:
    """(method, bucket/key) of the requests ``address`` sent, from line ``start`` of the log on."""
    out = []
    for line in log.read_text().splitlines()[start:]:
        m = LINE.match(line)
        if m and m.group(1) == address:
            out.append((m.group(2), m.group(3)))
    return out


def log_length(log: Path) -> int:
    return len(log.read_text().splitlines())


def object_sizes(s3: dict) -> dict[str, int]:
    import boto3

    client = boto3.client("s3", endpoint_url=s3["endpoint"], region_name="us-east-1",
                          aws_access_key_id=s3["AWS_ACCESS_KEY_ID"], aws_secret_access_key=s3["AWS_SECRET_ACCESS_KEY"])
    sizes = {}
    for page in client.get_paginator("list_objects_v2").paginate(Bucket=s3["bucket"]):
        for obj in page.get("Contents", []):
            sizes[f"{s3['bucket']}/{obj['Key']}"] = obj["Size"]
    return sizes


def traffic(reqs: list[tuple[str, str]], sizes: dict[str, int]) -> dict[str, float]:
    """Requests by method, and the bytes of the objects read (GET) and written (PUT)."""
    by = Counter(method for method, _ in reqs)
    return {"requests": len(reqs), **{m: by[m] for m in ("GET", "PUT", "HEAD")},
            "bytes_get": sum(sizes.get(key, 0) for method, key in reqs if method == "GET"),
            "bytes_put": sum(sizes.get(key, 0) for method, key in reqs if method == "PUT")}


def ledgers() -> tuple[list[dict], list[dict]]:
    from flows.ledger import read_ledger
    from storage import settings

    return read_ledger(), read_ledger(settings.calls_ledger_path())


def timed(what: str, fn, own: dict[str, float] | None = None):
    """The command's wall-clock; with ``own``, also its sweep's own time (``sweep_seconds`` of its
    ``--json`` summary: the plan, the cells and the report, without the command's start-up: its
    imports, the service checks, the sweep flow's start) as ``own[what]``."""
    t0 = time.perf_counter()
    out = fn()
    seconds = time.perf_counter() - t0
    if out.returncode:
        raise SystemExit(f"{what} failed:\n{out.stderr[-3000:]}")
    if own is not None:
        own[what] = json.loads(out.stdout)["sweep_seconds"]
    print(f"  {what}: {seconds:.1f} s" + (f" (the sweep itself {own[what]:.1f} s)" if own else ""), file=sys.stderr)
    return seconds


def main() -> None:
    root = Path(tempfile.mkdtemp(prefix="ace-bench-multihost-"))
    rows: list[tuple[str, str]] = []
    own: dict[str, float] = {}  # each sweep's own time, apart from its command's start-up
    with cluster(root, ["host-a", "host-b", "host-c"], workers_on=["host-a", "host-b"]) as c:
        a, c_host = c["hosts"]["host-a"], c["hosts"]["host-c"]
        log = Path(c["s3"]["log"])

        # 1. one worker (B's paused), then two, each on a cold sweep of two cells
        one, two = sweep_file(root, "one_worker", [10, 11]), sweep_file(root, "two_workers", [12, 13])
        os.kill(c["workers"]["host-b"].pid, signal.SIGSTOP)
        mark, (executed0, _) = log_length(log), ledgers()
        t_one = timed("cold sweep, 1 worker", lambda: a.ace("run", str(one), "--dispatch", "deployment", "--json",
                                                            timeout=900))
        computed = ledgers()[0][len(executed0):]
        cold_reqs = requests(log, a.address, mark)
        os.kill(c["workers"]["host-b"].pid, signal.SIGCONT)
        calls0 = ledgers()[1]
        t_two = timed("cold sweep, 2 workers", lambda: a.ace("run", str(two), "--dispatch", "deployment", "--json",
                                                             timeout=900), own)
        two_calls = len(ledgers()[1]) - len(calls0)  # the step calls of that sweep: what a warm run looks up

        # 2. the same sweep warm on host C, from a fresh home: into the sweep's own experiment
        # (its runs are found and finished: nothing at all to do), then into a fresh one (the
        # logging steps log again there)
        from flows import execution, tasks

        logging_steps = {s.name for m in (tasks, execution) for s in vars(m).values()
                         if getattr(s, "logs_to_tracking", False)}
        mark, (executed0, _) = log_length(log), ledgers()
        t_warm = timed("warm sweep on host C", lambda: c_host.ace("run", str(two), "--json",
                                                                  ACE_HOME=str(root / "warm-home")), own)
        executed = ledgers()[0]
        warm_exec = [e["step"] for e in executed[len(executed0):] if e.get("host") == "host-c"]
        warm_calls = two_calls  # an up-to-date cell starts no flow run: the plan looks each call up
        warm_reqs = requests(log, c_host.address, mark)
        executed0 = executed
        t_fresh = timed("warm sweep on host C, fresh experiment", lambda: c_host.ace(
            "run", str(two), "--set", "mlflow.experiment=warm", "--json", ACE_HOME=str(root / "warm-home-2")))
        fresh_exec = [e["step"] for e in ledgers()[0][len(executed0):] if e.get("host") == "host-c"]
        fresh_compute = [s for s in fresh_exec if s not in logging_steps]

        # 2b. the same on a larger sweep, shaped like table1 (seven frameworks, two seeds: 14
        # cells), cold on both workers, then warm on host C from a fresh home
        big = sweep_file(root, "table1_shaped", [14, 15], TABLE1)
        t_big = timed("cold table1-shaped sweep, 2 workers", lambda: a.ace(
            "run", str(big), "--dispatch", "deployment", "--json", timeout=1800), own)
        t_big_warm = timed("that sweep warm on host C", lambda: c_host.ace(
            "run", str(big), "--json", ACE_HOME=str(root / "warm-home-big")), own)

        # 3. S3 traffic per step
        sizes = object_sizes(c["s3"])
        per_computed = traffic(cold_reqs, sizes)
        per_cached = traffic(warm_reqs, sizes)

        # 4. one cold run on S3 against one in ACE_HOME (host C; fresh homes; a seed nothing ran)
        t_s3 = timed("cold `ace run toy` on S3", lambda: c_host.ace("run", "toy", "--set", "seed=20", "--json",
                                                                   ACE_HOME=str(root / "s3-home")))
        t_local = timed("cold `ace run toy` in ACE_HOME", lambda: c_host.ace(
            "run", "toy", "--set", "seed=20", "--set", "mlflow.experiment=local-store", "--json",
            ACE_HOME=str(root / "local-home"), ACE_STORAGE_URL="", ACE_LOCK_URL=""))

    n = max(1, len(computed))
    rows += [
        ("cold sweep, 2 cells, 1 worker (wall-clock)", f"{t_one:.1f} s"),
        ("cold sweep, 2 cells, 2 workers (wall-clock)", f"{t_two:.1f} s ({t_two / t_one:.2f} of 1 worker)"),
        ("the 2-worker sweep warm on host C, fresh home (wall-clock, services already up)",
         f"{t_warm:.1f} s = {100 * t_warm / t_two:.0f} % of its cold run; {len(warm_exec)} steps executed"),
        ("the same, the sweep's own time (plan, cells, report; without the command's start-up)",
         f"{own['warm sweep on host C']:.2f} s = {100 * own['warm sweep on host C'] / t_two:.1f} % of the cold "
         f"command ({own['cold sweep, 2 workers']:.1f} s its sweep's own time); the start-up "
         f"{t_warm - own['warm sweep on host C']:.1f} s"),
        ("a table1-shaped sweep (7 frameworks x 2 seeds, 14 cells), cold on 2 workers",
         f"{t_big:.1f} s (the sweep itself {own['cold table1-shaped sweep, 2 workers']:.1f} s)"),
        ("that sweep warm on host C, fresh home",
         f"{t_big_warm:.1f} s = {100 * t_big_warm / t_big:.0f} % of its cold run; the sweep's own time "
         f"{own['that sweep warm on host C']:.2f} s = {100 * own['that sweep warm on host C'] / t_big:.1f} %"),
        ("the same into a fresh MLflow experiment",
         f"{t_fresh:.1f} s = {100 * t_fresh / t_two:.0f} % of the cold run; {len(fresh_compute)} steps computed, "
         f"{len(fresh_exec) - len(fresh_compute)} logging steps logged into the new experiment"),
        ("S3 per computed step (1-worker run)",
         f"{per_computed['requests'] / n:.1f} requests ({per_computed['GET'] / n:.1f} GET, "
         f"{per_computed['PUT'] / n:.1f} PUT, {per_computed['HEAD'] / n:.1f} HEAD), "
         f"{per_computed['bytes_get'] / n / 1024:.0f} KiB read, {per_computed['bytes_put'] / n / 1024:.0f} KiB written"
         f" ({n} steps)"),
        ("S3 per cached step call (warm run, its plan's look-ups)",
         f"{per_cached['requests'] / max(1, warm_calls):.1f} requests ({per_cached['GET'] / max(1, warm_calls):.1f} "
         f"GET, {per_cached['HEAD'] / max(1, warm_calls):.1f} HEAD), "
         f"{per_cached['bytes_get'] / max(1, warm_calls) / 1024:.0f} KiB read ({warm_calls} calls)"),
        ("cold `ace run toy`, step state on S3", f"{t_s3:.1f} s"),
        ("cold `ace run toy`, step state in ACE_HOME", f"{t_local:.1f} s (S3 / local = {t_s3 / t_local:.2f})"),
    ]
    print("| measurement | value |\n|---|---|")
    for what, value in rows:
        print(f"| {what} | {value} |")
    print(json.dumps({"t_one": t_one, "t_two": t_two, "t_warm": t_warm, "own": own, "t_big": t_big,
                      "t_big_warm": t_big_warm, "warm_executed": warm_exec,
                      "t_fresh": t_fresh, "fresh_computed": fresh_compute,
                      "per_computed": per_computed, "per_cached": per_cached, "computed_steps": n,
                      "warm_calls": warm_calls, "t_s3": t_s3, "t_local": t_local}))


if __name__ == "__main__":
    main()
