"""The scale-out stack without docker: ``ace stack up`` / ``down`` / ``status`` / ``env``.

The same services as ``docker-compose.yml``, started natively on one machine:

- a private PostgreSQL cluster (ops/postgres.py) with databases ``prefect`` and ``mlflow``,
  whose ``postgres`` database holds the locks every host shares;
- the Prefect server on it;
- the MLflow tracking server on it, with basic authentication, serving the artifacts itself
  (from the bucket of ``ACE_STORAGE_URL`` when that is one);
- a process work pool ``ace-local``, the ``ace-run/cell`` deployment (one sweep cell per
  flow run) and the sweep deployments, and N process workers (one flow run at a time
  each, torch threads split between them).

Clients switch to the stack through the environment only (``ace stack env`` prints it):
``PREFECT_API_URL``, ``MLFLOW_TRACKING_URI`` and the credentials of both, ``ACE_LOCK_URL``
and ``ACE_STORAGE_URL`` (docs/stack.md). A sweep sends its cells to the work pool with
``ace run <sweep> --dispatch deployment`` (or ``dispatch: deployment`` in the sweep file).
State and logs live in ``$ACE_HOME/stack/``.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from ops import PREFECT_CLIENT_DEFAULTS, postgres
from ops.automations import HEARTBEAT_S, ensure_zombie_automation
from ops.processes import wait_healthy
from storage import settings

REPO = Path(__file__).resolve().parent.parent
POOL = "ace-local"


class StackError(RuntimeError):
    """A service of the stack did not start; the message says which and where its log is."""


def stack_dir() -> Path:
    return settings.ace_home() / "stack"


def _state_path() -> Path:
    return stack_dir() / "state.json"


def read_state() -> dict | None:
    try:
        return json.loads(_state_path().read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# The old name, still imported by tests/flows/test_mlflow_server.py; new code: ops.processes.wait_healthy.
_wait_http = functools.partial(wait_healthy, error=StackError)


SECRETS = ("postgres", "prefect_auth", "mlflow_admin", "mlflow_flask_key")


def secrets_() -> dict[str, str]:
    """The stack's generated secrets (PostgreSQL password, Prefect API ``user:password``, MLflow
    admin password and its session-signing key), made once and kept in
    ``$ACE_HOME/stack/secrets.json`` with mode 0600 (readable by this user only). A file from
    an older stack gets the secrets it lacks."""
    import secrets

    path = stack_dir() / "secrets.json"
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        doc = {}
    if all(k in doc for k in SECRETS):
        return doc
    made = {"postgres": secrets.token_urlsafe(24), "prefect_auth": f"ace:{secrets.token_urlsafe(24)}",
            "mlflow_admin": secrets.token_urlsafe(24), "mlflow_flask_key": secrets.token_urlsafe(32)}
    doc = {**made, **doc}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".secrets.{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        json.dump(doc, f)
    os.replace(tmp, path)
    return doc


# --- the services ----------------------------------------------------------------------


def _spawn(name: str, cmd: list[str], env: dict) -> tuple[subprocess.Popen, Path]:
    logs = stack_dir() / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    log = logs / f"{name}.log"
    proc = subprocess.Popen(cmd, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT, cwd=REPO,
                            start_new_session=True)
    return proc, log


def client_env(state: dict, host: str | None = None) -> dict[str, str]:
    """The settings that point this project's code at the stack (what ``ace stack env`` prints),
    by the host name others reach it at (or ``host``: the stack's own processes use the address
    this machine reaches it at, which a name meant for other hosts need not be here)."""
    host = host or state.get("host", LOOPBACK)
    return {
        "PREFECT_API_URL": f"http://{host}:{state['prefect']['port']}/api",
        "MLFLOW_TRACKING_URI": f"http://{host}:{state['mlflow']['port']}",
        "ACE_HOME": str(settings.ace_home()),
        "PREFECT_RESULTS_LOCAL_STORAGE_PATH": str(settings.results_dir()),
        "PREFECT_API_AUTH_STRING": secrets_()["prefect_auth"],
        "MLFLOW_TRACKING_USERNAME": MLFLOW_ADMIN,
        "MLFLOW_TRACKING_PASSWORD": secrets_()["mlflow_admin"],
        # one key's step at a time across every process on the stack (storage/locks.py)
        "ACE_LOCK_URL": f"postgresql://postgres@{host}:{state['pg']['port']}/postgres",
        "PGPASSWORD": secrets_()["postgres"],
        # the step state every host shares, when it is a bucket (its credentials: each host's own
        # AWS variables or profile, not printed here)
        **{k: v for k, v in state.get("storage", {}).items() if v},
    }


def _base_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "MLFLOW_"))}
    env.update(PREFECT_SERVER_ANALYTICS_ENABLED="false", DO_NOT_TRACK="1", MLFLOW_DISABLE_TELEMETRY="true",
               PYTHONUNBUFFERED="1", PREFECT_SERVER_LOG_RETRYABLE_ERRORS="true")
    env.update({k: os.environ.get(k, v) for k, v in PREFECT_CLIENT_DEFAULTS.items()})  # workers too
    return env


LOOPBACK = "127.0.0.1"
MLFLOW_ADMIN = "ace"
DEPLOYMENTS = ("--name", "cell", "--name", "smoke")  # of prefect.yaml: no nightly schedules on a test stack


def _probe_host(bind: str) -> str:
    """The address this machine reaches services bound to ``bind`` at."""
    return LOOPBACK if bind in (LOOPBACK, "0.0.0.0") else bind


def up(n_workers: int = 2, bind: str = LOOPBACK, host: str | None = None) -> dict:
    """Start every service (or report the running stack); returns the state. On a stack whose
    servers run but a worker died, only that worker is started again (same name); what is left of a
    stack whose servers died is stopped before a fresh one starts.

    ``bind``: the address the services listen on (loopback, the default, reaches this machine
    only; ``0.0.0.0`` or an interface's address opens them to other hosts: PostgreSQL and the
    Prefect API and the MLflow server behind their passwords, as
    docs/stack.md says). ``host``: the name other hosts reach this one by (default: ``bind``'s probe
    address), which the environment the stack prints uses and MLflow's allowed hosts and
    Prefect's allowed browser origins include."""
    if (running := read_state()) is not None:
        if all(_alive(p) for p in _pids(running)):
            return running
        if all(running.get(s) and _alive(running[s]["pid"]) for s in ("prefect", "mlflow")):
            return _revive_workers(running)
        down()
    stack_dir().mkdir(parents=True, exist_ok=True)
    started = time.time()
    probe = _probe_host(bind)
    state: dict = {"workers": [], "bind": bind, "host": host or probe,
                   "storage": {"ACE_STORAGE_URL": settings.storage_url(), "AWS_ENDPOINT_URL":
                               os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")}}
    try:
        try:
            state["pg"] = postgres.start(postgres.cluster_dir(stack_dir()), _free_port(), secrets_()["postgres"], bind)
        except postgres.PostgresError as err:
            raise StackError(str(err)) from err
        pg_url = f"postgres:{secrets_()['postgres']}@{probe}:{state['pg']['port']}"
        _write_state(state)

        port = _free_port()
        env = {**_base_env(), "PREFECT_HOME": str(stack_dir() / "prefect-server"),
               "PREFECT_SERVER_DATABASE_CONNECTION_URL": f"postgresql+asyncpg://{pg_url}/prefect",
               # basic auth on the API, and browsers may call it only from its own UI's origin
               "PREFECT_SERVER_API_AUTH_STRING": secrets_()["prefect_auth"],
               "PREFECT_SERVER_CORS_ALLOWED_ORIGINS": ",".join(sorted({f"http://{h}:{port}" for h in
                                                                       (LOOPBACK, state["host"])}))}
        proc, log = _spawn("prefect-server", [sys.executable, "-m", "prefect", "server", "start", "--host",
                                              bind, "--port", str(port)], env)
        state["prefect"] = {"port": port, "pid": proc.pid}
        _write_state(state)
        wait_healthy(f"http://{probe}:{port}/api/health", "the Prefect server", proc, log, 180, error=StackError)

        port = _free_port()
        env = {**_base_env(), **_mlflow_server_env(pg_url)}  # secrets in its environment, not its command line
        allowed = ",".join(sorted({f"{h}:{port}" for h in (LOOPBACK, "localhost", probe, state["host"])}))
        proc, log = _spawn("mlflow", [sys.executable, "-m", "mlflow", "server", "--app-name", "basic-auth",
                                      "--host", bind, "--port", str(port), "--workers", "1", "--serve-artifacts",
                                      "--allowed-hosts", allowed, "--artifacts-destination",
                                      _mlflow_artifacts()], env)
        state["mlflow"] = {"port": port, "pid": proc.pid, "artifacts": _mlflow_artifacts()}
        _write_state(state)
        wait_healthy(f"http://{probe}:{port}/health", "the MLflow server", proc, log, 180, error=StackError)

        deploy = subprocess.run([sys.executable, "-m", "ops.stack", "_deploy"], env=_worker_env(state), cwd=REPO,
                                capture_output=True, text=True, timeout=300)
        if deploy.returncode:
            raise StackError(f"applying the deployments failed:\n{deploy.stderr[-3000:]}")
        state["workers"] = [_start_worker(f"ace-worker-{i + 1}", state, n_workers) for i in range(n_workers)]
        _write_state(state)
        state["startup_seconds"] = round(time.time() - started, 1)
        _write_state(state)
        return state
    except BaseException:
        down()
        raise


def _mlflow_artifacts() -> str:
    """Where the MLflow server keeps the artifacts it serves: beside the step state in the bucket
    when that is one (every host's runs then log to it through the server), else a folder."""
    if (url := settings.storage_url()) and url.startswith("s3://"):
        return f"{url.rstrip('/')}/mlflow-artifacts"
    path = stack_dir() / "mlartifacts"
    path.mkdir(parents=True, exist_ok=True)
    return str(path)


# MLflow checks a request's password with scrypt, about 0.13 s of the server's CPU on these
# machines: a warm sweep's 60-odd requests spent 8 s on it. A check that passed is trusted for
# this long (one server worker: a password changed through the API is forgotten at once).
MLFLOW_AUTH_CACHE_S = 60


def _mlflow_server_env(pg_url: str) -> dict[str, str]:
    """The MLflow server's settings: its database, basic authentication (an admin user made on
    first start, every other user without permissions), and the bucket's endpoint."""
    ini = stack_dir() / "mlflow-auth.ini"
    ini.write_text("[mlflow]\ndefault_permission = NO_PERMISSIONS\n"
                   f"database_uri = sqlite:///{stack_dir() / 'mlflow-auth.db'}\nadmin_username = {MLFLOW_ADMIN}\n"
                   "authorization_function = mlflow.server.auth:authenticate_request_basic_auth\n"
                   f"auth_cache_ttl_seconds = {MLFLOW_AUTH_CACHE_S}\n")
    env = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false",
           "MLFLOW_BACKEND_STORE_URI": f"postgresql+psycopg2://{pg_url}/mlflow",
           "MLFLOW_AUTH_CONFIG_PATH": str(ini),
           "MLFLOW_AUTH_ADMIN_PASSWORD": secrets_()["mlflow_admin"],
           "MLFLOW_FLASK_SERVER_SECRET_KEY": secrets_()["mlflow_flask_key"]}
    if endpoint := os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL"):
        env["MLFLOW_S3_ENDPOINT_URL"] = endpoint
    return env


def _worker_env(state: dict) -> dict[str, str]:
    """The environment of the stack's own processes (its deploy job and workers, on this
    machine): flow runs with heartbeats (ops/automations.py)."""
    return {**_base_env(), **client_env(state, _probe_host(state.get("bind", LOOPBACK))),
            "PREFECT_FLOWS_HEARTBEAT_FREQUENCY": str(HEARTBEAT_S)}


def _start_worker(name: str, state: dict, n_workers: int) -> dict:
    """One process worker of the pool (one flow run at a time; the CPU's threads split over the workers)."""
    threads = max(1, (os.cpu_count() or 1) // max(1, n_workers))
    env = {**_worker_env(state), "ACE_WORKER_NAME": name, "OMP_NUM_THREADS": str(threads),
           "PREFECT_WORKER_QUERY_SECONDS": "2", "PREFECT_WORKER_PREFETCH_SECONDS": "2"}
    proc, _ = _spawn(name, [sys.executable, "-m", "prefect", "worker", "start", "--pool", POOL, "--type",
                            "process", "--name", name, "--limit", "1"], env)
    return {"name": name, "pid": proc.pid}


def _revive_workers(state: dict) -> dict:
    """Start again, under their names, the workers of a running stack that died."""
    n = len(state["workers"])
    state["workers"] = [w if _alive(w["pid"]) else _start_worker(w["name"], state, n) for w in state["workers"]]
    _write_state(state)
    return state


def _deploy() -> None:
    """Create the work pool and apply :data:`DEPLOYMENTS` of ``prefect.yaml``, the file compose's
    deploy job applies (run by ``up``): cells run the installed package's code, not a path's."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.actions import WorkPoolCreate
    from prefect.exceptions import ObjectAlreadyExists

    with get_client(sync_client=True) as client:
        try:
            client.create_work_pool(WorkPoolCreate(name=POOL, type="process"))
        except ObjectAlreadyExists:
            pass
    out = subprocess.run([sys.executable, "-m", "prefect", "--no-prompt", "deploy", *DEPLOYMENTS], cwd=REPO,
                         capture_output=True, text=True, timeout=300)
    if out.returncode:
        raise StackError(f"prefect deploy failed:\n{(out.stdout + out.stderr)[-3000:]}")
    ensure_zombie_automation()


def _write_state(state: dict) -> None:
    _state_path().parent.mkdir(parents=True, exist_ok=True)
    _state_path().write_text(json.dumps(state, indent=1))


def _pids(state: dict) -> list[int]:
    return [s["pid"] for s in (state.get("prefect"), state.get("mlflow"), *state.get("workers", [])) if s]


def _alive(pid: int) -> bool:
    try:
        if os.waitpid(pid, os.WNOHANG)[0] == pid:
            return False  # a child of this process that died: reaped now, not counted as a zombie
    except ChildProcessError:
        pass  # not our child (or already reaped)
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    return True


def _kill(pid: int, timeout: float = 20) -> None:
    try:
        os.killpg(pid, signal.SIGTERM)
    except OSError:
        return
    deadline = time.time() + timeout
    while time.time() < deadline and _alive(pid):  # (_alive reaps a child that has ended)
        time.sleep(0.2)
    if _alive(pid):
        try:
            os.killpg(pid, signal.SIGKILL)
        except OSError:
            pass


def stop_worker(name: str, hard: bool = False) -> None:
    """Stop one worker (``hard``: SIGKILL its process group, flow runs included)."""
    state = read_state() or {}
    for w in state.get("workers", []):
        if w["name"] == name:
            if hard:
                try:
                    os.killpg(w["pid"], signal.SIGKILL)
                except OSError:
                    pass
            else:
                _kill(w["pid"])


def down() -> None:
    """Stop every service of the stack (workers first, PostgreSQL last)."""
    state = read_state()
    if state is None:
        return
    for w in state.get("workers", []):
        _kill(w["pid"])
    for svc in ("mlflow", "prefect"):
        if state.get(svc):
            _kill(state[svc]["pid"])
    if state.get("pg"):
        postgres.stop(state["pg"], secrets_()["postgres"])
    _state_path().unlink(missing_ok=True)


def status() -> dict:
    state = read_state()
    if state is None:
        return {"running": False}
    return {"running": True, "services": {
        "postgres": state.get("pg", {}).get("port"),
        "prefect": {"port": state["prefect"]["port"], "alive": _alive(state["prefect"]["pid"])},
        "mlflow": {"port": state["mlflow"]["port"], "alive": _alive(state["mlflow"]["pid"])},
        "workers": {w["name"]: _alive(w["pid"]) for w in state["workers"]},
    }, "env": client_env(state)}


if __name__ == "__main__" and sys.argv[1:] == ["_deploy"]:
    _deploy()
