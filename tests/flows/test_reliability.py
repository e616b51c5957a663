"""Reliability of a tiny parallel sweep, end to end: the same numbers every time, exactly-once
logging, crash-safe resume, clean stops, and two processes sharing one home.

Every comparison is of every final metric and every metric history of every run (by run
name), not of one score; timings (``*seconds*``) and the sweep's own counters are left out.
"""

import os
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from ace_tasks.compute import load_checkpoint, save_atomic

pytestmark = pytest.mark.flow

REPO = Path(__file__).resolve().parents[2]
HARNESS = Path(__file__).with_name("kill_harness.py")


def sweep_file(tmp_path: Path) -> Path:
    path = tmp_path / "rel.yaml"
    # fp32: on the smoke profile only fp32's plans happen to score above zero (bf16's are all 0.0,
    # measured), and comparing zeros proves nothing; bf16 under concurrency is tested in test_vae.
    path.write_text("sweep:\n  name: rel\n  profile: smoke\n  frameworks: [eps-lsr, ace-lsr]\n  ratios: [0.5]\n"
                    "  seeds: [0, 1]\n  max_concurrency: 2\n  overrides: [compute.precision=fp32]\n")
    return path


def start(path: Path, home: Path, api: str, point: str = "none", n: int = 0) -> subprocess.Popen:
    env = {**os.environ, "ACE_HOME": str(home), "PREFECT_API_URL": api, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, str(HARNESS), point, str(n), "run", str(path)], env=env, cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def finish(proc: subprocess.Popen, timeout: float = 600) -> tuple[int, str]:
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def snapshot(home: Path) -> dict:
    """{run name: {"status", "metrics": {key: [(step, value), ...]}}} of every run in a home."""
    from mlflow.tracking import MlflowClient

    c = MlflowClient(tracking_uri=f"sqlite:///{home / 'mlflow.db'}")
    exps = [e.experiment_id for e in c.search_experiments()]
    out = {}
    for run in c.search_runs(exps, max_results=1000):
        name = run.info.run_name
        assert name not in out, f"two runs named {name}"
        metrics = {}
        for key in run.data.metrics:
            if "seconds" in key or key.startswith("sweep/"):
                continue
            metrics[key] = sorted((m.step, m.value) for m in c.get_metric_history(run.info.run_id, key))
        out[name] = {"status": run.info.status, "metrics": metrics}
    return out


def duplicates(snap: dict) -> list[str]:
    return [f"{name}:{key}" for name, run in snap.items() for key, hist in run["metrics"].items()
            if len({s for s, _ in hist}) != len(hist)]


def differences(a: dict, b: dict) -> list[str]:
    diffs = [f"runs: {sorted(a)} vs {sorted(b)}"] if sorted(a) != sorted(b) else []
    for name in sorted(set(a) & set(b)):
        ma, mb = a[name]["metrics"], b[name]["metrics"]
        diffs += [f"{name}: metric keys differ: {sorted(set(ma) ^ set(mb))}"] if set(ma) != set(mb) else []
        diffs += [f"{name}:{k}: {ma[k][:3]} vs {mb[k][:3]}" for k in sorted(set(ma) & set(mb)) if ma[k] != mb[k]]
    return diffs


def ran_twice(home: Path) -> list[str]:
    """The steps of a home's ledger that executed more than once with the same key."""
    import json

    seen = Counter((e["step"], e["key"]) for e in map(json.loads, (home / "ledger.jsonl").read_text().splitlines()))
    return [f"{step}:{key[:8]}" for (step, key), n in seen.items() if n > 1]


def live_prefect_runs(home: Path, live_only: bool = True) -> list:
    """Prefect flow and task runs of that home still RUNNING or PENDING (on the test server);
    ``live_only=False``: all of them, in any state."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (
        FlowRunFilter,
        FlowRunFilterState,
        FlowRunFilterStateType,
        FlowRunFilterTags,
        TaskRunFilter,
        TaskRunFilterState,
        TaskRunFilterStateType,
    )
    from prefect.client.schemas.objects import StateType

    from ops import session

    os.environ["ACE_HOME"], before = str(home), os.environ["ACE_HOME"]
    try:
        tag = session.home_tag()
    finally:
        os.environ["ACE_HOME"] = before
    live = [StateType.RUNNING, StateType.PENDING] if live_only else list(StateType)
    with get_client(sync_client=True) as client:
        of_home = FlowRunFilter(tags=FlowRunFilterTags(all_=[tag]))
        flows = client.read_flow_runs(flow_run_filter=FlowRunFilter(
            tags=FlowRunFilterTags(all_=[tag]), state=FlowRunFilterState(type=FlowRunFilterStateType(any_=live))))
        tasks = client.read_task_runs(flow_run_filter=of_home, task_run_filter=TaskRunFilter(
            state=TaskRunFilterState(type=TaskRunFilterStateType(any_=live))), limit=200)
    return [*flows, *tasks]


def wait_for_ledger(home: Path, proc: subprocess.Popen, lines: int, timeout: float = 300) -> None:
    ledger = home / "ledger.jsonl"
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if ledger.exists() and len(ledger.read_text().splitlines()) >= lines:
            return
        time.sleep(0.1)
    raise AssertionError(f"the sweep ended or stalled before {lines} executed steps")


def test_parallel_sweeps_agree_exactly_and_survive_kills_signals_and_a_second_process(prefect_api, tmp_path):
    path = sweep_file(tmp_path)
    ref, twin, shared = tmp_path / "ref", tmp_path / "twin", tmp_path / "shared"

    # Three at once: two fresh homes (determinism), and a second process on one of them.
    procs = [start(path, ref, prefect_api), start(path, twin, prefect_api)]
    time.sleep(1.0)
    procs.append(start(path, twin, prefect_api))
    for p in procs:
        rc, err = finish(p)
        assert rc == 0, err[-3000:]
    a, b = snapshot(ref), snapshot(twin)
    assert len(a) == 5 and all(r["status"] == "FINISHED" for r in a.values())  # parent + 4 cells
    cells = [r["metrics"] for name, r in a.items() if name != "sweep__rel"]
    assert any(m["eval/pct_trans"][0][1] > 0 for m in cells)  # not a comparison of zeros
    assert all(m["mm/train_loss"][0][1] > 0 and m["eval/lsr_n_nodes"][0][1] > 0 for m in cells)
    assert differences(a, b) == []  # two processes on one home: one run per cell, the same numbers
    assert duplicates(a) == [] and duplicates(b) == []
    assert ran_twice(twin) == []  # and each step executed once between them

    # Torture: SIGINT, then SIGKILLs inside a logging step, a checkpoint write, right after a
    # commit and at a random moment; then resume and compare with the uninterrupted run.
    proc = start(path, shared, prefect_api)
    wait_for_ledger(shared, proc, 1)
    sent = time.time()
    os.killpg(proc.pid, signal.SIGINT)
    rc, err = finish(proc, timeout=30)
    stopped = time.time() - sent
    assert rc == 128 + signal.SIGINT and stopped < 10, (rc, stopped, err[-2000:])
    assert "the same command resumes" in err
    after_sigint = snapshot(shared)
    assert {r["status"] for r in after_sigint.values()} <= {"KILLED", "FINISHED"}
    assert after_sigint["sweep__rel"]["status"] == "KILLED"
    assert live_prefect_runs(shared) == []  # its Prefect runs were cancelled, not left running

    # SIGTERM (a scheduler's stop) while cells run: Prefect's flow engine raises it in the sweep as
    # an exception; the process still ends at once, not after its running cells (154 s measured).
    proc = start(path, shared, prefect_api)
    wait_for_ledger(shared, proc, len((shared / "ledger.jsonl").read_text().splitlines()) + 1)
    sent = time.time()
    os.killpg(proc.pid, signal.SIGTERM)
    rc, err = finish(proc, timeout=300)
    stopped = time.time() - sent
    assert rc == 128 + signal.SIGTERM and stopped < 10, (rc, stopped, err[-2000:])
    after_sigterm = snapshot(shared)
    assert {r["status"] for r in after_sigterm.values()} <= {"KILLED", "FINISHED"}
    assert after_sigterm["sweep__rel"]["status"] == "KILLED"
    assert live_prefect_runs(shared) == []

    rng = random.Random(13)
    for point, n in (("checkpoint", 2), ("commit", 4), ("log", 3), ("time", rng.randint(1, 3))):
        proc = start(path, shared, prefect_api, point if point != "time" else "none", n)
        if point == "time":
            done = len((shared / "ledger.jsonl").read_text().splitlines())
            wait_for_ledger(shared, proc, done + n)
            os.killpg(proc.pid, signal.SIGKILL)
        rc, err = finish(proc)
        assert rc == -signal.SIGKILL, f"{point}:{n} did not kill the run (rc {rc}): {err[-2000:]}"
    rc, err = finish(start(path, shared, prefect_api))
    assert rc == 0, err[-3000:]
    c = snapshot(shared)
    assert all(r["status"] == "FINISHED" for r in c.values())
    assert differences(a, c) == []  # every value and history equals the uninterrupted run's
    assert duplicates(c) == []
    assert ran_twice(shared) == []  # no step that finished before a kill executed again
    assert live_prefect_runs(shared) == []  # the killed attempts' runs were marked crashed on resume
    every = live_prefect_runs(shared, live_only=False)
    assert {type(r).__name__ for r in every} == {"FlowRun", "TaskRun"}  # tagged: the check above saw them
    assert any(r.state.type.value == "CRASHED" for r in every)


def test_a_damaged_checkpoint_is_discarded_with_a_warning(tmp_path, caplog):
    path = tmp_path / "ck.pt"
    save_atomic({"a": 1, "b": 2}, path)
    assert load_checkpoint(path, ("a", "b")) == {"a": 1, "b": 2}
    assert load_checkpoint(path, ("a", "c")) is None and not path.exists()  # another version's: discarded
    path.write_bytes(b"")  # what a kill in a non-atomic write left behind
    assert load_checkpoint(path, ("a",)) is None and not path.exists()
    assert str(path) in caplog.text
    assert load_checkpoint(tmp_path / "none.pt", ("a",)) is None
