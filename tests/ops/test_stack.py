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
def test_the_stack_is_locked_down_defers_a_waiting_cell_and_revives_a_dead_worker(stack, tmp_path):
    """PostgreSQL wants its password, the Prefect API and the MLflow server their credentials,
    browsers only Prefect's own origin; no secret is on a server's command line. A sweep's cell
    at a step another process computes gives its worker to the next cell. Then a worker dies and
    ``up`` starts it again. (One test: on two xdist workers, two would start two stacks.)"""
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
    _a_cell_at_a_busy_step_gives_its_worker_to_the_next_cell(env, tmp_path)
    _a_dead_worker_is_started_again_by_up_and_the_servers_are_left_alone()


HOLDER = """
import sys
from configs.loader import load_sweep
from flows import ledger
from flows.sweep_plan import plan_sweep
from flows.work_pool import pool_capacity

sweep, _ = load_sweep(sys.argv[1], [])
(key,) = {p.key for p in plan_sweep(sweep).steps if p.step == "train_mm" and p.cell.endswith("seed0")}
print(pool_capacity(), flush=True)
with ledger.key_lock(f"train_mm-{key}"):  # as another host computing seed 0's MM
    print("held", flush=True)
    sys.stdin.readline()
"""


def _a_cell_at_a_busy_step_gives_its_worker_to_the_next_cell(env: dict, tmp_path: Path) -> None:
    """Two cells, one slot (``max_concurrency: 1``). Another process holds seed 0's MM step (its
    dataset computed before, so the plan knows the step's key): seed 0's flow run ends Deferred
    instead of holding the worker, seed 1 runs to the end meanwhile, and seed 0 is submitted again
    once the step is free. The sweep ends with both cells, each MM trained once, one MLflow run each."""
    import json
    import sys

    from flows.ledger import read_ledger

    sweep = tmp_path / "defer.yaml"
    sweep.write_text("sweep:\n  name: defer\n  profile: toy\n  frameworks: [eps-lsr]\n  ratios: [0.5]\n"
                     "  seeds: [0, 1]\n  max_concurrency: 1\n")
    data = subprocess.run([sys.executable, "-m", "ops.cli", "run", "toy", "--set", "framework=dataset"], env=env,
                          capture_output=True, text=True, timeout=300)
    assert data.returncode == 0, data.stderr[-3000:]
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(sweep)], env=env, stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    client = None
    try:
        assert holder.stdout.readline().strip() == "2"  # the pool's capacity: its two online workers
        assert holder.stdout.readline().strip() == "held"
        client = subprocess.Popen([sys.executable, "-m", "ops.cli", "run", str(sweep), "--dispatch", "deployment",
                                   "--json"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        runs = _wait_for(lambda r: [x["state_name"] for x in r.get("seed0", [])] == ["Deferred"]
                         and [x["state_name"] for x in r.get("seed1", [])] == ["Completed"], env)
        assert holder.poll() is None  # seed 1 ran to its end while seed 0's step was still held
        deferred = runs["seed0"][0]
        assert "train_mm-" in deferred["state"]["message"]  # the lock it waits for, named
        sweep_process = f"{socket.gethostname()}:{client.pid}"  # the one that submits it again
        assert deferred["parameters"]["resubmitter"] == sweep_process
        assert _running_mlflow_run_tags(env, "eps-lsr__T50__seed0")["ace.process"] == sweep_process
        assert deferred["end_time"] < runs["seed1"][0]["start_time"]  # its worker freed before seed 1 began
        holder.stdin.write("done\n")
        holder.stdin.flush()
        out, err = client.communicate(timeout=300)
        assert client.returncode == 0, err[-4000:]
    finally:
        for proc in (holder, client):
            if proc is not None and proc.poll() is None:
                proc.kill()
    summary = json.loads(out)
    assert not summary["failed"] and summary["cells"] == 2
    runs = _flow_runs(env)
    assert [x["state_name"] for x in runs["seed0"]] == ["Deferred", "Completed"]
    assert [x["state_name"] for x in runs["seed1"]] == ["Completed"]
    trained = [e for e in read_ledger() if e["step"] == "train_mm"]
    assert sorted(e["cell"] for e in trained) == ["defer/eps-lsr__T50__seed0", "defer/eps-lsr__T50__seed1"]


def _running_mlflow_run_tags(env: dict, run_name_part: str) -> dict[str, str]:
    """The tags of the stack's one running MLflow run whose name holds ``run_name_part``."""
    api, auth = env["MLFLOW_TRACKING_URI"] + "/api/2.0/mlflow", (env["MLFLOW_TRACKING_USERNAME"],
                                                                   env["MLFLOW_TRACKING_PASSWORD"])
    exps = [e["experiment_id"] for e in httpx.get(f"{api}/experiments/search?max_results=100", auth=auth).json()
            ["experiments"]]
    found = httpx.post(f"{api}/runs/search", json={"experiment_ids": exps, "max_results": 100,
                                                     "filter": "attributes.status = 'RUNNING'"}, auth=auth).json()
    (run,) = [r for r in found.get("runs", []) if run_name_part in r["info"]["run_name"]]
    return {t["key"]: t["value"] for t in run["data"].get("tags", [])}


def _flow_runs(env: dict) -> dict[str, list[dict]]:
    """The cell deployment's flow runs of the ``defer`` sweep, by seed, oldest first."""
    api, auth = env["PREFECT_API_URL"], tuple(env["PREFECT_API_AUTH_STRING"].split(":", 1))
    dep = httpx.get(f"{api}/deployments/name/ace-run/cell", auth=auth).json()
    resp = httpx.post(f"{api}/flow_runs/filter", auth=auth, json={"limit": 50})
    resp.raise_for_status()
    out: dict[str, list[dict]] = {}
    for r in sorted(resp.json(), key=lambda r: r["created"]):
        if r["deployment_id"] == dep["id"] and r["parameters"]["cell"].startswith("defer/"):
            out.setdefault(r["parameters"]["cell"].rsplit("__", 1)[1], []).append(r)
    return out


def _wait_for(condition, env: dict, timeout: float = 300) -> dict[str, list[dict]]:
    deadline = time.time() + timeout
    while time.time() < deadline:
        runs = _flow_runs(env)
        if condition(runs):
            return runs
        time.sleep(1)
    states = {k: [x["state_name"] for x in v] for k, v in _flow_runs(env).items()}
    raise AssertionError(f"timed out; flow runs: {states}")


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
