"""What an ``ace`` command does before and around its work: bad input answered in one line within
seconds with nothing created, one process per embedded home, an embedded Prefect server that
dies with its parent."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ops import session

REPO = Path(__file__).resolve().parents[2]


def ace(args: list[str], env: dict, timeout: float = 60) -> tuple[subprocess.CompletedProcess, float]:
    started = time.time()
    out = subprocess.run([sys.executable, "-m", "ops.cli", *args], env=env, cwd=REPO, capture_output=True,
                         text=True, timeout=timeout)
    return out, time.time() - started


def clean_env(home: Path, **extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "MLFLOW_"))}
    return {**env, "ACE_HOME": str(home), **extra}


@pytest.mark.slow  # eleven ace processes
def test_bad_input_is_one_line_within_seconds_and_creates_nothing(tmp_path):
    home = tmp_path / "home"
    empty, listing = tmp_path / "empty.yaml", tmp_path / "list.yaml"
    empty.write_text("")
    listing.write_text("- a\n- b\n")
    afile = tmp_path / "a-file"
    afile.write_text("x")
    cases = [
        (["run", str(empty)], {}, "the file is empty"),
        (["run", str(listing)], {}, "must be a mapping"),
        (["run", "smoke", "--set", "vae.max_epochs=0"], {}, "vae.max_epochs"),
        (["run", "smoke"], {"ACE_HOME": str(afile)}, "is a file, not a folder"),
        (["run", "smoke"], {"ACE_HOME": "/proc/ace-nope/home"}, "is not a writable folder"),
        (["run", "smoke"], {"MLFLOW_TRACKING_URI": "http://127.0.0.1:1"}, "MLflow server at http://127.0.0.1:1"),
        (["run", "smoke"], {"PREFECT_API_URL": "http://127.0.0.1:1/api"}, "Prefect API at http://127.0.0.1:1/api"),
        (["report"], {}, "nothing has run"),
        (["plan", "smoke"], {"MLFLOW_TRACKING_URI": "http://127.0.0.1:1"}, "does not answer"),
        (["run", "smoke"], {"ACE_STORAGE_URL": "s3://some-bucket/sweeps", "AWS_ENDPOINT_URL": "http://127.0.0.1:1",
                            "AWS_ACCESS_KEY_ID": "k", "AWS_SECRET_ACCESS_KEY": "s"},
         "S3 storage s3://some-bucket/sweeps/records (endpoint http://127.0.0.1:1) is unreachable"),
        (["run", "smoke"], {"ACE_LOCK_URL": "postgresql://ace@127.0.0.1:1/locks"},
         "the lock service postgresql://ace@127.0.0.1:1/locks (ACE_LOCK_URL) cannot be used"),
    ]
    for args, extra, expected in cases:
        out, seconds = ace(args, clean_env(home, **extra))
        lines = out.stderr.strip().splitlines()
        assert out.returncode != 0 and seconds < 15, (args, out.returncode, seconds)
        assert lines[0].startswith("error: ") and expected in out.stderr and "Traceback" not in out.stderr, (
            args, out.stderr)
        assert len(lines) == 1 or (len(lines) == 2 and "invalid config" in lines[0])  # a config: one line a problem
        assert not any(home.rglob("*")), f"{args} created {list(home.rglob('*'))}"


def test_an_ace_process_waits_out_a_busy_prefect_api_longer_unless_the_user_says_otherwise(tmp_path):
    probe = "import ops, flows; from prefect.settings import PREFECT_CLIENT_MAX_RETRIES as R; print(R.value())"
    env = clean_env(tmp_path / "home")
    default, users = [subprocess.Popen([sys.executable, "-c", probe], env=e, cwd=REPO, stdout=subprocess.PIPE,
                                       stderr=subprocess.PIPE, text=True)  # both at once: each imports Prefect
                      for e in (env, {**env, "PREFECT_CLIENT_MAX_RETRIES": "2"})]
    out, err = default.communicate()
    assert out.strip() == "7", err[-2000:]  # Prefect's default, 5, gives up after ~1 min
    out, err = users.communicate()
    assert out.strip() == "2", err[-2000:]


def test_a_second_process_on_an_embedded_home_refuses_at_once(ace_home, monkeypatch):
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    session.check_home()
    with session.home_lock():
        out, seconds = ace(["run", "smoke"], clean_env(ace_home))
    assert out.returncode == 2 and seconds < 15
    assert f"ACE_HOME={ace_home} is in use by pid {os.getpid()}" in out.stderr
    with session.home_lock():  # released: the next one gets it
        pass


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split()[2] != "Z"


@pytest.mark.flow
@pytest.mark.slow
def test_the_embedded_server_dies_with_a_killed_parent(ace_home):
    proc = subprocess.Popen([sys.executable, "-m", "ops.cli", "run", "smoke"], env=clean_env(ace_home), cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline, server = time.time() + 120, None
    while time.time() < deadline and server is None and proc.poll() is None:
        kids = _children(proc.pid)
        if kids and (ace_home / "prefect" / "prefect.db").exists():
            server = kids[0]
        time.sleep(0.2)
    assert server is not None, "no embedded server was started"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and _alive(server):
        time.sleep(0.2)
    alive = _alive(server)
    if alive:
        os.kill(server, signal.SIGKILL)
    assert not alive, "the embedded Prefect server outlived its parent"


def test_a_stop_ends_runs_that_another_thread_is_starting_at_that_moment(ace_home, monkeypatch):
    """The SIGINT handler's close_runs must see a run a worker thread is setting RUNNING right then
    (the race CI once hit: a cell's run left RUNNING after Ctrl-C), and no run starts after it."""
    import threading

    from flows import tracking

    monkeypatch.setattr(tracking, "_open_runs", set())
    monkeypatch.setattr(tracking, "_closed", False)
    tracking.ensure_store()
    exp = tracking.client().create_experiment("race")
    created = threading.Event()
    real_create = tracking.client

    class SlowClient:  # create_run returns, then the thread stalls before the run is registered
        def __init__(self):
            self._c = real_create()

        def __getattr__(self, name):
            attr = getattr(self._c, name)
            if name != "create_run":
                return attr

            def create_run(*a, **kw):
                run = attr(*a, **kw)
                created.set()
                time.sleep(0.5)
                return run
            return create_run

    monkeypatch.setattr(tracking, "client", SlowClient)
    result = {}
    worker = threading.Thread(target=lambda: result.update(run=tracking.get_or_create_run(exp, "k1", "r1")))
    worker.start()
    assert created.wait(10)
    ended = tracking.close_runs("KILLED")
    worker.join(10)
    run_id = result["run"][0]
    assert ended == [run_id]
    assert real_create().get_run(run_id).info.status == "KILLED"
    with pytest.raises(tracking.Stopping):
        tracking.get_or_create_run(exp, "k2", "r2")
    tracking.finish_run(run_id, "FAILED")  # the cell failing on the way out keeps the KILLED
    assert real_create().get_run(run_id).info.status == "KILLED"
    late = real_create().create_run(exp).info.run_id  # a cell whose step the stop refused, before
    tracking._open_runs.add(late)                      # close_runs came to its run: KILLED too
    tracking.finish_run(late, "FAILED")
    assert real_create().get_run(late).info.status == "KILLED" and late not in tracking.open_runs()


def test_a_command_marks_dead_processes_runs_at_its_start_and_again_at_its_end(monkeypatch):
    """Prefect's server records task runs from the events their process sent: a killed process's
    last ones may arrive after a new command's first look (the reliability test saw two stay
    Running), so the command looks again when it ends, also when its work failed; a failing look
    stops nothing."""
    import contextlib

    from ops import display

    calls: list[str] = []
    for name in ("check_home", "adopt_persistent_prefect", "check_servers", "stop_on_signals"):
        monkeypatch.setattr(session, name, lambda: None)
    monkeypatch.setattr(session.settings, "configure_environment", lambda: None)
    monkeypatch.setattr(session, "home_lock", contextlib.nullcontext)
    monkeypatch.setattr(session, "embedded_prefect", lambda meanwhile: contextlib.nullcontext())
    monkeypatch.setattr(display, "quiet_console", lambda verbose: None)
    monkeypatch.setattr(session, "crash_stale_runs", lambda: calls.append("look") or {})
    with session.work_session():
        calls.append("work")
    assert calls == ["look", "work", "look"]
    with pytest.raises(RuntimeError, match="the work failed"):
        with session.work_session():
            calls.append("work")
            raise RuntimeError("the work failed")
    assert calls == ["look", "work", "look"] * 2

    def unreachable():
        raise ConnectionError("no server")

    monkeypatch.setattr(session, "crash_stale_runs", unreachable)
    with session.work_session():
        calls.append("work")
    assert calls[-1] == "work"


def test_a_stop_waits_for_a_cell_whose_prefect_runs_are_being_created(monkeypatch):
    """The reliability test once saw it: a cell past its gate as the signal came created its task
    run after the handler's last look at the process's Prefect runs, and it stayed Pending. A stop
    now waits for such a cell until its flow's body begins (its runs exist then), not longer."""
    import threading

    from flows import tracking

    for name, value in (("_open_runs", set()), ("_closed", False), ("_starting", 0)):
        monkeypatch.setattr(tracking, name, value)
    entered, began = threading.Event(), []

    def cell() -> None:
        with tracking.starting_cell("cell rel/a"):
            entered.set()
            time.sleep(0.6)  # Prefect creating the cell's runs
            began.append(time.monotonic())
            tracking.cell_started()
            time.sleep(4.0)  # the cell computing: no stop waits for that

    worker = threading.Thread(target=cell)
    worker.start()
    assert entered.wait(10)
    tracking.close_runs("KILLED", wait=10.0)
    returned = time.monotonic()
    assert began and 0 <= returned - began[0] < 2.0  # once the body began: not after the cell, nor at 10 s
    assert tracking._starting == 0
    with pytest.raises(tracking.Stopping, match="cell rel/b is not started"):
        with tracking.starting_cell("cell rel/b"):
            pass
    worker.join(10)
    monkeypatch.setattr(tracking, "_closed", False)  # a cell that fails before its body no longer counts
    with pytest.raises(ValueError):
        with tracking.starting_cell("cell rel/c"):
            raise ValueError("no config")
    assert tracking._starting == 0
    tracking.cell_started()  # outside a cell (a plain ace run): nothing to count
    assert tracking._starting == 0


def test_a_cell_flow_s_body_sees_its_start_through_prefect(prefect_api, monkeypatch):
    """:func:`flows.tracking.cell_started` in a child flow's body reaches the ``starting_cell`` of
    the sweep's cell thread that called it (Prefect runs the child flow in that thread's context),
    so a stop waits for the cell's runs only while they are being created."""
    import concurrent.futures
    import contextvars

    from prefect import flow

    from flows import tracking

    monkeypatch.setattr(tracking, "_starting", 0)
    seen = []

    @flow
    def child() -> None:
        seen.append(tracking._starting)
        tracking.cell_started()
        seen.append(tracking._starting)

    def dispatch() -> None:
        with tracking.starting_cell("cell x"):
            child()

    @flow
    def parent() -> None:
        with concurrent.futures.ThreadPoolExecutor(1) as pool:  # a cell thread, as flows/sweep.py starts
            pool.submit(contextvars.copy_context().run, dispatch).result()

    parent()
    assert seen == [1, 0] and tracking._starting == 0


def test_once_stopping_no_cell_or_step_starts_and_so_creates_no_prefect_run(ace_home, monkeypatch):
    """CI once hit it: a cell that failed with Stopping freed its thread, the pool started the
    next cell, and that cell's Prefect runs, created after the handler's last look, stayed Pending."""
    from flows import tracking
    from flows.caching import step
    from flows.ledger import read_ledger

    calls = []

    @step(version="1", name="gated")
    def gated(n: int) -> int:
        calls.append(n)
        return n

    monkeypatch.setattr(tracking, "_closed", True)
    assert tracking.stopping()
    with pytest.raises(tracking.Stopping, match="cell rel/x is not started"):
        tracking.refuse_if_stopping("cell rel/x")
    with pytest.raises(tracking.Stopping, match="step gated is not started"):
        gated(1)  # before any Prefect task run, lock or ledger line
    assert calls == [] and read_ledger() == []


def test_ending_a_process_runs_finds_a_task_run_created_after_its_flow_run_ended(prefect_api, ace_home):
    """The signal handler's second look: a task run whose flow run its first look had ended is
    found by its own tags; ``keep`` leaves another process's runs alone. (The first look crashes
    the flow run: the server itself cancels the task runs of a *cancelled* flow run, within its
    cleanup loop's 20 s, which raced this test's reads.)"""
    from prefect import flow, task
    from prefect.client.orchestration import get_client
    from prefect.states import Pending

    from ops.prefect_runs import end_prefect_runs

    @flow
    def cell() -> None: ...

    @task
    def some_step() -> None: ...

    mine, other = f"ace-process:{session.HOST}:1", f"ace-process:{session.HOST}:2"
    home = "ace-home:test-" + os.urandom(4).hex()
    with get_client(sync_client=True) as client:
        run = client.create_flow_run(cell, tags=[home, mine], state=Pending())
        assert end_prefect_runs(mine, "crashed", "stopped") == (1, 0)
        late = client.create_task_run(some_step, run.id, "late", extra_tags=[home, mine], state=Pending())
        theirs = client.create_task_run(some_step, run.id, "theirs", extra_tags=[home, other], state=Pending())
        assert end_prefect_runs(home, "crashed", "gone", keep=lambda r: mine in r.tags) == (0, 1)
        assert client.read_task_run(late.id).state.type.value == "CRASHED"
        assert client.read_task_run(theirs.id).state.type.value == "PENDING"
        assert client.read_flow_run(run.id).state.type.value == "CRASHED"
        assert end_prefect_runs(home, "cancelled", "x") == (0, 1)  # found by its tag alone
        assert client.read_task_run(theirs.id).state.type.value == "CANCELLED"
        assert end_prefect_runs(home, "cancelled", "x") == (0, 0)


def test_the_console_leaves_out_prefect_engine_chatter_but_not_warnings_or_our_lines():
    import logging

    from ops import display

    quiet = display._QuietEngine()

    def rec(name, level, msg):
        return logging.LogRecord(name, level, __file__, 1, msg, None, None)

    assert not quiet.filter(rec("prefect.task_runs", logging.INFO, "Finished in state Completed()"))
    assert not quiet.filter(rec("prefect.flow_runs", logging.INFO, "Beginning subflow run 'x' for flow 'ace-run'"))
    assert not quiet.filter(rec("prefect.flow_runs", logging.INFO, "View at http://127.0.0.1:4200/runs/1"))
    assert quiet.filter(rec("prefect.flow_runs", logging.INFO, "sweep t: 6 cells, 2 at once"))  # ours
    assert not quiet.filter(rec("prefect.task_runs", logging.ERROR, "Task run failed with exception: ..."))  # a copy
    assert quiet.filter(rec("prefect.task_runs", logging.ERROR, "Crash detected! Execution was interrupted"))
    assert quiet.filter(rec("prefect.task_runs", logging.WARNING, "Task run retries exhausted"))
    assert quiet.filter(rec("flows.sweep", logging.INFO, "anything"))
    root = logging.getLogger()
    handler = logging.StreamHandler()
    root.addHandler(handler)
    try:
        display.quiet_console(verbose=False)
        display.quiet_console(verbose=False)  # idempotent: one filter
        assert sum(isinstance(f, display._QuietEngine) for f in handler.filters) == 1
        display.quiet_console(verbose=True)
        assert not handler.filters
    finally:
        root.removeHandler(handler)


def test_a_server_that_answers_but_refuses_the_credentials_is_one_clear_error(monkeypatch):
    """Health endpoints answer anyone; a URL behind the server's authentication tells whether
    this process's credentials are the ones it expects (basic auth, as the stacks set up)."""
    import base64
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    good = "Basic " + base64.b64encode(b"ace:right").decode()

    class Guarded(BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 - http.server's name
            ok = self.path.endswith("/health") or self.headers.get("Authorization") in (good, "Bearer right-token")
            self.send_response(200 if ok else 401)
            self.end_headers()

        def log_message(self, *args):
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Guarded)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}"
    try:
        for var in ("PREFECT_API_URL", "PREFECT_API_KEY", "ACE_STORAGE_URL", "ACE_LOCK_URL"):
            monkeypatch.delenv(var, raising=False)
        monkeypatch.setenv("MLFLOW_TRACKING_URI", url)
        monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", "ace")
        monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", "wrong")
        with pytest.raises(session.SessionError, match=r"MLflow server .* refused the credentials \(HTTP 401\); set "
                                                       r"MLFLOW_TRACKING_USERNAME/PASSWORD") as err:
            session.check_servers()
        assert "wrong" not in str(err.value)
        monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", "right")
        session.check_servers()
        monkeypatch.setenv("MLFLOW_TRACKING_TOKEN", "wrong-token")  # a token, when set, is what MLflow sends
        with pytest.raises(session.SessionError, match="refused the credentials .*set MLFLOW_TRACKING_TOKEN"):
            session.check_servers()
        monkeypatch.setenv("MLFLOW_TRACKING_TOKEN", "right-token")
        session.check_servers()
        monkeypatch.delenv("MLFLOW_TRACKING_URI")
        monkeypatch.setenv("PREFECT_API_URL", f"{url}/api")
        monkeypatch.setenv("PREFECT_API_AUTH_STRING", "ace:wrong")
        refused = "Prefect API .* refused the credentials .*PREFECT_API_AUTH_STRING"
        with pytest.raises(session.SessionError, match=refused):
            session.check_servers()
        monkeypatch.setenv("PREFECT_API_AUTH_STRING", "ace:right")
        session.check_servers()
    finally:
        server.shutdown()
