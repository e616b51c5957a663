"""``ace ui``: the MLflow UI of this ACE_HOME on 127.0.0.1 and, with ``--prefect``, a Prefect server
with its UI on the home's own Prefect database, which runs started meanwhile use.

While ``ace ui --prefect`` runs, ``$ACE_HOME/prefect-server.json`` names its API; a run in this
home with no ``PREFECT_API_URL`` of its own then talks to it (:func:`persistent_prefect_url`)
instead of starting an embedded server, so its flow runs, tags and logs are in that UI. Ctrl-C
(SIGINT) or SIGTERM stops both servers and removes the file.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from ops.processes import NotHealthy, is_healthy, stop_process, wait_healthy
from storage import settings


def server_file() -> Path:
    return settings.ace_home() / "prefect-server.json"


def persistent_prefect_url() -> str | None:
    """The API of a running ``ace ui --prefect`` for this home, if there is one (a stale file is removed)."""
    path = server_file()
    try:
        url = json.loads(path.read_text())["api_url"]
    except (OSError, ValueError, KeyError):
        return None
    if is_healthy(f"{url}/health"):
        return url
    path.unlink(missing_ok=True)
    return None


def adopt_persistent_prefect() -> None:
    """Point this process at a running ``ace ui --prefect`` of its home (when no Prefect API is set)."""
    if os.environ.get("PREFECT_API_URL"):
        return
    if url := persistent_prefect_url():
        os.environ["PREFECT_API_URL"] = url
        print(f"Using the Prefect server of `ace ui --prefect` at {url}", file=sys.stderr)


def _interrupt(signum: int, frame) -> None:  # noqa: ARG001 - the signal module's signature
    raise KeyboardInterrupt(signal.Signals(signum).name)


def serve(port: int, with_prefect: bool, prefect_port: int) -> int:
    """Run the MLflow UI (and the Prefect server) in the foreground until Ctrl-C."""
    uri = settings.tracking_uri()
    procs: list[subprocess.Popen] = []
    # Both signals end the wait below through the finally clause, even where SIGINT came in ignored
    # (a job started with & by a script): the servers run in sessions of their own and would outlive us.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _interrupt)
    try:
        local_store = uri.startswith(("sqlite:", "postgresql", "file:"))
        if with_prefect:
            home = settings.ace_home() / "prefect"
            home.mkdir(parents=True, exist_ok=True)
            api = f"http://127.0.0.1:{prefect_port}/api"
            log = home / "ui-server.log"
            env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
            env.update(PREFECT_HOME=str(home), PREFECT_UI_ENABLED="1", PREFECT_UI_API_URL=api)
            with open(log, "ab") as out:
                procs.append(subprocess.Popen([sys.executable, "-m", "prefect", "server", "start", "--host",
                                               "127.0.0.1", "--port", str(prefect_port)], env=env, stdout=out,
                                              stderr=subprocess.STDOUT, start_new_session=True))
        if local_store:  # while the Prefect server starts (most of its start is its own imports and database)
            from flows import tracking

            tracking.ensure_store()  # tables made under the home's lock, never by two processes at once
        if with_prefect:
            try:
                wait_healthy(f"{api}/health", "the Prefect server", procs[0], log, timeout=180)
            except NotHealthy as err:
                print(f"error: {err}", file=sys.stderr)
                return 1
            server_file().write_text(json.dumps({"api_url": api, "pid": procs[0].pid}))
            print(f"Prefect UI: http://127.0.0.1:{prefect_port}  (runs in ACE_HOME={settings.ace_home()} use it "
                  "while this runs)", file=sys.stderr)
        if local_store:
            print(f"MLflow UI: http://127.0.0.1:{port}  (store {uri}; Ctrl-C stops it)", file=sys.stderr)
            # One person's UI: one worker and no job runner (MLflow's defaults, 4 workers and a job
            # runner with 8 consumers, are 13 more processes that each import MLflow), as ops/stack.py's.
            mlflow_env = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", **os.environ}  # the user's value kept
            procs.append(subprocess.Popen([sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", uri, "--host",
                                           "127.0.0.1", "--port", str(port), "--workers", "1"], env=mlflow_env,
                                          start_new_session=True))
        else:
            print(f"MLflow UI: {uri}", file=sys.stderr)
        if procs:
            procs[-1].wait()
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        if with_prefect:
            server_file().unlink(missing_ok=True)
        for proc in reversed(procs):
            stop_process(proc, group=True)  # each in a session of its own, with its workers
