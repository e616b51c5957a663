"""MLflow helpers: an explicit tracking URI, idempotent runs, logging by explicit run id.

- The tracking URI is always explicit (``settings.tracking_uri()``); MLflow's own default
  depends on the current directory.
- Runs are found by a deterministic key tag (``ace.key``) before one is created, so a
  re-run of the same config or sweep reuses its runs instead of duplicating them. The
  find-then-create holds a file lock on the key, so two threads or processes sharing an
  ``ACE_HOME`` get the same run.
- Everything logs through ``MlflowClient`` with an explicit run id: the fluent active run
  is thread-local and would create orphan runs from Prefect's worker threads.
- Metrics go in ``log_batch`` calls from inside the cached step that produced them, so a
  cache hit logs nothing. Every point carries a deterministic step and, as its timestamp,
  the run's start time: MLflow's SQL stores keep one row per (key, timestamp, step, value)
  and skip an identical one, so a logging step that is killed half-way and re-executed, or
  re-executed after its inputs were recomputed to the same values, adds no duplicate point.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import hashlib
import json
import os
import socket
import threading
import time
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from storage import settings

KEY_TAG = "ace.key"
HOST = socket.gethostname()
PROCESS_TAG = "ace.process"  # host:pid of the process that last set the run RUNNING (ops/session.py)
_open_runs: set[str] = set()  # runs this process set RUNNING and has not finished
_guard = threading.Lock()  # guards the three below: a stop must see every run that is RUNNING
# starts in flight: get_or_create_run calls (a run may be RUNNING but not yet in _open_runs) and
# cells past their gate whose flow body has not begun (starting_cell)
_starting = 0
_closed = False  # set by close_runs: no run is set RUNNING any more
_cell_start: contextvars.ContextVar[list[bool] | None] = contextvars.ContextVar("ace_cell_start", default=None)


class Stopping(RuntimeError):
    """The process is stopping (a signal arrived): no new run is started."""


def client():
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=settings.tracking_uri())


def ensure_store() -> None:
    """Touch the tracking store once under a lock: an embedded SQLite store creates its tables on
    first use, and two processes doing that at once make one of them fail."""
    from flows.ledger import key_lock

    with key_lock("mlflow-store"):
        client().search_experiments(max_results=1)


def stopping() -> bool:
    """True once :func:`close_runs` began: the process is stopping and starts nothing new."""
    with _guard:
        return _closed


def refuse_if_stopping(what: str) -> None:
    """Raise :class:`Stopping` instead of starting ``what`` (a cell, a step) once the process
    is stopping: the signal handler ends the Prefect runs it finds, and one created after
    its last look would stay Pending or Running on the server."""
    if stopping():
        raise Stopping(f"stopping: {what} is not started")


def _begin_start(refused: str) -> None:
    """Count a start in flight (:func:`close_runs` waits for it), or raise once stopping."""
    global _starting
    with _guard:
        if _closed:
            raise Stopping(f"stopping: {refused}")
        _starting += 1


def _end_start() -> None:
    global _starting
    with _guard:
        _starting -= 1


@contextlib.contextmanager
def starting_cell(what: str) -> Iterator[None]:
    """Refuse ``what`` (a cell run in this process) once stopping; else count it as starting until
    its flow's body calls :func:`cell_started` (or the block ends). Prefect creates the cell's runs
    in between, and :func:`close_runs` waits for them: the signal handler then looks at this
    process's Prefect runs after they exist (a cell's task run created after its look stayed Pending)."""
    _begin_start(f"{what} is not started")
    token = _cell_start.set([True])  # this cell's flag (its own thread's): the start ends once
    try:
        yield
    finally:
        cell_started()
        _cell_start.reset(token)


def cell_started() -> None:
    """First thing in a cell's flow body: its Prefect runs exist now (:func:`starting_cell`)."""
    if pending := _cell_start.get():
        pending.clear()
        _end_start()


def open_runs() -> list[str]:
    """The runs this process set RUNNING and has not finished."""
    return sorted(_open_runs)


@contextlib.contextmanager
def _starting_run():
    _begin_start("no new MLflow run is started")
    try:
        yield
    finally:
        _end_start()


def close_runs(status: str = "KILLED", wait: float = 3.0) -> list[str]:
    """Stop starting runs and cells, wait (up to ``wait`` s) for the starts in flight (MLflow
    runs, and cells whose Prefect runs are being created), then end every run this process has
    RUNNING with ``status``. Returns the runs it ended.

    Without the wait a run set RUNNING by another thread a moment after the stop began would
    stay RUNNING (the signal handler in ops/session.py ends the process right after).
    """
    global _closed
    with _guard:
        _closed = True
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline:
        with _guard:
            if _starting == 0:
                break
        time.sleep(0.02)
    ended = []
    for run_id in open_runs():
        for attempt in range(3):  # a busy SQLite store may refuse once
            try:
                finish_run(run_id, status)
                ended.append(run_id)
                break
            except Exception:  # noqa: BLE001 - best effort; the next start tidies up what is left
                time.sleep(0.2 * (attempt + 1))
    return ended


def run_key(kind: str, payload: Any) -> str:
    """A deterministic key for a run, from what identifies it (e.g. the resolved config)."""
    text = json.dumps({"kind": kind, "payload": payload}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def experiment_id(name: str) -> str:
    """Get or create an experiment; embedded stores keep artifacts under ``$ACE_HOME``."""
    c = client()
    exp = c.get_experiment_by_name(name)
    if exp is not None:
        if exp.lifecycle_stage == "deleted":
            c.restore_experiment(exp.experiment_id)
        return exp.experiment_id
    location = None
    if not settings.tracking_uri().startswith(("http://", "https://", "databricks")):
        location = (settings.mlflow_artifacts_dir() / name).as_uri()
    from mlflow.exceptions import MlflowException

    try:
        return c.create_experiment(name, artifact_location=location)
    except MlflowException:  # another process (another host) created it between the lookup and here
        exp = c.get_experiment_by_name(name)
        if exp is None:
            raise
        return exp.experiment_id


def find_run(exp_id: str, key: str) -> str | None:
    runs = client().search_runs(
        [exp_id], filter_string=f"tags.`{KEY_TAG}` = '{key}'", max_results=1, order_by=["attributes.start_time ASC"]
    )
    return runs[0].info.run_id if runs else None


def get_or_create_run(
    exp_id: str,
    key: str,
    run_name: str,
    *,
    tags: Mapping[str, str] | None = None,
    params: Mapping[str, Any] | None = None,
    parent_run_id: str | None = None,
) -> tuple[str, bool]:
    """Return ``(run_id, created)`` for the run tagged with ``key``, creating it if needed.

    Params are logged only when the run is created (MLflow params are immutable). A
    reused run is set back to RUNNING until :func:`finish_run`.
    """
    from flows.ledger import key_lock

    c = client()
    process = f"{HOST}:{os.getpid()}"
    with _starting_run(), key_lock(f"mlflow-run-{key}"):
        if (run_id := find_run(exp_id, key)) is not None:
            c.update_run(run_id, status="RUNNING")
            c.set_tag(run_id, PROCESS_TAG, process)
            _open_runs.add(run_id)
            return run_id, False
        all_tags = {KEY_TAG: key, PROCESS_TAG: process, **(tags or {})}
        if parent_run_id:
            all_tags["mlflow.parentRunId"] = parent_run_id
        run = c.create_run(exp_id, run_name=run_name, tags=all_tags)
        _open_runs.add(run.info.run_id)
        if params:
            log_params(run.info.run_id, params)
        return run.info.run_id, True


def log_params(run_id: str, params: Mapping[str, Any]) -> None:
    from mlflow.entities import Param

    items = [Param(k, str(v)[:6000]) for k, v in params.items()]
    for i in range(0, len(items), 100):  # MLflow caps a batch at 100 params
        client().log_batch(run_id, params=items[i : i + 100])


@functools.lru_cache(maxsize=4096)
def run_timestamp(run_id: str) -> int:
    """The timestamp every metric point of a run carries: its start time (see the module docstring)."""
    return client().get_run(run_id).info.start_time


def log_metrics(run_id: str, metrics: Mapping[str, float], step: int = 0) -> None:
    """Log metrics at ``step``; idempotent (module docstring)."""
    log_metric_history(run_id, [(step, metrics)])


def log_metric_history(run_id: str, points: Iterable[tuple[int, Mapping[str, float]]]) -> None:
    """Log ``(step, metrics)`` points (e.g. one per epoch) in batches of one call per 1000 values,
    not one call per step; idempotent (module docstring)."""
    from mlflow.entities import Metric

    stamp = run_timestamp(run_id)
    items = [Metric(k, float(v), stamp, step) for step, metrics in points for k, v in metrics.items()]
    for i in range(0, len(items), 1000):
        client().log_batch(run_id, metrics=items[i : i + 1000])


def log_artifact_as(run_id: str, source: Path, name: str, artifact_path: str | None = None) -> None:
    """Log ``source`` under the file name ``name`` (store objects are named by hash)."""
    log_bytes(run_id, source.read_bytes(), name, artifact_path)


def log_bytes(run_id: str, data: bytes, name: str, artifact_path: str | None = None) -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        dest = Path(tmp) / name
        dest.write_bytes(data)
        client().log_artifact(run_id, str(dest), artifact_path)


def set_tags(run_id: str, tags: Mapping[str, str]) -> None:
    c = client()
    for k, v in tags.items():
        c.set_tag(run_id, k, v)


def finish_run(run_id: str, status: str) -> None:
    """End a run: ``FINISHED``, ``FAILED`` or ``KILLED``. Once the process is stopping, a run
    that fails was stopped (its next step refused to start): it ends ``KILLED``, and one that
    :func:`close_runs` ended already is left as it is."""
    with _guard:
        if _closed and run_id not in _open_runs:
            return
        if _closed and status == "FAILED":
            status = "KILLED"
    client().set_terminated(run_id, status)
    _open_runs.discard(run_id)


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"sim": {"image_size": 64}}`` -> ``{"sim.image_size": 64}``."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{name}."))
        else:
            out[name] = v
    return out


@functools.cache
def code_version_tags() -> dict[str, str]:
    """The code that runs: git commit of the checkout and whether the tree had changes."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip() != ""
    except (OSError, subprocess.SubprocessError):
        return {"ace.git_commit": "unknown", "ace.git_dirty": "unknown"}
    return {"ace.git_commit": commit, "ace.git_dirty": str(dirty).lower()}


@functools.lru_cache(maxsize=1)
def computed_by() -> dict[str, str]:
    """Which host, CPU and versions computed a step (kept in its cache record, flows/caching.py):
    fp32 results differ between CPUs, and a shared store serves every host's results to all."""
    import platform
    import sys

    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                    if line.startswith("model name")), cpu)
    versions = package_versions()
    out = {"host": HOST, "cpu": cpu, "python": platform.python_version(), "torch": versions["torch"],
           "numpy": versions["numpy"], "ace-lsr": versions["ace-lsr"],
           "source": str(Path(__file__).resolve().parents[1])}  # the checkout (or install) the code came from
    if (torch := sys.modules.get("torch")) is not None:  # the instruction set torch's kernels use
        with contextlib.suppress(Exception):
            out["torch_cpu_capability"] = str(torch.backends.cpu.get_cpu_capability())
    return out


def package_versions() -> dict[str, str]:
    """Installed versions of the packages the results depend on."""
    from importlib import metadata

    out = {}
    for name in ("ace-lsr", "torch", "numpy", "scipy", "scikit-learn", "networkx", "pymunk", "prefect", "mlflow",
                 "pandas", "pydantic"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
