"""The native scale-out stack, for real: PostgreSQL, the Prefect server on it, the MLflow
server on it, two process workers, each asking for its credentials. Sweeps through its workers,
on hosts of their own: tests/multihost/."""

import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import httpx
import pytest

pytestmark = [pytest.mark.flow, pytest.mark.slow]  # a PostgreSQL, a Prefect and an MLflow server, two workers

HAVE_POSTGRES = bool(list(Path("/usr/lib/postgresql").glob("*/bin/initdb")) or shutil.which("initdb"))


@pytest.fixture(scope="module")
def postgres_programs():
    """Skip where PostgreSQL's server programs are missing, except on CI (``CI=true``): there the
    scale-out path must be tested, so their absence fails."""
    if HAVE_POSTGRES:
        return
    message = ("PostgreSQL server programs (initdb, postgres) are not installed; the native stack needs them "
               "(README, 'Scale out')")
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true: {message}")
    pytest.skip(message)


needs_postgres = pytest.mark.usefixtures("postgres_programs")


@pytest.fixture(scope="module")
def stack(postgres_programs, tmp_path_factory):
    from ops import stack as stack_mod

    home = tmp_path_factory.mktemp("stack-home")
    old = os.environ.get("ACE_HOME")
    os.environ["ACE_HOME"] = str(home)
    # The services inherit this process's ignored signals. Run from a shell's background job (`cmd &`
    # in a script), pytest has SIGINT ignored, and so would the workers: a Prefect worker stops on
    # SIGTERM by sending itself SIGINT, so each would sit out `down`'s 20 s grace until its SIGKILL
    # (40 s of teardown). The stack is started as from a terminal instead.
    sigint = signal.getsignal(signal.SIGINT)
    if sigint == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    state: dict = {}
    try:
        # Listening beyond loopback, reached by this host's name (as a worker on another host would,
        # with the name in MLflow's allowed hosts); loopback when the name does not resolve here.
        name = socket.gethostname()
        try:
            socket.getaddrinfo(name, None)
        except socket.gaierror:
            name = "localhost"
        state = stack_mod.up(n_workers=2, bind="0.0.0.0", host=name)
        assert stack_mod.client_env(state)["MLFLOW_TRACKING_URI"] == f"http://{name}:{state['mlflow']['port']}"
        for var in ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD"):  # this process reads MLflow too
            os.environ[var] = stack_mod.client_env(state)[var]
        yield {"home": home, "state": state, "env": {**os.environ, **stack_mod.client_env(state)}}
    finally:
        state = stack_mod.read_state() or state  # a test may have restarted a worker
        stack_mod.down()
        signal.signal(signal.SIGINT, sigint)
        if old is not None:
            os.environ["ACE_HOME"] = old
        for var in ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD"):
            os.environ.pop(var, None)
    assert stack_mod.read_state() is None
    for svc in ("prefect", "mlflow"):
        assert not stack_mod._alive(state[svc]["pid"])
    assert all(not stack_mod._alive(w["pid"]) for w in state["workers"])


@needs_postgres
def test_the_stack_is_locked_down_and_revives_a_dead_worker(stack):
    """PostgreSQL wants its password, the Prefect API and the MLflow server their credentials,
    browsers only Prefect's own origin; no secret is on a server's command line. Then a worker
    dies and ``up`` starts it again. (One test: on two xdist workers, two would start two stacks.)"""
    from ops import stack as stack_mod

    env, state = stack["env"], stack["state"]
    secrets_path = stack["home"] / "stack" / "secrets.json"
    assert secrets_path.stat().st_mode & 0o777 == 0o600
    psql = Path(state["pg"]["bin"]) / "psql"
    cmd = [str(psql), "-h", "127.0.0.1", "-p", str(state["pg"]["port"]), "-U", "postgres", "-w", "-tAc", "SELECT 1"]
    if os.geteuid() == 0:
        cmd = ["runuser", "-u", "postgres", "--", *cmd]
    no_password = subprocess.run(cmd, capture_output=True, text=True, env={k: v for k, v in os.environ.items()
                                                                            if k != "PGPASSWORD"})
    assert no_password.returncode != 0 and "password" in no_password.stderr
    api = env["PREFECT_API_URL"]
    assert httpx.post(f"{api}/flows/filter", json={}).status_code == 401
    assert httpx.post(f"{api}/flows/filter", json={}, auth=tuple(env["PREFECT_API_AUTH_STRING"].split(":", 1))
                      ).status_code == 200
    evil = httpx.options(f"{api}/flows/filter", headers={"Origin": "http://evil.example",
                                                          "Access-Control-Request-Method": "POST"})
    assert evil.headers.get("access-control-allow-origin") not in ("*", "http://evil.example")
    mlflow = env["MLFLOW_TRACKING_URI"] + "/api/2.0/mlflow/experiments/search?max_results=1"
    assert httpx.get(mlflow).status_code == 401
    assert httpx.get(mlflow, auth=("ace", "not-the-password")).status_code == 401
    right = (env["MLFLOW_TRACKING_USERNAME"], env["MLFLOW_TRACKING_PASSWORD"])
    assert httpx.get(mlflow, auth=right).status_code == 200
    # a password check that passed is cached (auth_cache_ttl_seconds): a wrong one is still refused after it
    assert httpx.get(mlflow, auth=("ace", "not-the-password")).status_code == 401
    assert httpx.get(mlflow, auth=right).status_code == 200
    for svc in ("mlflow", "prefect"):  # not on a command line
        cmdline = " ".join(Path(f"/proc/{state[svc]['pid']}/cmdline").read_text().split("\0"))
        assert not any(secret in cmdline for secret in stack_mod.secrets_().values())
    _a_dead_worker_is_started_again_by_up_and_the_servers_are_left_alone()


def _a_dead_worker_is_started_again_by_up_and_the_servers_are_left_alone() -> None:
    """``ace stack up`` on a stack whose worker died starts that one again under its name. (A
    sweep through the workers, a worker lost mid-cell and the cell finished by another: the
    multihost tests, tests/multihost/, on this same stack code with workers on other hosts.)"""
    from ops import stack as stack_mod

    before = stack_mod.read_state()
    victim = before["workers"][0]["name"]
    stack_mod.stop_worker(victim, hard=True)
    wait_until = time.time() + 30
    while time.time() < wait_until and stack_mod._alive(before["workers"][0]["pid"]):
        time.sleep(0.2)
    revived = stack_mod.up(n_workers=2)
    old = {w["name"]: w["pid"] for w in before["workers"]}
    new = {w["name"]: w["pid"] for w in revived["workers"]}
    assert set(new) == set(old) and new[victim] != old[victim]
    assert all(new[n] == old[n] for n in old if n != victim)
    assert all(stack_mod._alive(pid) for pid in new.values())
    assert (revived["prefect"]["pid"], revived["mlflow"]["pid"]) == (before["prefect"]["pid"], before["mlflow"]["pid"])
