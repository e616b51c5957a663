"""Where the project keeps its local state, and the environment it gives Prefect and MLflow.

One variable, ``ACE_HOME``, relocates everything the project writes locally:

    $ACE_HOME/artifacts/        content-addressed artifact store (datasets, weights, graphs)
    $ACE_HOME/prefect-results/  Prefect task results and cache records, plus step indexes
    $ACE_HOME/ledger.jsonl      one line per executed (not cached) step: counts and timings
    $ACE_HOME/mlflow.db         embedded MLflow tracking database (SQLite)
    $ACE_HOME/mlartifacts/      artifacts of the embedded MLflow store
    $ACE_HOME/prefect/          PREFECT_HOME of the embedded (ephemeral) Prefect API

Default: ``.ace/`` in the repository checkout (``~/.ace-lsr`` for a non-editable install).

``ACE_STORAGE_URL=s3://bucket/prefix`` moves the step state several hosts share (artifacts, step
records, the two ledgers) to an S3 bucket (storage/); what stays in ``$ACE_HOME`` is the host's
own: its read-through copy of that bucket (``storage-cache/``, capped by ``ACE_STORAGE_CACHE_GIB``,
default 20), manifests, checkpoints, the embedded MLflow and Prefect databases, and its file
locks, which ``ACE_LOCK_URL=postgresql://...`` replaces by locks every host shares.
``MLFLOW_TRACKING_URI`` and ``PREFECT_API_URL``, when set, take precedence over the
embedded defaults; so do ``PREFECT_HOME`` and ``PREFECT_RESULTS_LOCAL_STORAGE_PATH``.
"""

from __future__ import annotations

import functools
import hashlib
import os
import sys
from pathlib import Path

from storage import Backend, open_backend
from storage.cache import ReadThroughCache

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


def storage_url() -> str | None:
    """``ACE_STORAGE_URL`` (``s3://bucket/prefix``), or None: the folders above (the default)."""
    return os.environ.get("ACE_STORAGE_URL") or None


def lock_url() -> str | None:
    """``ACE_LOCK_URL`` (``postgresql://user@host:port/db``): the locks every host shares, or None:
    file locks, which hold on this host only (storage/locks.py)."""
    return os.environ.get("ACE_LOCK_URL") or None


def backend(area: str) -> Backend:
    """Where one area of step state lives: ``artifacts``, ``records`` (step results), ``logs``
    (the ledgers) or ``state`` (manifests, checkpoints, reports): the folders above, or a prefix
    of the storage URL of each."""
    local = {"artifacts": artifacts_dir, "records": lambda: results_dir() / "ace-index", "logs": ace_home,
             "state": ace_home}[area]
    url = storage_url()
    if not url:
        return _backend(str(local()), None)
    where = f"{url.rstrip('/')}/{area}"
    # a remote store's log entries, once read, are kept in this host's copy (they never change)
    log_cache = ace_home() / "storage-cache" / f"logs-{hashlib.sha256(where.encode()).hexdigest()[:12]}"
    return _backend(where, str(log_cache))


@functools.lru_cache(maxsize=32)
def _backend(url: str, log_cache: str | None) -> Backend:
    return open_backend(url, Path(log_cache) if log_cache else None)


def storage_cache() -> ReadThroughCache:
    """This host's copy of the remote store's artifacts (one per storage URL)."""
    url = storage_url() or ""
    cap = float(os.environ.get("ACE_STORAGE_CACHE_GIB", "20"))
    return _cache(str(ace_home() / "storage-cache" / hashlib.sha256(url.encode()).hexdigest()[:12]), int(cap * 2**30))


@functools.lru_cache(maxsize=8)
def _cache(root: str, cap: int) -> ReadThroughCache:
    return ReadThroughCache(Path(root), cap)


def tracking_uri() -> str:
    """The MLflow tracking URI: ``MLFLOW_TRACKING_URI``, else the embedded SQLite store."""
    if env := os.environ.get("MLFLOW_TRACKING_URI"):
        return env
    return f"sqlite:///{ace_home() / 'mlflow.db'}"


def mlflow_artifacts_dir() -> Path:
    return ace_home() / "mlartifacts"


def locations() -> list[tuple[str, str]]:
    """(what, where) for each place this process keeps state or reaches a service (``ace info``)."""
    from storage.locks import redacted

    out = [("ACE_HOME", str(ace_home()))]
    if url := storage_url():
        out.append(("step state", f"{url} (ACE_STORAGE_URL; this host's copy in {storage_cache().root})"))
    else:
        out += [("artifact store", str(artifacts_dir())), ("task results", str(results_dir()))]
    if url := lock_url():
        out.append(("locks", f"{redacted(url)} (ACE_LOCK_URL: shared by every host)"))
    return [*out, ("MLflow tracking URI", tracking_uri())]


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
