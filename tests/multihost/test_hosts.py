"""Several machines, for real: hosts A, B and C (network namespaces with their own address, host
name, ACE_HOME and checkout copy) share the bucket, the lock service, the Prefect server and the
MLflow server, reached by name and with credentials (tests/multihost/conftest.py).

One scenario, in the order a team meets it (one test, since every part needs the 40 s of
services and workers, and the 90 s a dead worker takes to show Crashed are spent on the others):

- (b) a sweep of two cells that share an MM, dispatched from A, runs one cell on A's worker and
  one on B's at once; the MM is trained exactly once;
- (f) a host whose S3 key, lock-service password or Prefect credentials are wrong, or whose
  Prefect API is unreachable, stops with one ``error:`` line naming it; nothing is lost;
- (c) a sweep's two cells run on A and on B; B's network is cut while it holds a step's lock,
  and A's worker gets SIGTERM (its step stops within 10 s; a worker starts again on A): both
  runs show Crashed within 3 minutes, the sweep submits them again, A finishes both, the lock B
  held is free within 60 s, one MLflow run per cell and one point per metric;
- meanwhile, on C: (a) the first sweep again into a fresh MLflow experiment executes no step and
  logs bit-equal metrics; (d) ``ace plan`` from a third home sees every step cached; (e) an
  artifact cut short in the bucket is detected by C's cold cache and healed (its step alone
  recomputes it), and a warm rerun sends no GET for an artifact C holds.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.multihost.cluster import start_worker, wait_for

pytestmark = [pytest.mark.multihost, pytest.mark.slow]

CUT_SILENCE_LIMIT_S = 180  # the "Crashed within 3 minutes"
LOCK_RELEASE_LIMIT_S = 60
SIGTERM_LIMIT_S = 10  # a worker told to stop stops its step within this


def sweep_file(folder: Path, name: str, frameworks: list[str], seeds: list[int]) -> Path:
    path = folder / f"{name}.yaml"
    path.write_text(f"sweep:\n  name: {name}\n  profile: toy\n  frameworks: {frameworks}\n  ratios: [0.5]\n"
                    f"  seeds: {seeds}\n")
    return path


def ledger() -> list[dict]:
    from flows.ledger import read_ledger

    return read_ledger()  # the bucket's (the test process has the cluster's storage settings)


def records() -> list[dict]:
    from storage import settings

    backend = settings.backend("records")
    return [json.loads(backend.read(k)) for k in backend.keys("") if k.endswith(".json")]


def mlflow(cluster):
    from mlflow.tracking import MlflowClient

    return MlflowClient(cluster["mlflow"])


def child_metrics(cluster, experiment: str) -> dict[str, dict[str, float]]:
    c = mlflow(cluster)
    exp = c.get_experiment_by_name(experiment)
    assert exp is not None, experiment
    runs = [r for r in c.search_runs([exp.experiment_id]) if "mlflow.parentRunId" in r.data.tags]
    return {r.info.run_name: {k: v for k, v in r.data.metrics.items() if "seconds" not in k} for r in runs}


def flow_runs_of(cluster, cell_prefix: str) -> dict[str, list[dict]]:
    import httpx

    api, auth = cluster["api"], cluster["auth"]
    dep = httpx.get(f"{api}/deployments/name/ace-run/cell", auth=auth).json()
    resp = httpx.post(f"{api}/flow_runs/filter", auth=auth, json={"limit": 200})
    resp.raise_for_status()
    out: dict[str, list[dict]] = {}
    for r in resp.json():
        if r["deployment_id"] == dep["id"] and r["parameters"]["cell"].startswith(cell_prefix):
            out.setdefault(r["parameters"]["cell"], []).append(r)
    return out


def advisory_holders(cluster) -> list[str]:
    """The application names (``ace-lock HOST:PID``) of the connections holding an advisory lock."""
    import psycopg2

    pg = cluster["pg"]
    with psycopg2.connect(host="127.0.0.1", port=pg["port"], user="postgres", password=cluster["pg_password"],
                          dbname="postgres", connect_timeout=5) as conn, conn.cursor() as cur:
        cur.execute("SELECT a.application_name FROM pg_locks l JOIN pg_stat_activity a ON a.pid = l.pid "
                    "WHERE l.locktype = 'advisory' AND l.granted")
        return [row[0] for row in cur.fetchall()]


def moto_gets(cluster, address: str, part: str) -> int:
    """GET requests from ``address`` for keys containing ``part``, in the S3 server's request log."""
    log = Path(cluster["s3"]["log"]).read_text().splitlines()
    return sum(1 for line in log if line.startswith(f"{address} ") and '"GET /' in line and part in line)


def test_hosts_share_steps_survive_a_cut_host_and_fail_clearly(cluster, tmp_path, monkeypatch):
    hosts, workers = cluster["hosts"], cluster["workers"]
    a, b, c = hosts["host-a"], hosts["host-b"], hosts["host-c"]
    monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", a.env["MLFLOW_TRACKING_USERNAME"])
    monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", a.env["MLFLOW_TRACKING_PASSWORD"])

    # Each host imports its own copy of the checkout, and sees itself under its own name.
    where = a.python("import socket, flows; print(socket.gethostname(), flows.__file__)")
    assert where.returncode == 0, where.stderr
    assert where.stdout.split() == ["host-a", str(a.checkout / "flows" / "__init__.py")]

    # (b) two cells sharing an MM, on A's and B's workers at once: the MM is trained once.
    shared = sweep_file(tmp_path, "shared", ["eps-lsr", "c-lsr"], [0])
    out = a.ace("run", str(shared), "--dispatch", "deployment", "--json", timeout=420)
    assert out.returncode == 0, out.stderr[-4000:]
    assert not json.loads(out.stdout)["failed"]
    executed = ledger()
    assert [e["step"] for e in executed].count("train_mm") == 1
    assert {e["host"] for e in executed} == {"host-a", "host-b"}  # both hosts computed steps
    by_host = {r["computed_by"]["host"]: r["computed_by"]["source"] for r in records()}
    assert by_host == {"host-a": str(a.checkout), "host-b": str(b.checkout)}
    runs = flow_runs_of(cluster, "shared/")
    assert len(runs) == 2 and all([r["state"]["type"] for r in rs] == ["COMPLETED"] for rs in runs.values())
    from storage import settings

    assert "reports/shared/report.md" in settings.backend("state").keys("reports/shared")  # beside the steps
    first_metrics = child_metrics(cluster, "ace-lsr-toy")
    assert len(first_metrics) == 2 and all(m["eval/pct_any"] >= 50 for m in first_metrics.values())

    # (f) wrong credentials or an unreachable service: one error line naming it, before any work.
    keys_before = len(records())
    bad = {
        "S3 storage": {"AWS_SECRET_ACCESS_KEY": "not-the-secret"},
        "the lock service": {"PGPASSWORD": "not-the-password"},
        "Prefect API": {"PREFECT_API_AUTH_STRING": "ace:not-the-password"},
        "Prefect API at http://ace-services:1/api": {"PREFECT_API_URL": "http://ace-services:1/api"},
    }
    procs = {what: c.start([sys.executable, "-m", "ops.cli", "run", str(shared)], tmp_path / f"bad-{i}.log",
                           ACE_HOME=str(tmp_path / f"bad-{i}"), **env)
             for i, (what, env) in enumerate(bad.items())}
    for i, (what, proc) in enumerate(procs.items()):
        assert proc.wait(timeout=120) != 0
        err = Path(f"{tmp_path / f'bad-{i}.log'}.err").read_text()
        lines = [x for x in err.splitlines() if x.startswith("error:")]
        assert len(lines) == 1 and what in lines[0], (what, err[-2000:])
        assert "not-the-" not in lines[0]  # no secret in the message
    assert len(records()) == keys_before  # nothing lost, nothing half-made

    # (c) a sweep of two cells, from C: one runs on A, one on B. B's cable is pulled while it
    # holds a step's lock, and A's worker is sent SIGTERM (its step stops within 10 s; a worker
    # is started again on A). Both cells are resumable: the sweep finishes them on A.
    lost = sweep_file(tmp_path, "lost", ["eps-lsr"], [1, 2])
    client = c.start([sys.executable, "-m", "ops.cli", "run", str(lost), "--dispatch", "deployment", "--json"],
                     tmp_path / "lost-client.log")
    wait_for("a step's lock held on A and on B at once",
             lambda: {h.split(":")[0] for h in advisory_holders(cluster)} >= {"ace-lock host-a", "ace-lock host-b"},
             240, 0.2)
    b.cut()
    cut_at = time.time()
    os.kill(workers["host-a"].pid, signal.SIGTERM)
    wait_for("host A's processes gone after SIGTERM", lambda: not a.pids(), 30, 0.2)
    assert time.time() - cut_at <= SIGTERM_LIMIT_S
    assert not any(h.startswith("ace-lock host-a:") for h in advisory_holders(cluster))
    start_worker(a, cluster["logs"])
    released: list[float] = []

    def watch_lock() -> None:
        while time.time() - cut_at < 300:
            if not any(h.startswith("ace-lock host-b:") for h in advisory_holders(cluster)):
                released.append(time.time() - cut_at)
                return
            time.sleep(0.5)

    watcher = threading.Thread(target=watch_lock, daemon=True)
    watcher.start()

    # (a) meanwhile: the first sweep again, by C (a cold home), into a fresh MLflow experiment.
    n_before = len(ledger())
    out = c.ace("run", str(shared), "--set", "mlflow.experiment=second-host", "--json")
    assert out.returncode == 0, out.stderr[-4000:]
    again = [e for e in ledger()[n_before:] if e["host"] == "host-c"]
    assert again == [] or all(e["step"] in _logging_steps() for e in again), again
    assert child_metrics(cluster, "second-host") == first_metrics  # bit-equal

    # (d) a third home plans the first sweep: every step cached.
    out = c.ace("plan", str(shared), ACE_HOME=str(tmp_path / "planner"))
    assert out.returncode == 0, out.stderr[-3000:]
    statuses = [row.split("|")[3].strip() for row in out.stdout.splitlines() if row.startswith("| shared/")]
    assert len(statuses) > 10 and set(statuses) == {"cached"}, out.stdout[-3000:]
    assert "\n0 step executions to compute of" in out.stdout

    # (e) an artifact cut short in the bucket, read by C with a cold cache: detected, its step
    # alone recomputes it (the same bytes), and a warm rerun sends no GET for what C holds.
    import boto3

    from flows.artifacts import ArtifactRef, ArtifactStore

    rec = next(r for r in records() if r["step"] == "encode_latents" and r["cell"].startswith("shared/"))
    ref = ArtifactRef(**rec["outputs"][0])
    s3 = boto3.client("s3", endpoint_url=cluster["s3"]["endpoint"], region_name="us-east-1",
                      aws_access_key_id=cluster["s3"]["AWS_ACCESS_KEY_ID"],
                      aws_secret_access_key=cluster["s3"]["AWS_SECRET_ACCESS_KEY"])
    key = f"ace/artifacts/{ArtifactStore.key(ref)}"
    body = s3.get_object(Bucket=cluster["s3"]["bucket"], Key=key)["Body"].read()
    s3.put_object(Bucket=cluster["s3"]["bucket"], Key=key, Body=body[: len(body) // 2])
    cold = str(tmp_path / "cold")
    n_before = len(ledger())
    out = c.ace("run", str(shared), "--set", "mlflow.experiment=second-host", "--json", ACE_HOME=cold)
    assert out.returncode == 0, out.stderr[-4000:]
    healed = {e["step"] for e in ledger()[n_before:] if e["host"] == "host-c"} - _logging_steps()
    assert healed == {"encode_latents"}, healed
    assert s3.head_object(Bucket=cluster["s3"]["bucket"], Key=key)["ContentLength"] == ref.size
    gets = moto_gets(cluster, c.address, "/artifacts/objects/")
    out = c.ace("run", str(shared), "--set", "mlflow.experiment=second-host", "--json", ACE_HOME=cold)
    assert out.returncode == 0, out.stderr[-4000:]
    assert moto_gets(cluster, c.address, "/artifacts/objects/") == gets  # every artifact it needed was held

    # (c) again: both runs Crashed within 3 minutes, A finished both cells, B's lock freed within 60 s.
    assert client.wait(timeout=480) == 0, Path(f"{tmp_path / 'lost-client.log'}.err").read_text()[-4000:]
    watcher.join(timeout=5)
    assert released and released[0] <= LOCK_RELEASE_LIMIT_S, released
    runs = flow_runs_of(cluster, "lost/")
    assert len(runs) == 2
    from datetime import datetime

    for of_cell in runs.values():
        states = {r["state"]["type"]: r for r in of_cell}
        assert sorted(states) == ["COMPLETED", "CRASHED"], [r["state"] for r in of_cell]
        crashed = states["CRASHED"]["state"]
        assert "no heartbeat" in crashed["message"]
        assert datetime.fromisoformat(crashed["timestamp"]).timestamp() - cut_at <= CUT_SILENCE_LIMIT_S
    parent = json.loads((tmp_path / "lost-client.log").read_text())["mlflow_run_id"]
    ml = mlflow(cluster)
    kids = ml.search_runs([ml.get_experiment_by_name("ace-lsr-toy").experiment_id],
                          f"tags.mlflow.parentRunId = '{parent}'")
    assert len(kids) == 2 and all(k.info.status == "FINISHED" for k in kids)  # one MLflow run per cell
    assert all(k.data.tags["ace.worker"] == "worker-a" for k in kids)
    assert all(len(ml.get_metric_history(k.info.run_id, m)) == 1 for k in kids for m in k.data.metrics
               if m.startswith("eval/"))

def _logging_steps() -> set[str]:
    from flows import execution, tasks

    return {s.name for module in (tasks, execution) for s in vars(module).values()
            if getattr(s, "logs_to_tracking", False)}
