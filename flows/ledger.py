"""What ran, for whom, and the locks that make it run once: the ledgers, the cell and attempt a
thread works for, per-cell manifests (the keys each step had last time, to say why it
recomputes), and the locks that make one key's step run once at a time: on this host, or on
every host that shares the lock service.

Every real execution of a step (not a cache hit) appends one line to ``settings.ledger_path()``
(the step's name, key, duration, cell, attempt and host), every call one line to
``settings.calls_ledger_path()``. Tests use them to prove what ran; sweeps count executed steps
against the naive count and estimate times from them.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import socket
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

from storage import Backend, LocalBackend, locks, settings, slots

_ledger_lock = threading.Lock()
_local = threading.local()  # .cell, .attempt: the sweep cell this thread runs, and the attempt at it


# --- which cell a thread works for, and who is counting -----------------------------


@contextlib.contextmanager
def cell_scope(label: str, attempt: str | None = None) -> Iterator[None]:
    """Attribute the steps this thread calls to one cell (for manifests, counts, injection) and
    to one attempt at it (a sweep's run: its counts are its own, whoever else works here)."""
    before = getattr(_local, "cell", None), getattr(_local, "attempt", None)
    _local.cell, _local.attempt = label, attempt
    try:
        yield
    finally:
        _local.cell, _local.attempt = before


def current_cell() -> str | None:
    return getattr(_local, "cell", None)


def current_attempt() -> str | None:
    return getattr(_local, "attempt", None)


def step_counts(cells: set[str], attempt: str) -> dict[str, Counter]:
    """Calls and executions per cell of one attempt, from the two ledgers (every process writes
    them, so this counts what process workers did for it too, and nothing another process did
    for the same cells): {cell: Counter(calls=..., executed=...)}.

    A cell that was deferred (storage/slots.py's ``StepBusy``) and submitted again calls its first steps once
    more: a call counts once per (step, key) and cell."""
    out: dict[str, Counter] = {c: Counter() for c in cells}
    called = {(e["cell"], e["step"], e["key"]) for e in read_ledger(settings.calls_ledger_path())
              if e.get("cell") in out and e.get("attempt") == attempt}
    for cell, _, _ in called:
        out[cell]["calls"] += 1
    for e in read_ledger():
        if e.get("cell") in out and e.get("attempt") == attempt:
            out[e["cell"]]["executed"] += 1
    return out



@contextlib.contextmanager
def key_lock(name: str, may_defer: bool = False) -> Iterator[None]:
    """An exclusive lock named ``name``: among the threads and processes of this host (a file
    lock), or of every host (a PostgreSQL advisory lock, when ``ACE_LOCK_URL`` names the server:
    storage/locks.py). While another holds it, this thread's sweep slot is lent (storage/slots.py),
    or, ``may_defer`` in a :func:`storage.slots.deferring` block, :class:`storage.slots.StepBusy` is raised."""
    waiting = slots.while_waiting(name, may_defer)
    if url := settings.lock_url():
        with locks.postgres_lock(url, name, while_waiting=waiting):
            yield
        return
    with locks.file_lock(settings.results_dir() / "ace-locks" / f"{name}.lock", while_waiting=waiting):
        yield


# --- the ledgers -----------------------------------------------------------------------


def _log(path: Path) -> tuple[Backend, str]:
    """Where a ledger lives: the two shared ledgers in the store's ``logs`` area when step state
    is shared (``ACE_STORAGE_URL``: an object per entry), any other file where it is."""
    if settings.storage_url() and path in (settings.ledger_path(), settings.calls_ledger_path()):
        return settings.backend("logs"), path.name
    return LocalBackend(path.parent), path.name


def append(path: Path, entry: dict) -> None:
    """Append one JSON line (one write of a short line: whole lines even with several processes;
    in a shared store, one object)."""
    backend, log = _log(path)
    with _ledger_lock:
        backend.append(log, json.dumps(entry).encode())


def record_execution(step_name: str, key: str, seconds: float) -> None:
    append(settings.ledger_path(), {"step": step_name, "key": key, "seconds": round(seconds, 3),
                                     "at": time.time(), "cell": current_cell(), "attempt": current_attempt(),
                                     "host": socket.gethostname()})


def read_ledger(path: Path | None = None) -> list[dict]:
    """Every recorded execution (or, given ``settings.calls_ledger_path()``, every call), oldest first."""
    backend, log = _log(path or settings.ledger_path())
    out = []
    for line in backend.read_log(log):
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut short by a kill: counts only, nothing depends on it
            continue
    return out


def median_seconds() -> dict[str, float]:
    """Median execution time per step name, from the ledger (for plan estimates)."""
    by_step: dict[str, list[float]] = {}
    for e in read_ledger():
        by_step.setdefault(e["step"], []).append(e["seconds"])
    return {k: sorted(v)[len(v) // 2] for k, v in by_step.items()}


# --- per-cell manifests: the keys each step had the last time a cell ran --------------

_manifest_lock = threading.Lock()


def _manifest_key(cell: str) -> str:
    return f"manifests/{hashlib.sha256(cell.encode()).hexdigest()[:24]}.json"


def _manifest_read(cell: str) -> dict:
    try:
        return json.loads(settings.backend("state").read(_manifest_key(cell)))
    except (FileNotFoundError, json.JSONDecodeError):  # (a missing object is a FileNotFoundError)
        return {"cell": cell, "steps": {}}


def manifest_update(cell: str, step_name: str, entry: dict) -> None:
    """Add a step's key to its cell's manifest (in the state store: a cell resumed on another
    host still says why a step recomputes). One cell runs in one place at a time."""
    with _manifest_lock:
        doc = _manifest_read(cell)
        entries = doc["steps"].setdefault(step_name, [])
        if entry not in entries:
            entries.append(entry)
            del entries[:-8]  # a step may run several times per cell (train_mm twice in ace-lsr)
            settings.backend("state").write(_manifest_key(cell), json.dumps(doc).encode())


def why_new(cell: str | None, step_name: str, key: str, code: str, inputs: str) -> str:
    """Why a step has no cached result: compared with the keys it had the last time."""
    if cell is None:
        return "new input"
    before = _manifest_read(cell)["steps"].get(step_name, [])
    if not before:
        return "new input (never ran in this cell)"
    if any(e["key"] == key for e in before):
        return "did not finish last time (failed or interrupted)"
    if any(e["inputs"] == inputs and e["code"] != code for e in before):
        return "changed code"
    if all(e["code"] == code for e in before):
        return "changed input (config or upstream data)"
    return "changed code and input"


def code_changed(cell: str | None, step_name: str, code: str) -> bool:
    """Whether the step ran in this cell before, always with other code than ``code``."""
    before = _manifest_read(cell)["steps"].get(step_name, []) if cell else []
    return bool(before) and all(e["code"] != code for e in before)
