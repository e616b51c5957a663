"""Where the project keeps its local state, and the environment it gives Prefect and MLflow.

One variable, ``ACE_HOME``, relocates everything the project writes locally:

    $ACE_HOME/artifacts/        content-addressed artifact store (datasets, weights, graphs)
    $ACE_HOME/prefect-results/  Prefect task results and cache records, plus step indexes
    $ACE_HOME/ledger.jsonl      one line per executed (not cached) step: counts and timings
    $ACE_HOME/mlflow.db         embedded MLflow tracking database (SQLite)
    $ACE_HOME/mlartifacts/      artifacts of the embedded MLflow store
    $ACE_HOME/prefect/          PREFECT_HOME of the embedded (ephemeral) Prefect API

Default: ``.ace/`` in the repository checkout (``~/.ace-lsr`` for a non-editable install).
``MLFLOW_TRACKING_URI`` and ``PREFECT_API_URL``, when set, take precedence over the
embedded defaults; so do ``PREFECT_HOME`` and ``PREFECT_RESULTS_LOCAL_STORAGE_PATH``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]


def ace_home() -> Path:
    """Root of all local state (read at call time, so tests can relocate it)."""
    if env := os.environ.get("ACE_HOME"):
        return Path(env).expanduser().resolve()
    if (_REPO / "pyproject.toml").exists():
        return _REPO / ".ace"
    return Path.home() / ".ace-lsr"


def artifacts_dir() -> Path:
    return ace_home() / "artifacts"


def results_dir() -> Path:
    if env := os.environ.get("PREFECT_RESULTS_LOCAL_STORAGE_PATH"):
        return Path(env).expanduser().resolve()
    return ace_home() / "prefect-results"


def ledger_path() -> Path:
    return ace_home() / "ledger.jsonl"


def calls_ledger_path() -> Path:
    return ace_home() / "calls.jsonl"


def tracking_uri() -> str:
    """The MLflow tracking URI: ``MLFLOW_TRACKING_URI``, else the embedded SQLite store."""
    if env := os.environ.get("MLFLOW_TRACKING_URI"):
        return env
    return f"sqlite:///{ace_home() / 'mlflow.db'}"


def mlflow_artifacts_dir() -> Path:
    return ace_home() / "mlartifacts"


def configure_environment() -> None:
    """Set Prefect and MLflow defaults before either is imported; never overrides the user.
    Creates nothing (``ops/session.py`` creates what a command needs, after validating it)."""
    defaults = {
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "MLFLOW_DISABLE_TELEMETRY": "true",
        # against an MLflow server, MLflow writes "View run ..." links to stdout: keep stdout for results
        "MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT": "true",
        # a server that stops answering mid-run: fail within about a minute, not MLflow's 7 retries of 120 s
        "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "3",
        "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
        "MLFLOW_HTTP_REQUEST_TIMEOUT": "20",
    }
    if "PREFECT_API_URL" not in os.environ:
        defaults["PREFECT_HOME"] = str(ace_home() / "prefect")
    if not sys.stderr.isatty():
        defaults["TQDM_MININTERVAL"] = "10"  # progress bars in log files: a line every 10 s, not every 0.1 s
    for key, value in defaults.items():
        os.environ.setdefault(key, value)
