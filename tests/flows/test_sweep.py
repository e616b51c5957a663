"""Sweeps end to end through a real Prefect API server and an embedded MLflow store:
fan-out, shared steps, resume after a failing step, plan, report, serve (SIGKILLs and resume:
test_reliability.py)."""

import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pandas as pd
import pytest

from configs.loader import ConfigError, load_sweep
from flows import tracking
from flows.ledger import read_ledger

pytestmark = pytest.mark.flow

REPO = Path(__file__).resolve().parents[2]


def write_sweep(tmp_path: Path, name: str, frameworks, seeds=(0,), ratios=(0.5,), extra: str = "",
                profile: str = "toy") -> Path:
    """A sweep file; on the toy profile by default, whose plans succeed (the scores compared are real)."""
    path = tmp_path / f"{name}.yaml"
    path.write_text(f"sweep:\n  name: {name}\n  profile: {profile}\n  frameworks: {list(frameworks)}\n"
                    f"  ratios: {list(ratios)}\n  seeds: {list(seeds)}\n{extra}")
    return path


def runs_of(experiment: str) -> list:
    c = tracking.client()
    exp = c.get_experiment_by_name(experiment)
    return c.search_runs([exp.experiment_id], max_results=1000) if exp else []


def cell_scores(parent: str) -> dict[str, float]:
    c = tracking.client()
    exp = c.get_run(parent).info.experiment_id
    kids = c.search_runs([exp], f"tags.mlflow.parentRunId = '{parent}'")
    return {r.info.run_name: r.data.metrics["eval/pct_any"] for r in kids}


def test_cells_start_round_robin_over_ratio_and_seed(tmp_path):
    from flows.sweep import interleave

    _, cells = load_sweep(write_sweep(tmp_path, "order", ["eps-lsr", "a-lsr", "ace-lsr"], seeds=(0, 1),
                                      ratios=(0.5, 1.0)))
    order = [(c.framework, c.ratio, c.seed) for c in interleave(cells)]
    assert sorted(order) == sorted((c.framework, c.ratio, c.seed) for c in cells)
    # the first four cells need four different first MMs; each lane keeps the sweep's order
    assert order[:4] == [("eps-lsr", 0.5, 0), ("eps-lsr", 1.0, 0), ("eps-lsr", 0.5, 1), ("eps-lsr", 1.0, 1)]
    lane = [fw for fw, r, s in order if (r, s) == (1.0, 1)]
    assert lane == ["eps-lsr", "a-lsr", "ace-lsr"]
    assert interleave([]) == []


def test_local_cells_at_once_are_the_cores_share_plus_a_spare_capped_by_the_cells(tmp_path, monkeypatch):
    from flows import sweep as sweep_mod

    sweep, cells = load_sweep(write_sweep(tmp_path, "c", ["eps-lsr", "a-lsr", "ace-lsr"], seeds=(0, 1, 2)))
    monkeypatch.setattr(sweep_mod.os, "cpu_count", lambda: 2)
    assert sweep_mod.concurrency(sweep, cells) == 3  # 2 cores at 1 thread each, and the spare cell
    assert sweep_mod.concurrency(sweep, cells[:2]) == 2  # never more than the cells
    monkeypatch.setattr(sweep_mod.os, "cpu_count", lambda: 16)
    assert sweep_mod.concurrency(sweep, cells) == 9  # all nine cells
    four = [c.model_copy(update={"compute": c.compute.model_copy(update={"threads": 4})}) for c in cells]
    assert sweep_mod.concurrency(sweep, four) == 5  # 16 // 4, and the spare
    monkeypatch.setattr(sweep_mod.os, "cpu_count", lambda: 2)
    assert sweep_mod.concurrency(sweep, four) == 1  # fewer cores than a cell's threads: one cell
    assert sweep_mod.concurrency(sweep.model_copy(update={"max_concurrency": 2}), cells) == 2  # set: as set


def test_sweep_configs_load_and_reject_bad_cells(tmp_path):
    sweep, cells = load_sweep("experiments/table1")
    assert len(cells) == 21 and {c.framework for c in cells} == set(sweep.frameworks)
    assert all(c.ratio == 0.5 for c in cells) and sorted({c.seed for c in cells}) == [0, 1, 2]
    _, cells = load_sweep("ratio_sweep")  # a sweep is also found by its bare name
    assert len(cells) == 2 * 7 * 3
    bad = write_sweep(tmp_path, "bad", ["eps-lsr"], ratios=(0.5, 0.33))
    with pytest.raises(ConfigError, match=r"(?s)cell eps-lsr ratio 0.33 seed 0: .*ratio: 0.33 is not one of"):
        load_sweep(bad)
    typo = write_sweep(tmp_path, "typo", ["eps-lsr", "acee-lsr"])
    with pytest.raises(ConfigError, match="frameworks"):
        load_sweep(typo)


@pytest.mark.slow
def test_sweep_resumes_after_a_failing_step(prefect_api, ace_home, tmp_path, monkeypatch):
    from flows.sweep import SweepFailed, ace_sweep
    from flows.sweep_plan import plan_sweep

    path = write_sweep(tmp_path, "resume", ["eps-lsr", "c-lsr", "e-lsr"], extra="  max_concurrency: 2\n")
    sweep, cells = load_sweep(path)
    plan = plan_sweep(sweep)
    planned = Counter(p.step for p in plan.to_compute())

    monkeypatch.setenv("ACE_FAIL_STEP", "explore_data")
    with pytest.raises(SweepFailed, match=r"(?s)1 of 3 cells failed.*resume/e-lsr__T50__seed0: step explore_data: "
                       r"InjectedFailure"):
        ace_sweep(sweep)
    first = read_ledger()
    executed_first = Counter(e["step"] for e in first)
    assert executed_first["explore_data"] == 0 and executed_first["train_mm"] == 1  # shared by all three
    exp = cells[0].mlflow.experiment
    assert len(runs_of(exp)) == 4  # parent + 3 cells
    parent = next(r for r in runs_of(exp) if r.info.run_name == "sweep__resume")
    assert parent.info.status == "FAILED"

    # The plan now says exactly what the resumed run will do, and why.
    plan = plan_sweep(sweep)
    todo = plan.to_compute()
    assert {p.cell for p in todo} == {"resume/e-lsr__T50__seed0"}
    assert [p.step for p in todo][:1] == ["explore_data"]
    reasons = {p.step: p.reason for p in todo}
    assert reasons["explore_data"] == "did not finish last time (failed or interrupted)"
    assert reasons["encode_latents"] == "upstream recomputes"

    monkeypatch.delenv("ACE_FAIL_STEP")
    summary = ace_sweep(sweep)
    resumed = Counter(e["step"] for e in read_ledger()[len(first):])
    assert resumed == Counter(p.step for p in todo)  # what the plan said, nothing else
    assert resumed["explore_data"] == 1 and resumed["train_mm"] == 0 and resumed["evaluate_roadmaps"] == 1
    # every step the first plan listed ran exactly once over the two attempts
    assert Counter(e["step"] for e in read_ledger()) == planned
    assert summary["sweep/steps_executed"] == sum(resumed.values())
    assert summary["sweep/steps_naive"] > summary["sweep/steps_executed"]
    runs = runs_of(exp)
    assert len(runs) == 4 and all(r.info.status == "FINISHED" for r in runs)
    c = tracking.client()
    for r in runs:
        if r.info.run_name != "sweep__resume":
            assert len(c.get_metric_history(r.info.run_id, "eval/pct_any")) == 1
            assert r.data.tags["mlflow.parentRunId"] == parent.info.run_id
            assert r.data.tags["ace.git_commit"] and r.data.tags["framework"] in ("eps-lsr", "c-lsr", "e-lsr")
    # one point per attempt for the sweep's own counts
    assert len(c.get_metric_history(parent.info.run_id, "sweep/steps_executed")) == 2

    # The same numbers as an uninterrupted run (in a fresh home).
    resumed_scores = cell_scores(parent.info.run_id)
    assert min(resumed_scores.values()) >= 80, resumed_scores  # real plans, not zeros
    monkeypatch.setenv("ACE_HOME", str(tmp_path / "fresh"))
    fresh = ace_sweep(sweep)
    assert cell_scores(fresh["mlflow_run_id"]) == resumed_scores

    # The report's numbers are the aggregate of the child runs.
    comp = pd.read_csv(fresh["report"]["csv"])
    any_rows = comp[comp["key"] == "eval/pct_any"].set_index("framework")["mean"]
    by_fw = {name.split("__")[0]: v for name, v in resumed_scores.items()}
    assert any_rows.to_dict() == pytest.approx(by_fw)
    assert "## Every number beside the published one" in Path(fresh["report"]["markdown"]).read_text()


@pytest.mark.slow
def test_concurrent_cells_execute_each_shared_step_once(prefect_api, ace_home, tmp_path):
    from flows.sweep import ace_sweep

    sweep, cells = load_sweep(write_sweep(tmp_path, "concurrent", ["eps-lsr", "c-lsr", "eb-lsr", "e-lsr"],
                                      extra="  max_concurrency: 4\n"))
    summary = ace_sweep(sweep)
    ledger = read_ledger()
    keys = [(e["step"], e["key"]) for e in ledger]
    assert len(keys) == len(set(keys))  # no key executed twice, though four cells asked at once
    steps = Counter(e["step"] for e in ledger)
    assert steps["generate_dataset"] == 1 and steps["train_mm"] == 1 and steps["train_sm"] == 1
    assert summary["sweep/steps_executed"] == len(ledger)
    assert summary["sweep/steps_naive"] == summary["sweep/steps_executed"] + summary["sweep/steps_cached"]
    m = tracking.client().get_run(summary["mlflow_run_id"]).data.metrics
    assert m["sweep/steps_naive"] == summary["sweep/steps_naive"] and m["sweep/cells"] == 4
    # A second pass is all cache: every cell reported as fully cached, nothing executed; the
    # cells are up to date, so none is even started (no step call), yet the naive count holds.
    from storage import settings

    calls_before = len(read_ledger(settings.calls_ledger_path()))
    again = ace_sweep(sweep)
    assert again["sweep/steps_executed"] == 0 and again["sweep/cells_cached"] == 4
    assert len(read_ledger()) == len(ledger)
    assert len(read_ledger(settings.calls_ledger_path())) == calls_before
    assert again["sweep/steps_naive"] == summary["sweep/steps_naive"]
    assert again["failed"] == {} and len(runs_of(cells[0].mlflow.experiment)) == 5  # no new runs
    # The UI keeps the last real execution's counts; the cached attempt has its own history.
    c = tracking.client()
    after = c.get_run(summary["mlflow_run_id"]).data.metrics
    assert after["sweep/steps_executed"] == summary["sweep/steps_executed"] > 0
    history = c.get_metric_history(summary["mlflow_run_id"], "sweep/steps_executed_this_attempt")
    assert [h.value for h in sorted(history, key=lambda h: h.step)] == [summary["sweep/steps_executed"], 0]
    kids = [r for r in runs_of(cells[0].mlflow.experiment) if "seed" in r.data.tags]
    assert {r.data.tags["ace.sweep"] for r in kids} == {"concurrent"}
    assert all(r.data.tags["profile"] == "toy" for r in kids)
    assert all(r.data.metrics["eval/pct_any"] > 0 for r in kids)


def _env(ace_home: Path, api: str) -> dict:
    return {**os.environ, "ACE_HOME": str(ace_home), "PREFECT_API_URL": api, "PYTHONUNBUFFERED": "1"}


@pytest.mark.slow
def test_scheduled_sweep_runs_through_a_deployment(prefect_api, ace_home, tmp_path):
    from prefect.deployments import run_deployment

    from flows.sweep import ace_sweep

    path = write_sweep(tmp_path, "nightly", ["eps-lsr"])
    sweep, _ = load_sweep(path)
    ace_sweep(sweep)  # everything cached before the scheduled run
    env = {**_env(ace_home, prefect_api), "PREFECT_RUNNER_POLL_FREQUENCY": "1"}
    serve_log = open(tmp_path / "serve.log", "w")
    serve = subprocess.Popen([sys.executable, "-m", "ops.cli", "serve", str(path), "--cron", "0 3 * * *",
                              "--name", "nightly-test"], env=env, cwd=REPO, stdout=serve_log,
                             stderr=subprocess.STDOUT, start_new_session=True)
    try:
        from prefect import get_client

        # Wait for serve to register the deployment, then start exactly one run of it (retrying
        # run_deployment itself could start a second run when a call fails after creating one).
        deployment = None
        deadline = time.time() + 120
        while deployment is None and time.time() < deadline:
            try:
                with get_client(sync_client=True) as client:
                    deployment = client.read_deployment_by_name("ace-sweep/nightly-test")
            except Exception:  # noqa: BLE001 - not registered yet
                time.sleep(1)
        assert deployment is not None, "the deployment never appeared"
        run = run_deployment("ace-sweep/nightly-test", timeout=0)

        deadline = time.time() + 240
        state = None
        while time.time() < deadline:
            with get_client(sync_client=True) as client:
                state = client.read_flow_run(run.id).state
            if state.is_final():
                break
            time.sleep(1)
        assert state is not None and state.is_completed(), (tmp_path / "serve.log").read_text()[-4000:]
        runs = runs_of("ace-lsr-toy")
        parent = next(r for r in runs if r.info.run_name == "sweep__nightly")
        c = tracking.client()
        hist = c.get_metric_history(parent.info.run_id, "sweep/steps_executed_this_attempt")
        values = [p.value for p in sorted(hist, key=lambda h: h.step)]
        assert len(values) == 2 and values[0] > 0 and values[1] == 0.0  # the scheduled run found all cached
        assert c.get_run(parent.info.run_id).data.metrics["sweep/steps_executed"] > 0  # the real run's count
        wall = sorted(c.get_metric_history(parent.info.run_id, "sweep/wall_seconds_this_attempt"),
                      key=lambda h: h.step)[-1].value
        assert wall < 30
    finally:
        os.killpg(serve.pid, signal.SIGTERM)
        serve.wait(timeout=30)
        serve_log.close()


def test_prefect_yaml_deployments_name_real_flows_and_sweeps():
    """prefect.yaml declares the cell deployment a sweep dispatches to (flows.work_pool.CELL_DEPLOYMENT)
    and the scheduled sweeps, each by a module entrypoint (the worker's installed code, no path of
    the deploying machine) and without a pull step that points at one."""
    import importlib

    import yaml

    from flows.work_pool import CELL_DEPLOYMENT

    doc = yaml.safe_load((REPO / "prefect.yaml").read_text())
    assert doc["prefect-version"] == __import__("prefect").__version__
    assert not doc.get("pull")
    names = set()
    for d in doc["deployments"]:
        module_name, _, attr = d["entrypoint"].partition(":")
        assert "/" not in module_name and not module_name.endswith(".py"), d["entrypoint"]
        fl = getattr(importlib.import_module(module_name), attr)
        assert d["work_pool"]["name"] == "ace-local" and not d.get("pull")
        names.add(f"{fl.name}/{d['name']}")
        if fl.name == "ace-run":
            continue
        assert fl.name == "ace-sweep-config"
        sweep, cells = load_sweep(d["parameters"]["config"])  # every deployment's sweep loads
        assert cells
        for s in d.get("schedules", []):
            assert len(s["cron"].split()) == 5 and s["timezone"]
    assert {CELL_DEPLOYMENT, "ace-sweep-config/table1-nightly", "ace-sweep-config/ratio-sweep-weekly"} <= names


def test_the_live_status_names_each_running_cell_s_step_and_an_eta(ace_home):
    from flows.ledger import append
    from flows.plan import Plan, PlannedStep
    from flows.sweep_progress import Progress, heartbeat
    from storage import settings

    progress = Progress(total=3, done=1, running=2, rows={"s/a": "running", "s/b": "done", "s/c": "running"})
    calls = settings.calls_ledger_path()
    for step, cell, attempt in (("train_mm", "s/a", "now"), ("encode_latents", "s/a", "now"),
                                ("train_sm", "s/c", "earlier")):
        append(calls, {"step": step, "cell": cell, "attempt": attempt, "key": step})
    append(settings.ledger_path(), {"step": "train_mm", "key": "k", "seconds": 290.0, "cell": "s/a",
                                    "attempt": "now"})
    plan = Plan(steps=[PlannedStep("s/a", "train_mm", "k", "compute", "new", 300.0),
                       PlannedStep("s/c", "train_mm", "k2", "compute", "new", 300.0),
                       PlannedStep("s/c", "train_sm", "k3", "compute", "new", 300.0)],
                _estimates={"train_mm": 300.0, "train_sm": 300.0})
    line = progress.status("now", plan, n_workers=2)
    assert line.startswith("cells: 1/3 finished (0 fully cached), 2 running, 0 failed; ETA ~5 min")  # (900-300)/2
    assert line.endswith("| a: encode_latents; c: starting")  # c's only call was in an earlier attempt
    import io

    from rich.console import Console

    out = io.StringIO()
    Console(file=out, width=120, color_system=None).print(progress.table("now", plan, n_workers=2))
    text = out.getvalue()  # the terminal's live display: every cell, the running ones with their step
    assert "ETA ~5 min" in text and "running: encode_latents" in text and "running: starting" in text
    assert "done" in text
    # c's train_sm has run for 120 s of its 300: the ETA counts down while it runs, then counts it done
    append(calls, {"step": "train_sm", "cell": "s/c", "attempt": "now", "key": "k3", "at": time.time() - 120})
    assert "ETA ~4 min" in progress.status("now", plan, n_workers=2)  # (900 - 300 - 120) / 2 s
    append(settings.ledger_path(), {"step": "train_sm", "key": "k3", "seconds": 310.0, "cell": "s/c",
                                    "attempt": "now"})
    assert "ETA ~2 min" in progress.status("now", plan, n_workers=2)  # (900 - 600) / 2 s, not less
    beats = []
    with heartbeat(lambda: beats.append(1), every=0.05):
        time.sleep(0.3)
    assert len(beats) >= 3


def _termination():
    from prefect.exceptions import TerminationSignal

    return TerminationSignal(signal.SIGTERM)


@pytest.mark.parametrize("abort", [_termination, KeyboardInterrupt, SystemExit])
def test_an_aborted_sweep_does_not_wait_for_its_running_cells(abort):
    """SIGTERM reaches a sweep as an exception (Prefect's TerminationSignal, a BaseException); the
    pool must let it through at once, queued cells cancelled, so the process's handler can end it.
    An ordinary error, or a normal end, waits for the running cells."""
    import concurrent.futures
    import threading

    from flows.sweep import _no_wait_on_abort
    from storage.slots import Slots, SlotsClosed

    kind = type(abort())
    release = threading.Event()
    pool = concurrent.futures.ThreadPoolExecutor(2)
    shares = Slots(1)

    def cell(rank: int):
        with shares.held(rank):
            release.wait(60)

    running = pool.submit(cell, 0)
    waiting = pool.submit(cell, 1)  # a cell thread waiting for a slot (local dispatch gives each cell a thread)
    queued = pool.submit(lambda: "ran")
    try:
        with pytest.raises(kind), _no_wait_on_abort(pool, shares):
            raise abort()
        assert not running.done() and queued.cancelled()  # it did not wait for the running cell
        with pytest.raises(SlotsClosed):  # and the waiting one never starts
            waiting.result(5)
    finally:
        release.set()
    with _no_wait_on_abort(done := concurrent.futures.ThreadPoolExecutor(1), Slots(1)):
        result = done.submit(time.sleep, 0.2)
    assert result.done()  # a normal end waits for every cell
    with pytest.raises(RuntimeError), _no_wait_on_abort(failed := concurrent.futures.ThreadPoolExecutor(1), Slots(1)):
        result = failed.submit(time.sleep, 0.2)
        raise RuntimeError("a bug in the sweep's loop")
    assert result.done()  # so does an ordinary error: the running cells finish and log
