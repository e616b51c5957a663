"""Reliability of a tiny parallel sweep, end to end: the same numbers every time, exactly-once
logging, crash-safe resume, clean stops, and two processes sharing one home.

Every comparison is of every final metric and every metric history of every run (by run
name), not of one score; timings (``*seconds*``) and the sweep's own counters are left out.

Each ``ace`` command is a process of its own, forked from one of two launchers that imported
torch, Prefect, MLflow and the project once (``kill_harness.py --serve``; :class:`Launcher`):
ten commands no longer import them ten times, which was most of what a killed attempt cost.
"""

import contextlib
import json
import os
import random
import select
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
    # Closed-loop execution of 4 test pairs per cell, not all 20: the same steps and metrics, 16
    # trials instead of 80 (1-2 s of the sweep's ~20 s of CPU, measured). The toy profile, whose
    # plans do succeed, costs twice smoke's CPU here (38 s against 20 s for this sweep, measured);
    # cut to smoke's cost (2-3 MM epochs) its plans score ~0 as well.
    path.write_text("sweep:\n  name: rel\n  profile: smoke\n  frameworks: [eps-lsr, ace-lsr]\n  ratios: [0.5]\n"
                    "  seeds: [0, 1]\n  max_concurrency: 2\n"
                    "  overrides: [compute.precision=fp32, execution.n_pairs=4]\n")
    return path


class Command:
    """One started ``ace`` command: as much of ``Popen`` as the test uses (``pid``, ``poll``,
    ``communicate``, ``returncode``), its output in files and its exit status from its launcher."""

    def __init__(self, pid: int, files: dict[str, Path], launcher: subprocess.Popen):
        self.pid, self.files, self.launcher, self.returncode = pid, files, launcher, None

    def poll(self) -> int | None:
        if self.returncode is None and self.files["rc"].exists():
            self.returncode = int(self.files["rc"].read_text())
        return self.returncode

    def communicate(self, timeout: float) -> tuple[str, str]:
        deadline = time.time() + timeout
        while self.poll() is None:
            if time.time() > deadline:
                raise subprocess.TimeoutExpired(f"ace (pid {self.pid})", timeout)
            if self.launcher.poll() is not None and self.poll() is None:
                raise AssertionError(f"the launcher of pid {self.pid} ended first; logs in {self.files['rc'].parent}")
            time.sleep(0.02)
        return self.files["out"].read_text(), self.files["err"].read_text()


class Launcher:
    """Starts the test's ``ace`` commands (``kill_harness.py POINT N run SWEEP``) as forks of two
    warm ``kill_harness.py --serve`` processes, in turn: each command is a process of its own
    (own pid, session, environment, exit status) without importing torch, Prefect and MLflow
    again (7-12 s of CPU each, most of what a killed attempt cost). Consecutive commands come
    from different launchers, so two processes that must agree never share a hash seed."""

    def __init__(self, folder: Path, api: str, n: int = 2):
        folder.mkdir(parents=True)
        self.folder, self.api, self.started, self.commands = folder, api, 0, []
        env = {**os.environ, "ACE_HOME": str(folder / "home"), "PREFECT_API_URL": api, "PYTHONUNBUFFERED": "1"}
        self.logs = [open(folder / f"launcher{i}.log", "w") for i in range(n)]
        self.servers = [subprocess.Popen([sys.executable, str(HARNESS), "--serve"], env=env, cwd=REPO,
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log,
                                         start_new_session=True) for log in self.logs]

    def start(self, path: Path, home: Path, api: str, point: str = "none", n: int = 0) -> Command:
        assert api == self.api  # Prefect read its API URL when the launchers imported it
        i, self.started = self.started, self.started + 1
        files = {k: self.folder / f"{i}.{k}" for k in ("out", "err", "rc")}
        env = {**os.environ, "ACE_HOME": str(home), "PREFECT_API_URL": api, "PYTHONUNBUFFERED": "1"}
        server = self.servers[i % len(self.servers)]
        server.stdin.write(json.dumps({"argv": [point, str(n), "run", str(path)], "env": env, "cwd": str(REPO),
                                       **{k: str(v) for k, v in files.items()}}).encode() + b"\n")
        server.stdin.flush()
        ready = select.select([server.stdout], [], [], 300)[0]  # the first answer waits for the imports
        pid = server.stdout.readline() if ready else b""
        if not pid:
            log = (self.folder / f"launcher{i % len(self.servers)}.log").read_text()
            raise AssertionError(f"launcher {i % len(self.servers)} ended or hung: {log[-3000:]}")
        self.commands.append(Command(int(pid), files, server))
        return self.commands[-1]

    def close(self) -> None:
        """Kill what still runs (a failed test's commands), then end the launchers."""
        for c in self.commands:
            if c.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.pid, signal.SIGKILL)
        for s in self.servers:
            s.stdin.close()
        for s in self.servers:
            try:
                s.wait(timeout=30)
            except subprocess.TimeoutExpired:
                s.kill()
        for log in self.logs:
            log.close()


@pytest.fixture
def launcher(prefect_api, tmp_path):
    launcher = Launcher(tmp_path / "launchers", prefect_api)
    try:
        yield launcher
    finally:
        launcher.close()


def finish(proc: Command, timeout: float = 600) -> tuple[int, str]:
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


def wait_for_ledger(home: Path, proc: Command, lines: int, timeout: float = 300) -> None:
    ledger = home / "ledger.jsonl"
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        if ledger.exists() and len(ledger.read_text().splitlines()) >= lines:
            return
        time.sleep(0.1)
    raise AssertionError(f"the sweep ended or stalled before {lines} executed steps")


@pytest.mark.slow
def test_parallel_sweeps_agree_exactly_and_survive_kills_signals_and_a_second_process(prefect_api, tmp_path,
                                                                                     launcher):
    path = sweep_file(tmp_path)
    ref, twin, shared = tmp_path / "ref", tmp_path / "twin", tmp_path / "shared"

    # Three at once: two fresh homes (determinism), and a second process on one of them, started
    # while the first creates the home's stores and experiment (flows/tracking.py's experiment_id
    # once failed here with "Experiment already exists" when both looked it up before either made it).
    procs = [launcher.start(path, ref, prefect_api), launcher.start(path, twin, prefect_api)]
    time.sleep(1.0)
    procs.append(launcher.start(path, twin, prefect_api))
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
    proc = launcher.start(path, shared, prefect_api)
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
    proc = launcher.start(path, shared, prefect_api)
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
        proc = launcher.start(path, shared, prefect_api, point if point != "time" else "none", n)
        if point == "time":
            done = len((shared / "ledger.jsonl").read_text().splitlines())
            wait_for_ledger(shared, proc, done + n)
            os.killpg(proc.pid, signal.SIGKILL)
        rc, err = finish(proc)
        assert rc == -signal.SIGKILL, f"{point}:{n} did not kill the run (rc {rc}): {err[-2000:]}"
    rc, err = finish(launcher.start(path, shared, prefect_api))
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
