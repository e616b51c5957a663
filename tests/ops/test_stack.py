"""The native scale-out stack, for real: PostgreSQL, the Prefect server on it, the MLflow
server on it, two process workers; a sweep's cells dispatched through the deployment."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import httpx
import pytest

pytestmark = [pytest.mark.flow, pytest.mark.slow]  # a PostgreSQL, a Prefect and an MLflow server, two workers

REPO = Path(__file__).resolve().parents[2]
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


def sweep_file(tmp: Path, name: str, seeds) -> Path:
    path = tmp / f"{name}.yaml"
    path.write_text(f"sweep:\n  name: {name}\n  profile: smoke\n  frameworks: [eps-lsr, c-lsr]\n  ratios: [0.5]\n"
                    f"  seeds: {list(seeds)}\n")
    return path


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
        yield {"home": home, "state": state, "env": {**os.environ, **stack_mod.client_env(state)}}
    finally:
        state = stack_mod.read_state() or state  # a test may have restarted a worker
        stack_mod.down()
        signal.signal(signal.SIGINT, sigint)
        if old is not None:
            os.environ["ACE_HOME"] = old
    assert stack_mod.read_state() is None
    for svc in ("prefect", "mlflow"):
        assert not stack_mod._alive(state[svc]["pid"])
    assert all(not stack_mod._alive(w["pid"]) for w in state["workers"])


def run_ace(args, env, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ops.cli", *args], env=env, cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def start_ace(args, env, logs: Path) -> subprocess.Popen:
    """``ace ARGS`` in the background (its own session), stdout and stderr to files under ``logs``."""
    logs.mkdir(parents=True, exist_ok=True)
    with open(logs / "stdout", "w") as out, open(logs / "stderr", "w") as err:
        return subprocess.Popen([sys.executable, "-m", "ops.cli", *args], env=env, cwd=REPO, stdout=out, stderr=err,
                                start_new_session=True)


def finish_ace(proc: subprocess.Popen, logs: Path, timeout=600) -> subprocess.CompletedProcess:
    """Wait for :func:`start_ace`'s process; its result as :func:`run_ace` gives it."""
    proc.wait(timeout=timeout)
    return subprocess.CompletedProcess(proc.args, proc.returncode, (logs / "stdout").read_text(),
                                       (logs / "stderr").read_text())


@pytest.fixture
def background():
    """Keeps a :func:`start_ace` process; kills what is left of it (its session) when the test ends."""
    procs: list[subprocess.Popen] = []

    def keep(proc: subprocess.Popen) -> subprocess.Popen:
        procs.append(proc)
        return proc

    yield keep
    for proc in procs:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except OSError:
                pass
            proc.wait()


def _auth(env) -> tuple[str, str]:
    user, _, password = env["PREFECT_API_AUTH_STRING"].partition(":")
    return user, password


def worker_events(api: str, env) -> list[tuple[str, str, str]]:
    """(event, worker, flow-run name) for every worker event the Prefect server recorded."""
    resp = httpx.post(f"{api}/events/filter", json={"filter": {"event": {"prefix": ["prefect.worker."]}},
                                                     "limit": 50}, auth=_auth(env))
    resp.raise_for_status()
    out = []
    for e in resp.json()["events"]:
        related = e.get("related", [])
        runs = [r["prefect.resource.name"] for r in related if r.get("prefect.resource.role") == "flow-run"]
        out += [(e["event"], e["resource"]["prefect.resource.name"], name) for name in runs]
    return out


def mlflow_client(env):
    from mlflow.tracking import MlflowClient

    return MlflowClient(env["MLFLOW_TRACKING_URI"])


@needs_postgres
def test_a_sweep_on_the_workers_survives_a_killed_worker_and_matches_the_embedded_run(stack, tmp_path, background):
    """Cells go to the two workers through the deployment; a worker killed mid-cell (and the sweep
    waiting on it) is started again by ``up``; the rerun finishes every cell once, on the MLflow
    server, with the numbers of the same sweep run embedded."""
    from ops import stack as stack_mod

    env = stack["env"]
    seeds = (0, 1)
    path = sweep_file(tmp_path, "stacked", seeds=seeds)

    # The same sweep embedded (no servers), for its numbers: it shares nothing with the stack's
    # run but the Prefect API (its own ACE_HOME and MLflow store), so it runs beside it.
    embedded_env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
    embedded_env.update(ACE_HOME=str(tmp_path / "embedded"), PREFECT_API_URL=os.environ.get("PREFECT_API_URL", ""))
    if not embedded_env["PREFECT_API_URL"]:  # the stack's Prefect API, with its credentials
        embedded_env["PREFECT_API_URL"] = env["PREFECT_API_URL"]
        embedded_env["PREFECT_API_AUTH_STRING"] = env["PREFECT_API_AUTH_STRING"]
    embedded_logs = tmp_path / "embedded-logs"
    embedded_proc = background(start_ace(["run", str(path), "--json"], embedded_env, embedded_logs))

    proc = subprocess.Popen([sys.executable, "-m", "ops.cli", "run", str(path), "--dispatch", "deployment"],
                            env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 240
    victim = None
    while time.time() < deadline and victim is None:
        for ev, worker, name in worker_events(env["PREFECT_API_URL"], env):
            if ev == "prefect.worker.submitted-flow-run" and name.startswith("stacked-"):
                victim = worker
                break
        time.sleep(0.5)
    assert victim is not None, "no cell reached a worker"
    before = {w["name"]: w["pid"] for w in stack_mod.read_state()["workers"]}
    stack_mod.stop_worker(victim, hard=True)  # the worker and the flow run it was running
    os.killpg(proc.pid, signal.SIGKILL)  # and the sweep waiting on it
    proc.wait()

    revived = {w["name"]: w["pid"] for w in stack_mod.up(n_workers=2)["workers"]}  # only the dead one restarts
    assert set(revived) == set(before) and revived[victim] != before[victim]
    assert all(revived[n] == before[n] for n in before if n != victim)
    assert all(stack_mod._alive(pid) for pid in revived.values())

    out = run_ace(["run", str(path), "--dispatch", "deployment", "--json"], env)
    assert out.returncode == 0, out.stderr[-3000:]
    summary = json.loads(out.stdout)

    # Prefect: every cell was a flow run of the cell deployment on one of the workers (the killed one again).
    events = [e for e in worker_events(env["PREFECT_API_URL"], env) if e[2].startswith("stacked-")]
    submitted = Counter(name for ev, _, name in events if ev == "prefect.worker.submitted-flow-run")
    assert set(submitted) == {f"stacked-{fw}__T50__seed{s}" for fw in ("eps-lsr", "c-lsr") for s in seeds}
    assert all(1 <= n <= 2 for n in submitted.values())
    workers = {w for _, w, _ in events}
    assert workers <= {"ace-worker-1", "ace-worker-2"} and workers

    # The killed worker's cell: its flow run was crashed (no heartbeats: the stack's automation; or
    # never started), and submitted once more; every other cell has its one flow run, found again by
    # its idempotency key when the sweep was run again, not duplicated.
    resp = httpx.post(f"{env['PREFECT_API_URL']}/flow_runs/filter", auth=_auth(env), json={"limit": 200})
    resp.raise_for_status()
    cell_deployment = httpx.get(f"{env['PREFECT_API_URL']}/deployments/name/ace-run/cell", auth=_auth(env)).json()
    runs: dict[str, list[dict]] = {}
    for r in resp.json():  # the cell deployment's runs, by the cell they ran (a flow run renames itself)
        if r["deployment_id"] == cell_deployment["id"] and r["parameters"]["cell"].startswith("stacked/"):
            runs.setdefault(r["parameters"]["cell"], []).append(r)
    assert set(runs) == {f"stacked/{fw}__T50__seed{s}" for fw in ("eps-lsr", "c-lsr") for s in seeds}
    for name, of_cell in runs.items():
        states = sorted(r["state"]["type"] for r in of_cell)
        assert states in (["COMPLETED"], ["COMPLETED", "CRASHED"]), (name, states)
    crashed = [r for of_cell in runs.values() for r in of_cell if r["state"]["type"] == "CRASHED"]
    assert len(crashed) == 1 and ("no heartbeat" in crashed[0]["state"]["message"]
                                  or "never started" in crashed[0]["state"]["message"]), crashed

    # MLflow server (on PostgreSQL): a child of the one parent per cell, each finished and logged once.
    c = mlflow_client(env)
    exp = c.get_experiment_by_name("ace-lsr-smoke")
    kids = c.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{summary['mlflow_run_id']}'")
    assert len(kids) == 2 * len(seeds) and all(r.info.status == "FINISHED" for r in kids)  # no duplicate runs
    assert all(r.data.tags["ace.worker"] in workers for r in kids)
    assert all(len(c.get_metric_history(r.info.run_id, "eval/pct_any")) == 1 for r in kids)
    local = c.download_artifacts(kids[0].info.run_id, "lsr/w_grid.json", str(tmp_path))
    assert "rows" in json.loads(Path(local).read_text())
    ledger = [json.loads(x) for x in (stack["home"] / "ledger.jsonl").read_text().splitlines()]
    keys = [(e["step"], e["key"]) for e in ledger]
    assert len(keys) == len(set(keys)), "a finished step ran twice"
    stacked = {r.info.run_name: r.data.metrics["eval/pct_any"] for r in kids}

    # The same sweep embedded (no servers), started above: the same numbers.
    out = finish_ace(embedded_proc, embedded_logs)
    assert out.returncode == 0, out.stderr[-3000:]
    from mlflow.tracking import MlflowClient

    ec = MlflowClient(f"sqlite:///{tmp_path / 'embedded' / 'mlflow.db'}")
    eexp = ec.get_experiment_by_name("ace-lsr-smoke")
    embedded = {r.info.run_name: r.data.metrics["eval/pct_any"] for r in ec.search_runs([eexp.experiment_id])
                if "seed" in r.data.tags}
    assert embedded == stacked


@needs_postgres
def test_the_stack_is_locked_down(stack):
    """PostgreSQL wants its password, the Prefect API its auth string, browsers only its own origin."""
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
    assert httpx.post(f"{api}/flows/filter", json={}, auth=_auth(env)).status_code == 200
    evil = httpx.options(f"{api}/flows/filter", headers={"Origin": "http://evil.example",
                                                          "Access-Control-Request-Method": "POST"})
    assert evil.headers.get("access-control-allow-origin") not in ("*", "http://evil.example")
    assert stack_mod.secrets_()["postgres"] not in " ".join(
        Path(f"/proc/{state['mlflow']['pid']}/cmdline").read_text().split("\0"))  # not on a command line
