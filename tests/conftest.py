"""Shared fixtures: an isolated ACE_HOME per test and one real Prefect API server per session
(under pytest-xdist, per worker: `make test` runs two).

The server is a real ``prefect server start`` on a free loopback port (much faster here
than ``prefect_test_harness``), started only when a test asks for ``prefect_api``, and
stopped at the end of the session. ``PREFECT_API_URL`` set by the caller is used instead.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Before anything imports flows (which sets Prefect defaults from ACE_HOME).
os.environ["ACE_HOME"] = tempfile.mkdtemp(prefix="ace-test-home-")
os.environ.setdefault("PREFECT_LOGGING_TO_API_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
os.environ.pop("MLFLOW_TRACKING_URI", None)
os.environ.pop("ACE_STORAGE_URL", None)  # step state in each test's own ACE_HOME unless a test shares a bucket
os.environ.pop("PREFECT_RESULTS_LOCAL_STORAGE_PATH", None)
import ops  # noqa: E402, F401 - ast.parse one thread at a time, for sweeps run in this process too (flows/threadsafe_ast.py)

if workers := int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0")):  # before torch starts its thread pool
    # xdist workers share the cores: each (and the processes it starts) gets its share of torch's
    # threads, not all of them (oversubscribed OpenMP threads spin and slow everything down).
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // workers)))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pytest_collection_modifyitems(items) -> None:
    """A test that needs the Prefect server is ``slow``: the server's start (10-11 s of a worker,
    once per session) is most of the time ``make test-fast`` would spend on the few that do."""
    for item in items:
        if "prefect_api" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def prefect_api():
    """The URL of a running Prefect API; starts one for the session if none is configured."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    if url := os.environ.get("PREFECT_API_URL"):
        yield url
        return
    port = _free_port()
    url = f"http://127.0.0.1:{port}/api"
    # Kept between sessions (a warm database starts in seconds); one per xdist worker, each of
    # which starts a server of its own.
    home = REPO / ".pytest-prefect" / os.environ.get("PYTEST_XDIST_WORKER", "main")
    home.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_API_URL": "",
           "PREFECT_SERVER_LOG_RETRYABLE_ERRORS": "true"}  # a 503 a test sees is explained in server.log
    env.pop("PREFECT_API_URL")
    log = open(home / "server.log", "w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1", "--port", str(port)],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        from ops.processes import wait_healthy  # the servers' own health wait

        wait_healthy(f"{url}/health", "the test Prefect server", proc, home / "server.log", timeout=180)
        with temporary_settings({PREFECT_API_URL: url}):
            yield url
    finally:
        from ops.processes import stop_process

        stop_process(proc)
        log.close()


@pytest.fixture(scope="session")
def empty_mlflow_store(tmp_path_factory) -> Path:
    """An embedded MLflow store (SQLite) with its tables made and nothing in them, made once per
    session (per xdist worker). A new store's tables take MLflow's migrations (3.9 s of a process
    here, measured under load; a copy 0.16 s): the homes of flow tests start from a copy of this
    one instead (:func:`ace_home`)."""
    from mlflow.tracking import MlflowClient

    path = tmp_path_factory.mktemp("mlflow-store") / "mlflow.db"
    MlflowClient(tracking_uri=f"sqlite:///{path}").search_experiments(max_results=1)
    return path


@pytest.fixture
def ace_home(tmp_path, monkeypatch, request) -> Path:
    """A fresh ACE_HOME (artifact store, task results, MLflow DB) for one test.

    Not created, except for a ``flow`` test: its home holds a copy of :func:`empty_mlflow_store`
    (the store a first run would make, without its migrations), unless the test is marked
    ``fresh_mlflow_store`` (it checks that a run makes the store itself)."""
    home = tmp_path / "ace"
    monkeypatch.setenv("ACE_HOME", str(home))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("PREFECT_RESULTS_LOCAL_STORAGE_PATH", raising=False)
    if request.node.get_closest_marker("flow") and not request.node.get_closest_marker("fresh_mlflow_store"):
        home.mkdir(parents=True)
        shutil.copyfile(request.getfixturevalue("empty_mlflow_store"), home / "mlflow.db")
    return home


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config) -> None:
    """The session is over: exempt every object from the garbage collector, whose passes over
    torch's, Prefect's and MLflow's objects as the interpreter ends take seconds of each pytest
    process (each xdist worker and the controller); objects outside cycles are still released."""
    import gc

    gc.freeze()


@pytest.fixture(scope="session")
def s3_server(tmp_path_factory):
    """A real S3 HTTP server (moto's server mode) on a free loopback port, for the session (per
    xdist worker): ``{"endpoint": url, "log": path}``. Tests make buckets of their own."""
    port = _free_port()
    endpoint = f"http://127.0.0.1:{port}"
    log_path = tmp_path_factory.mktemp("moto") / "moto.log"
    log = open(log_path, "w")
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)], stdout=log,
                            stderr=subprocess.STDOUT)
    try:
        from ops.processes import wait_healthy

        wait_healthy(f"{endpoint}/moto-api/", "the test S3 server (moto)", proc, log_path, timeout=60)
        yield {"endpoint": endpoint, "log": log_path}
    finally:
        from ops.processes import stop_process

        stop_process(proc)
        log.close()


@pytest.fixture
def s3_storage(s3_server, monkeypatch, request) -> str:
    """A fresh bucket on :func:`s3_server`, made the storage of step state (``ACE_STORAGE_URL``) with
    the standard AWS variables pointing at it; returns the storage URL."""
    import re

    import boto3

    for name, value in (("AWS_ENDPOINT_URL", s3_server["endpoint"]), ("AWS_ACCESS_KEY_ID", "testing"),
                        ("AWS_SECRET_ACCESS_KEY", "testing"), ("AWS_DEFAULT_REGION", "us-east-1")):
        monkeypatch.setenv(name, value)
    bucket = re.sub(r"[^a-z0-9-]", "-", request.node.name.lower())[:40].strip("-") + f"-{os.getpid()}"
    boto3.client("s3", endpoint_url=s3_server["endpoint"]).create_bucket(Bucket=bucket)
    url = f"s3://{bucket}/ace"
    monkeypatch.setenv("ACE_STORAGE_URL", url)
    return url


@pytest.fixture(scope="session")
def postgres_server():
    """A throwaway PostgreSQL cluster (password authentication, loopback, a free port) for the
    session (per xdist worker): ``{"url": postgresql://postgres@127.0.0.1:PORT/postgres,
    "password": ..., "port": ...}``. On CI (``CI=true``) missing server programs fail the test."""
    import secrets

    from ops import postgres

    try:
        bindir = postgres.pg_bin()
    except postgres.PostgresError as err:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"CI=true: {err}")
        pytest.skip(str(err))
    as_root = os.geteuid() == 0
    run_as = ["runuser", "-u", "postgres", "--"] if as_root else []
    folder = Path(tempfile.mkdtemp(prefix="ace-test-pg-"))
    password, port = secrets.token_urlsafe(16), _free_port()
    pwfile = folder / "pwfile"
    pwfile.write_text(password + "\n")
    if as_root:
        shutil.chown(folder, "postgres", "postgres")
        shutil.chown(pwfile, "postgres", "postgres")
    data, log = folder / "data", folder / "postgres.log"
    out = subprocess.run([*run_as, str(bindir / "initdb"), "-D", str(data), "-U", "postgres", "--auth=scram-sha-256",
                          f"--pwfile={pwfile}"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    out = subprocess.run([*run_as, str(bindir / "pg_ctl"), "-D", str(data), "-l", str(log), "-o",
                          f"-p {port} -k {folder} -c listen_addresses=127.0.0.1", "-w", "-t", "60", "start"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr + (log.read_text() if log.exists() else "")
    try:
        yield {"url": f"postgresql://postgres@127.0.0.1:{port}/postgres", "password": password, "port": port}
    finally:
        subprocess.run([*run_as, str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop"],
                       capture_output=True)
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture
def lock_service(postgres_server, monkeypatch) -> str:
    """:func:`postgres_server` made the lock service (``ACE_LOCK_URL``, the password in ``PGPASSWORD``)."""
    monkeypatch.setenv("ACE_LOCK_URL", postgres_server["url"])
    monkeypatch.setenv("PGPASSWORD", postgres_server["password"])
    return postgres_server["url"]
