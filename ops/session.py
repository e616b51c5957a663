"""What one ``ace`` command sets up before any work and tears down after it.

In this order, each step only after the inputs before it were validated (nothing is
created for a command that fails on its input):

1. :func:`check_home`: ``ACE_HOME`` is (or can be made) a writable folder, else a one-line
   error naming the path.
2. :func:`check_servers`: a configured MLflow server or Prefect API answers within a few
   seconds, else a one-line error naming the URL (and later calls retry only briefly).
3. :func:`home_lock`: with the embedded services (no Prefect API configured), one process
   at a time works in an ``ACE_HOME``; a second one refuses at once and says which
   process holds it. Against servers, several processes share a home safely (per-key
   locks in ``flows/ledger.py``, runs got or created under a lock in ``flows/tracking.py``).
4. :func:`embedded_prefect`: the Prefect API server for this process alone, started in its
   own session (Ctrl-C in the terminal reaches this process, which stops it) and with a
   parent-death signal (a ``kill -9`` of this process takes it down too).
5. :func:`crash_stale_runs`: Prefect flow and task runs and MLflow runs left RUNNING by an
   earlier process of this home that no longer exists are marked crashed / killed; again when
   the command ends (a killed process's last task runs may reach Prefect's server after the first look).
6. :func:`stop_on_signals`: SIGINT and SIGTERM mark this process's runs killed and end it
   within seconds. Every file the project writes is committed atomically (temporary file,
   fsync, rename), so ending at any instant leaves a state the same command resumes from.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import hashlib
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from flows import tracking
from flows.tracking import HOST
from ops.prefect_runs import end_prefect_runs
from ops.processes import NotHealthy, health_problem, is_healthy, stop_process, wait_healthy
from ops.ui import adopt_persistent_prefect
from storage import settings

log = logging.getLogger(__name__)
SERVER_STARTUP_TIMEOUT_S = 180  # a fresh Prefect database takes about 30 s to create here


class SessionError(RuntimeError):
    """A problem with the environment (home, servers, another process): one line for the user."""


# --- 1. ACE_HOME ---------------------------------------------------------------------


def check_home() -> Path:
    """Create ``ACE_HOME`` if needed and prove it writable; a :class:`SessionError` otherwise."""
    home = settings.ace_home()
    if home.exists() and not home.is_dir():
        raise SessionError(f"ACE_HOME={home} is a file, not a folder; point ACE_HOME at a folder")
    try:
        home.mkdir(parents=True, exist_ok=True)
        probe = home / f".write-test-{os.getpid()}"
        probe.write_text("ok")
        probe.unlink()
    except OSError as err:
        raise SessionError(f"ACE_HOME={home} is not a writable folder ({err.strerror or err}); "
                           "point ACE_HOME at one you can write") from None
    return home


# --- 2. servers --------------------------------------------------------------------------


def check_servers(timeout: float = 4.0) -> None:
    """A configured MLflow server and Prefect API must answer now (two tries each) and accept
    this process's credentials, and a shared store of step state (``ACE_STORAGE_URL``) and a
    shared lock service (``ACE_LOCK_URL``) must let this process in."""
    # (what, the variable naming it, its URL, its health URL, a URL that needs the credentials, them, their variable)
    checks: list[tuple[str, str, str, str, str | None, str | None, str]] = []
    uri = settings.tracking_uri()
    if uri.startswith(("http://", "https://")):
        user, password = os.environ.get("MLFLOW_TRACKING_USERNAME"), os.environ.get("MLFLOW_TRACKING_PASSWORD", "")
        token = os.environ.get("MLFLOW_TRACKING_TOKEN")
        auth = f"Bearer {token}" if token else (f"{user}:{password}" if user else None)
        checks.append(("MLflow server", "MLFLOW_TRACKING_URI", uri, uri.rstrip("/") + "/health",
                       uri.rstrip("/") + "/api/2.0/mlflow/experiments/search?max_results=1", auth,
                       "MLFLOW_TRACKING_TOKEN" if token else "MLFLOW_TRACKING_USERNAME/PASSWORD"))
    if api := os.environ.get("PREFECT_API_URL"):
        # a self-hosted server's basic auth is checked here; Prefect Cloud's API keys by Prefect itself
        guarded = None if os.environ.get("PREFECT_API_KEY") else api.rstrip("/") + "/admin/version"
        checks.append(("Prefect API", "PREFECT_API_URL", api, api.rstrip("/") + "/health", guarded,
                       os.environ.get("PREFECT_API_AUTH_STRING"), "PREFECT_API_AUTH_STRING"))
    for what, var, url, health, guarded, auth, auth_var in checks:
        problem = health_problem(health, timeout)
        if problem is not None:
            time.sleep(0.5)
            problem = health_problem(health, timeout)
        if problem is not None:
            raise SessionError(f"the {what} at {url} ({var}) does not answer: {problem}; start it, or unset "
                               f"{var} to use the embedded one")
        if guarded is not None and (problem := health_problem(guarded, timeout, auth)) is not None:
            raise SessionError(f"the {what} at {url} ({var}) answers, but {problem}; set {auth_var} to "
                               "the credentials it expects (`ace stack env` prints them for the native stack)")
    if settings.storage_url():  # the shared store of step state: reachable, with these credentials
        from storage import StorageError

        records = settings.backend("records")
        try:
            records.check()
            conditional = records.honours_conditional_create()
        except StorageError as err:
            raise SessionError(f"{err} (ACE_STORAGE_URL; unset it to keep step state in ACE_HOME)") from err
        if not conditional and not settings.lock_url():
            raise SessionError(f"the S3 storage {records.url} ignores conditional puts (If-None-Match), so two hosts "
                               "could both commit one step; set ACE_LOCK_URL (the shared locks run one key's step on "
                               "one host at a time), or use a store that honours them (docs/stack.md)")
    if lock_url := settings.lock_url():  # the lock service every host shares
        from storage import StorageError, locks

        try:
            locks.check(lock_url)
        except StorageError as err:
            raise SessionError(f"{err}; unset ACE_LOCK_URL for this host's own locks") from err


# --- 3. one process per embedded home -------------------------------------------------------


def embedded() -> bool:
    """Whether this process runs the embedded services (no Prefect API configured)."""
    return not os.environ.get("PREFECT_API_URL")


@contextlib.contextmanager
def home_lock() -> Iterator[None]:
    """Hold ``$ACE_HOME/.lock`` for the command (embedded mode only); refuse if another holds it."""
    if not embedded():
        yield
        return
    path = settings.ace_home() / ".lock"
    f = open(path, "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise SessionError(f"ACE_HOME={settings.ace_home()} is in use by {holder}; wait for it to finish, or set "
                           "ACE_HOME to another folder (or use a Prefect server: docs/stack.md)") from None
    try:
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} on {HOST} ({' '.join(['ace', *sys.argv[1:]])[:200]})\n")
        f.flush()
        yield
    finally:
        f.close()  # releases the lock


# --- 4. the embedded Prefect server -------------------------------------------------------


def _die_with_parent() -> None:
    """In the child before exec: SIGKILL when the parent dies (Linux prctl PR_SET_PDEATHSIG). Not
    SIGTERM: uvicorn takes that for a graceful shutdown, which waits on the dead parent's
    connections; the server holds nothing a kill can damage (SQLite commits atomically)."""
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def embedded_prefect(meanwhile: Callable[[], object] = lambda: None) -> Iterator[str | None]:
    """Run this process's own Prefect API server (embedded mode) and point Prefect at it.

    The same server Prefect's "ephemeral" mode starts (its API app under uvicorn, no UI),
    but in a session of its own with a parent-death signal: Prefect's own one is orphaned by
    a ``kill -9`` and killed by a terminal's Ctrl-C before this process could mark its runs.
    Yields the API URL (None when a Prefect API is configured: nothing is started).

    ``meanwhile`` (work of this process that does not import Prefect) is called while the server
    starts, which takes seconds (its imports, and on a fresh home its database); at once when
    nothing is started.
    """
    if not embedded():
        meanwhile()
        yield None
        return
    home = Path(os.environ.get("PREFECT_HOME") or settings.ace_home() / "prefect")
    home.mkdir(parents=True, exist_ok=True)
    log_path = home / "server.log"
    print("Starting the embedded Prefect API server (no PREFECT_API_URL set); on a fresh machine its first start "
          "takes about 30 s.", file=sys.stderr)
    import importlib.util  # find Prefect without importing it: it reads its settings once, at import

    prefect_dir = Path(importlib.util.find_spec("prefect").origin).parent  # type: ignore[union-attr,arg-type]

    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1",
           "PREFECT__SERVER_FINAL": "1", "PREFECT_SERVER_LOG_RETRYABLE_ERRORS": "true"}  # why it said "busy"
    proc = url = None
    with open(log_path, "ab") as out:
        for attempt in range(3):  # a port taken between choosing and binding: choose again
            port = _free_port()
            url = f"http://127.0.0.1:{port}/api"
            proc = subprocess.Popen(
                [sys.executable, "-m", "uvicorn", "--app-dir", str(prefect_dir.parent), "--factory",
                 "prefect.server.api.server:create_app", "--host", "127.0.0.1", "--port", str(port), "--log-level",
                 "error", "--lifespan", "on"],
                env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=_die_with_parent)
            if attempt == 0:
                try:
                    meanwhile()
                except BaseException:
                    stop_process(proc)
                    raise
            with contextlib.suppress(NotHealthy):  # it exited (its port taken?): another port; too slow: below
                wait_healthy(f"{url}/health", "the embedded Prefect server", proc, log_path, SERVER_STARTUP_TIMEOUT_S,
                             interval=0.2, probe_timeout=2)
            if proc.poll() is None:
                break
    if proc is None or proc.poll() is not None or not is_healthy(f"{url}/health", 5):
        stop_process(proc)
        raise SessionError(f"the embedded Prefect server did not start within {SERVER_STARTUP_TIMEOUT_S} s; "
                           f"see {log_path}")
    if "prefect" in sys.modules:
        raise RuntimeError("Prefect was imported before its embedded server was started: it would not use it")
    assert url is not None  # the loop above ran at least once
    os.environ["PREFECT_API_URL"] = url
    _state.server = proc
    try:
        yield url
    finally:
        _drain_prefect()
        os.environ.pop("PREFECT_API_URL", None)
        _state.server = None
        stop_process(proc)


def _drain_prefect(timeout: float = 5) -> None:
    """Let Prefect send its queued logs and events while the server still listens (it would
    otherwise retry against a stopped one at exit)."""
    if "prefect" not in sys.modules:
        return
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    for service in (APILogWorker, EventsWorker):
        with contextlib.suppress(Exception):
            service.drain_all(timeout=timeout)


# --- 5. runs left behind by a process that died -------------------------------------------


def home_tag() -> str:
    return "ace-home:" + hashlib.sha256(str(settings.ace_home()).encode()).hexdigest()[:12]


def process_tag() -> str:
    return f"ace-process:{HOST}:{os.getpid()}"


def run_tags() -> list[str]:
    """Prefect tags of every flow and task run this process creates (see :func:`crash_stale_runs`)."""
    return [home_tag(), process_tag()]


def _dead(process: str) -> bool:
    """Whether ``host:pid`` names a process of this host that no longer runs."""
    host, _, pid = process.rpartition(":")
    if host != HOST or not pid.isdigit():
        return False  # another machine's: not ours to judge
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def _left_by_dead_process(run) -> bool:
    return any(t.startswith("ace-process:") and _dead(t.removeprefix("ace-process:")) for t in run.tags)


def crash_stale_runs() -> dict[str, int]:
    """Mark the runs of this home that a dead process left RUNNING: Prefect flow and task runs
    as Crashed, MLflow runs as KILLED. Returns the counts."""
    flows_n, tasks_n = end_prefect_runs(home_tag(), "crashed", "its process ended without finishing it",
                                        keep=_left_by_dead_process)
    counts = {"prefect_flow_runs": flows_n, "prefect_task_runs": tasks_n, "mlflow_runs": 0}
    c = tracking.client()
    exps = [e.experiment_id for e in c.search_experiments()]
    if exps:
        for run in c.search_runs(exps, "attributes.status = 'RUNNING'", max_results=10000):
            if _dead(run.data.tags.get(tracking.PROCESS_TAG, "")):
                c.set_terminated(run.info.run_id, "KILLED")
                counts["mlflow_runs"] += 1
    if any(counts.values()):
        log.warning("marked runs an interrupted earlier process left running: %s", counts)
    return counts


# --- 6. SIGINT and SIGTERM ----------------------------------------------------------------------


class _State:
    server: subprocess.Popen | None = None
    stopping = False


_state = _State()


def _mark_killed(signame: str) -> None:
    """This process's MLflow runs -> KILLED, its Prefect runs -> Cancelled (best effort)."""
    closed = tracking.close_runs("KILLED")
    with contextlib.suppress(Exception):  # one line per interrupted run, by its name in the UI
        for run_id in closed:
            print(f"  interrupted: {tracking.client().get_run(run_id).info.run_name}", file=sys.stderr, flush=True)
    with contextlib.suppress(Exception):  # the server may be gone already; the next start tidies up
        for wait in (0.0, 0.5, 0.5, 0.5):  # a cell or step that was starting as the signal came (past
            time.sleep(wait)                # tracking's gate) creates its runs after the first pass
            if sum(end_prefect_runs(process_tag(), "cancelled", f"stopped by {signame}")) == 0 and wait:
                break


def _on_signal(signum: int, frame) -> None:  # noqa: ARG001 - the signal module's signature
    from ops import display  # loaded already (work_session)

    signame = signal.Signals(signum).name
    if _state.stopping:  # a second Ctrl-C: now
        os._exit(128 + signum)
    _state.stopping = True
    print(f"\n{signame}: stopping; finished steps are kept, and the same command resumes from them: "
          f"{display.this_command()}", file=sys.stderr, flush=True)
    marker = threading.Thread(target=_mark_killed, args=(signame,), daemon=True)
    marker.start()
    marker.join(timeout=6)
    stop_process(_state.server)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(128 + signum)  # the cells' threads are inside torch: end them with the process


def stop_on_signals() -> None:
    """Install the SIGINT/SIGTERM handlers (call from the main thread)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _on_signal)


@contextlib.contextmanager
def work_session(verbose: bool = False) -> Iterator[None]:
    """Steps 1-6 of the module docstring, for a command that runs flows (``verbose``: Prefect's
    engine lines on the console too)."""
    from ops import display  # here, not for every command that imports this module (rich)

    check_home()
    adopt_persistent_prefect()  # a running `ace ui --prefect` of this home, if any
    check_servers()
    settings.configure_environment()
    with home_lock(), embedded_prefect(meanwhile=tracking.ensure_store):  # the MLflow store as the server starts
        _tidy_stale_runs()
        stop_on_signals()
        from prefect import tags

        display.quiet_console(verbose)
        try:
            with tags(*run_tags()):
                yield
        finally:  # again at the end: Prefect's server records task runs from the events their process
            _tidy_stale_runs()  # sent, and a killed process's last ones may arrive after the first look


def _tidy_stale_runs() -> None:
    try:
        crash_stale_runs()
    except Exception as err:  # noqa: BLE001 - tidying up must not stop the work
        log.warning("could not check for runs left running by an earlier process: %s", err)
