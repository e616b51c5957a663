import contextlib
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ops.cli import main


def test_help_is_fast_and_light():
    code = (
        "import sys, contextlib, io\n"
        "from ops.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    try: main(['--help'])\n"
        "    except SystemExit: pass\n"
        "heavy = [m for m in ('prefect', 'mlflow', 'torch', 'pymunk') if m in sys.modules]\n"
        "print(heavy)\n"
    )
    started = time.time()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    assert time.time() - started < 10


def test_dataset_export(tmp_path, capsys):
    args = ["dataset", "smoke", "--set", "dataset.n_pairs=12", "--set", "dataset.n_holdout=5"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    with np.load(tmp_path / "a" / "train.npz") as d:
        fields = {"img1", "img2", "is_action", "action", "action_id", "state1", "state2", "grid1", "grid2"}
        assert set(d.files) >= fields
        assert d["img1"].shape == (12, 32, 32, 3) and d["img1"].dtype == np.uint8
        assert d["action"].shape == (12, 4) and d["grid1"].shape == (12, 3, 3)
    with np.load(tmp_path / "a" / "holdout.npz") as d:
        assert set(d.files) >= {"images", "states", "grids"} and d["images"].shape == (5, 32, 32, 3)
    for name in ("train.npz", "holdout.npz", "subsamples.npz", "card.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert (tmp_path / "a" / "sample_pairs.png").stat().st_size > 1000


def test_broken_config_fails_before_work(tmp_path, capsys):
    assert main(["run", "smoke", "--set", "dataset.n_holdout=0"]) == 2
    err = capsys.readouterr().err
    assert "dataset.n_holdout: Input should be greater than or equal to 2" in err
    assert main(["dataset", "missing-profile", "--out", str(tmp_path)]) == 2
    assert "no config file or profile named 'missing-profile'" in capsys.readouterr().err


def test_the_end_of_a_sweep_is_a_table_of_its_cells(tmp_path):
    """The table a sweep ends with, from its report's per-run CSV: one row per cell, headline columns."""
    import io

    from rich.console import Console

    from ops import display

    csv = tmp_path / "runs.csv"
    csv.write_text("framework,ratio,seed,eval/pct_any,eval/pct_all,eval/pct_trans,eval/pct_any_strict,"
                   "eval_val/pct_any,eval/w\n"
                   "ace-lsr,0.5,1,88.25,80.0,98.9,70.5,90.0,1.25\neps-lsr,0.5,0,55.0,50.0,80.0,,60.0,1.5\n")
    rows = display.sweep_rows(str(csv))
    assert [(r["framework"], r["seed"]) for r in rows] == [("ace-lsr", 1), ("eps-lsr", 0)]
    out = io.StringIO()
    console = Console(file=out, width=140, color_system=None)
    display.finish(display.cells_table(rows, "sweep t: 2 cells"), ["Report: r.md"], 12.34, console)
    text = out.getvalue()
    assert "% any" in text and "88.2" in text and "T50" in text and "Done in 12.3 s" in text
    assert "\x1b[" not in text  # no escape codes without a terminal
    assert display.sweep_rows(str(tmp_path / "missing.csv")) == []


@pytest.mark.slow
def test_a_sweep_for_a_work_pool_without_a_cell_deployment_stops_with_one_line(tmp_path, prefect_api):
    """``--dispatch deployment`` on a server nobody deployed the cells to: one error line saying how
    to get one, before the sweep's MLflow parent run exists."""
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "MLFLOW_"))}
    env.update(ACE_HOME=str(tmp_path / "home"), PREFECT_API_URL=prefect_api)
    out = subprocess.run([sys.executable, "-m", "ops.cli", "run", "smoke_table1", "--dispatch", "deployment"],
                         env=env, capture_output=True, text=True, timeout=300)
    lines = [x for x in out.stderr.splitlines() if x.startswith("error:")]
    assert out.returncode == 2 and len(lines) == 1, out.stderr[-2000:]
    assert "ace-run/cell deployment" in lines[0] and "ace stack up" in lines[0]
    assert "Traceback" not in out.stderr
    from mlflow.tracking import MlflowClient

    mlflow = MlflowClient(f"sqlite:///{tmp_path / 'home' / 'mlflow.db'}")
    assert mlflow.search_runs([e.experiment_id for e in mlflow.search_experiments()]) == []


@pytest.mark.slow
def test_a_failing_run_prints_one_traceback_of_its_own_frames_and_how_to_resume(tmp_path, prefect_api):
    import os

    # the session's Prefect server, not an embedded one of its own (whose start on a fresh home
    # is most of this test's time; tests/ops/test_session.py tests the embedded server)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "MLFLOW_"))}
    env.update(ACE_HOME=str(tmp_path / "home"), ACE_FAIL_STEP="generate_dataset", PREFECT_API_URL=prefect_api)
    out = subprocess.run([sys.executable, "-m", "ops.cli", "run", "smoke", "--set", "seed=3"], env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 1
    assert out.stderr.count("Traceback (most recent call last)") == 1 and "site-packages" not in out.stderr
    assert "run failed: step generate_dataset: InjectedFailure" in out.stderr
    assert out.stderr.rstrip().endswith("resume with: ace run smoke --set seed=3")
    assert "Finished in state" not in out.stderr  # the engine's lines stay in Prefect's logs


def test_a_run_without_a_terminal_says_every_so_often_which_step_it_is_in(ace_home, monkeypatch, capsys):
    """No progress bars in a log: a line every HEARTBEAT_S with the running step and the counts."""
    from flows import sweep_progress
    from flows.ledger import append
    from ops import cli, display
    from storage import settings

    since = time.time()
    assert display.run_status("r", since) == "r: starting"
    ace_home.mkdir(parents=True)
    append(settings.calls_ledger_path(), {"step": "old_step", "key": "k0", "at": since - 100})  # an earlier run's
    append(settings.calls_ledger_path(), {"step": "generate_dataset", "key": "k1", "at": since + 1})
    append(settings.ledger_path(), {"step": "generate_dataset", "key": "k1", "seconds": 1.0, "at": since + 2})
    tail = "computed (the rest cached)"
    assert display.run_status("r", since, now=since + 3) == f"r: after generate_dataset; 1 steps called, 1 {tail}"
    append(settings.calls_ledger_path(), {"step": "train_mm", "key": "k2", "at": since + 3})
    append(settings.calls_ledger_path(), {"step": "log_lsr", "key": "k3", "cell": "sw/c", "at": since + 4})  # a sweep's
    assert display.run_status("r", since, now=since + 45) == f"r: in train_mm for 42 s; 2 steps called, 1 {tail}"

    monkeypatch.setattr(sweep_progress, "HEARTBEAT_S", 0.05)
    monkeypatch.setattr(cli, "STARTED", since)
    with cli._log_heartbeat("smoke"):  # capsys: stderr is no terminal
        time.sleep(0.5)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) >= 2 and all(" | smoke: in train_mm for " in line for line in lines)


@pytest.mark.slow
def test_ace_ui_with_prefect_serves_both_uis_and_runs_meanwhile_use_its_server(tmp_path):
    import json
    import os
    import signal
    import urllib.request

    from tests.conftest import _free_port

    home = tmp_path / "home"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "MLFLOW_"))}
    env.update(ACE_HOME=str(home))
    ports = _free_port(), _free_port()
    # started with SIGINT ignored, as a script's `ace ui --prefect &` is: Ctrl-C must stop it all the same
    ui = subprocess.Popen([sys.executable, "-m", "ops.cli", "ui", "--prefect", "--port", str(ports[0]),
                           "--prefect-port", str(ports[1])], env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True, start_new_session=True,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    servers: list[int] = []  # the servers `ace ui` started, each leading a session of its own
    try:
        deadline = time.time() + 240
        while not (home / "prefect-server.json").exists() and time.time() < deadline and ui.poll() is None:
            time.sleep(0.1)
        server = json.loads((home / "prefect-server.json").read_text())
        api = server["api_url"]
        assert api == f"http://127.0.0.1:{ports[1]}/api"
        with urllib.request.urlopen(f"http://127.0.0.1:{ports[1]}/", timeout=10) as r:
            assert r.status == 200  # the Prefect UI
        run = subprocess.run([sys.executable, "-m", "ops.cli", "run", "smoke"], env=env, capture_output=True,
                             text=True, timeout=600)
        assert run.returncode == 0, run.stderr[-2000:]
        assert f"Using the Prefect server of `ace ui --prefect` at {api}" in run.stderr
        req = urllib.request.Request(f"{api}/flow_runs/filter", data=b"{}", method="POST",
                                     headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=30) as r:
            names = {f["name"] for f in json.loads(r.read())}
        assert "smoke-eps-lsr" in names  # the run is in the persistent server's UI
        from ops.processes import wait_healthy

        wait_healthy(f"http://127.0.0.1:{ports[0]}/health", "the MLflow UI", ui, home / "none.log", timeout=120)
        servers = _children(ui.pid)
    finally:
        os.killpg(ui.pid, signal.SIGINT)
        try:
            ui.wait(timeout=120)
        except subprocess.TimeoutExpired:  # leave no server behind (each in a session of its own), then fail
            for pid in [ui.pid, *_children(ui.pid)]:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(pid, signal.SIGKILL)
            raise
    assert ui.returncode == 0 and not (home / "prefect-server.json").exists()
    with pytest.raises(ProcessLookupError):  # the Prefect server, in a session of its own, stopped with it
        os.kill(server["pid"], 0)
    assert len(servers) == 2 and not [p for s in servers for p in _in_session(s)]  # nor any worker of theirs


def _children(pid: int) -> list[int]:
    with contextlib.suppress(OSError):  # it may have ended just now
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    return []


def _in_session(sid: int) -> list[int]:
    """The live processes of session ``sid`` (zombies are ended: their parent has yet to reap them)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            state, _ppid, _pgrp, session = stat.read_text().rsplit(")", 1)[1].split()[:4]
            if int(session) == sid and state != "Z":
                found.append(int(stat.parent.name))
    return found
