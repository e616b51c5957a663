"""Against a real ``mlflow server`` on 127.0.0.1: a sweep's experiment, its parent run and its
children, their tags and the report artifacts are all served through MLflow's REST API (what the
UI and any other client read), not only through the Python client the platform writes with."""

import json
import os
import subprocess
import sys
import urllib.parse
import urllib.request

import pytest

from configs.loader import load_sweep
from tests.conftest import _free_port
from tests.flows.test_sweep import write_sweep


@pytest.fixture
def mlflow_server(tmp_path, monkeypatch, request):
    """A real ``mlflow server`` on a SQLite store; it boots while the session's Prefect API
    (``prefect_api``, asked for here, after the spawn) starts, when that has not started yet."""
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    log = open(tmp_path / "mlflow.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port),
                             "--backend-store-uri", f"sqlite:///{tmp_path / 'mlflow.db'}",
                             "--artifacts-destination", str(tmp_path / "artifacts"), "--workers", "1"],
                            stdout=log, stderr=subprocess.STDOUT,
                            # as the stack's server (ops/stack.py): no job runner and its 8 huey consumers,
                            # which run (about 40 CPU s here) for MLflow's server-side jobs this test never uses
                            env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"})
    try:
        request.getfixturevalue("prefect_api")
        from ops.stack import _wait_http

        _wait_http(f"{url}/health", "the test MLflow server", proc, tmp_path / "mlflow.log", timeout=120)
        monkeypatch.setenv("MLFLOW_TRACKING_URI", url)
        yield url
    finally:
        from ops.session import stop_process

        stop_process(proc)
        log.close()


def rest(url: str, endpoint: str, body: dict | None = None, **query) -> dict:
    full = f"{url}/api/2.0/mlflow/{endpoint}" + (f"?{urllib.parse.urlencode(query)}" if query else "")
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(full, data=data, headers={"Content-Type": "application/json"},
                                 method="POST" if data else "GET")
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


@pytest.mark.slow
def test_a_sweep_s_runs_tags_and_report_are_served_by_an_mlflow_server(ace_home, tmp_path, mlflow_server):
    # (mlflow_server asks for prefect_api itself: named here, the session's server would start first, alone)
    from flows.sweep import ace_sweep

    sweep, cells = load_sweep(write_sweep(tmp_path, "served", ["eps-lsr", "c-lsr"], profile="smoke"))
    summary = ace_sweep(sweep)

    exp = rest(mlflow_server, "experiments/get-by-name", experiment_name=cells[0].mlflow.experiment)["experiment"]
    runs = rest(mlflow_server, "runs/search", {"experiment_ids": [exp["experiment_id"]], "max_results": 100})["runs"]
    tags = {r["info"]["run_id"]: {t["key"]: t["value"] for t in r["data"].get("tags", [])} for r in runs}
    parent = summary["mlflow_run_id"]
    assert tags[parent]["ace.sweep"] == "served" and "mlflow.parentRunId" not in tags[parent]
    kids = {rid: t for rid, t in tags.items() if t.get("mlflow.parentRunId") == parent}
    assert sorted(t["framework"] for t in kids.values()) == ["c-lsr", "eps-lsr"]
    assert all(t["ace.sweep"] == "served" and t["profile"] == "smoke" for t in kids.values())
    status = {r["info"]["run_id"]: r["info"]["status"] for r in runs}
    assert all(status[rid] == "FINISHED" for rid in [parent, *kids])
    kid = next(iter(kids))
    metrics = {m["key"] for r in runs if r["info"]["run_id"] == kid for m in r["data"]["metrics"]}
    assert {"eval/pct_any", "eval/pct_any_strict", "eval_val/pct_any"} <= metrics

    listed = rest(mlflow_server, "artifacts/list", run_id=parent, path="report")
    assert {"report/report.md", "report/comparison.csv", "report/runs.csv"} <= {f["path"] for f in listed["files"]}
    report_url = (f"{mlflow_server}/get-artifact?" +
                  urllib.parse.urlencode({"path": "report/report.md", "run_uuid": parent}))
    with urllib.request.urlopen(report_url, timeout=30) as r:
        assert "# Sweep served: reproduced vs published" in r.read().decode()
    lsr = rest(mlflow_server, "artifacts/list", run_id=kid, path="lsr")
    assert {"lsr/w_grid.json", "lsr/plans.png"} <= {f["path"] for f in lsr["files"]}
