"""The project-wide way to declare a cached step: ``@step(version=..., code=[...])``.

A step is a Prefect task whose cache key covers exactly what determines its result:

- its inputs, canonicalised (configs by value, :class:`ArtifactRef` by content hash,
  never by path), so equal inputs hash equally in every process;
- its code version: an explicit ``version`` salt plus a hash of the step function's
  source and of the source files of the modules it names in ``code`` (Prefect's own
  ``TASK_SOURCE`` sees only the task body, not the algorithm it calls);
- never the flow-run id, so a new run of the same sweep reuses every finished step.

Results (small values and artifact references) are kept in one place: a record per key
under ``settings.results_dir()/ace-index`` (the step's outputs and its pickled result),
written durably (temporary file, fsync, rename) after the artifacts it names. The record is
the commit point: a kill before it re-executes the step, a kill after it never does. A
record that does not load, or whose artifacts are missing or corrupt, is a miss (with a
warning naming it) and the step recomputes instead of handing out a dangling reference.
Prefect runs each step as a task (visible in its UI, tagged ``cached`` on a hit) but keeps
no cache or result of its own, so there is no second record to disagree with the first.

Every real execution (not a cache hit) appends one line to ``settings.ledger_path()``:
the step's name, key, duration and cell; every call one line to
``settings.calls_ledger_path()``. Tests use it to prove what ran; sweeps use it to
count executed steps against the naive count and to estimate times.

Concurrency: a call holds a file lock on its key (``results_dir()/ace-locks``), so when
several threads, processes or workers on one file system need the same step at once it
executes once and the others wait and then hit the cache.

Planning (``ace plan``): inside :func:`planning`, a call executes nothing. It returns the
cached result when there is one (each step keeps a copy of its result in its index), or
a placeholder of its return type whose artifact references are marked pending, and
records what it would do and why (see :class:`Plan`).

Failure injection, for tests and for trying resume by hand: ``ACE_FAIL_STEP=<step name>``
(optionally ``<step name>:<text in the cell label>``) makes that step raise
:class:`InjectedFailure` instead of running.
"""

from __future__ import annotations

import base64
import contextlib
import fcntl
import functools
import hashlib
import importlib
import inspect
import json
import logging
import os
import pickle
import threading
import time
import types
import typing
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from ace_tasks.compute import write_atomic
from flows import settings
from flows.artifacts import ArtifactRef, ArtifactStore, collect_refs

log = logging.getLogger(__name__)
_ledger_lock = threading.Lock()
_local = threading.local()  # .cell: the label of the sweep cell this thread runs, if any
PENDING = "0" * 63 + "p"  # the sha256 of a placeholder ArtifactRef (a result not computed yet)


class InjectedFailure(RuntimeError):
    """Raised by a step named in ``ACE_FAIL_STEP`` (tests, and trying resume by hand)."""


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
    for the same cells): {cell: Counter(calls=..., executed=...)}."""
    out: dict[str, Counter] = {c: Counter() for c in cells}
    for kind, entries in (("calls", read_ledger(settings.calls_ledger_path())), ("executed", read_ledger())):
        for e in entries:
            if e.get("cell") in out and e.get("attempt") == attempt:
                out[e["cell"]][kind] += 1
    return out


@contextlib.contextmanager
def key_lock(name: str) -> Iterator[None]:
    """An exclusive file lock named ``name``, shared by every thread and process on this file system."""
    path = settings.results_dir() / "ace-locks" / f"{name}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _inject_failure(step_name: str) -> None:
    spec = os.environ.get("ACE_FAIL_STEP", "")
    if not spec:
        return
    name, _, where = spec.partition(":")
    if name == step_name and (not where or where in (current_cell() or "")):
        raise InjectedFailure(f"ACE_FAIL_STEP={spec}: injected failure in step {step_name}")


# --- planning ------------------------------------------------------------------------


@dataclass
class PlannedStep:
    cell: str | None
    step: str
    key: str
    status: str  # "cached" | "compute" | "shared" (computed by an earlier entry of this plan)
    reason: str
    estimate_s: float | None


@dataclass
class Plan:
    """What a run would do, step by step, filled in while :func:`planning` is active."""

    steps: list[PlannedStep] = field(default_factory=list)
    _seen: set = field(default_factory=set)
    _estimates: dict[str, float] = field(default_factory=dict)

    def to_compute(self) -> list[PlannedStep]:
        return [p for p in self.steps if p.status == "compute"]

    def total_estimate(self) -> float:
        return sum(p.estimate_s or 0.0 for p in self.to_compute())


_plan_local = threading.local()


@contextlib.contextmanager
def planning() -> Iterator[Plan]:
    """Within this block (this thread), steps execute nothing and record a :class:`Plan`."""
    plan = Plan(_estimates=median_seconds())
    _plan_local.plan = plan
    try:
        yield plan
    finally:
        _plan_local.plan = None


def active_plan() -> Plan | None:
    return getattr(_plan_local, "plan", None)


_direct_local = threading.local()


@contextlib.contextmanager
def direct() -> Iterator[dict[str, Any]]:
    """Within this block (this thread), steps are plain function calls: no Prefect, no cache
    on disk, no ledgers, and the steps that only log to MLflow (``run_id`` first) are skipped.

    A step called twice with the same inputs runs once (an in-memory memo, as a hand-written
    script would keep the dataset it already built). This is the "no orchestration" baseline
    of ``bench/bench_orchestration.py``; it also runs a pipeline in a notebook or debugger.
    Yields the memo (step key -> result).
    """
    _direct_local.memo = memo = {}
    try:
        yield memo
    finally:
        _direct_local.memo = None


def placeholder(tp: Any, tag: str) -> Any:
    """A stand-in value of type ``tp`` for a result that is not computed yet."""
    if tp is ArtifactRef:
        return ArtifactRef.model_construct(sha256=PENDING, name=tag, size=0)
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        hints = typing.get_type_hints(tp)
        return tp.model_construct(**{n: placeholder(hints.get(n), f"{tag}.{n}") for n in tp.model_fields})
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return placeholder(args[0], tag) if args else None
    simple = {dict: {}, list: [], tuple: (), int: 0, float: 0.0, str: "", bool: False}
    return simple.get(origin or tp)


def is_pending(value: Any) -> bool:
    return any(r.sha256 == PENDING for r in collect_refs(value))


def _source_files(module_name: str) -> list[Path]:
    module = importlib.import_module(module_name)
    path = Path(module.__file__)  # type: ignore[arg-type]
    if path.name == "__init__.py":
        return sorted(path.parent.rglob("*.py"))
    return [path]


@functools.cache
def _code_hash(fn: Callable, modules: tuple[str, ...]) -> str:
    h = hashlib.sha256(inspect.getsource(fn).encode())
    for name in modules:
        for f in _source_files(name):
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def canonical(value: Any, where: str = "argument") -> Any:
    """A JSON-able form of a step input that is equal for equal inputs in any process."""
    if isinstance(value, ArtifactRef):
        if value.sha256 == PENDING:
            return {"artifact": value.sha256, "pending": value.name}
        return {"artifact": value.sha256}
    if isinstance(value, BaseModel):
        data = {name: getattr(value, name) for name in type(value).model_fields}
        return {"model": type(value).__name__, "fields": canonical(data, where)}
    if isinstance(value, dict):
        return {str(k): canonical(v, f"{where}[{k!r}]") for k, v in sorted(value.items())}
    if isinstance(value, (list, tuple)):
        return [canonical(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(
        f"{where}: a {type(value).__name__} cannot be part of a cache key; pass configs, "
        "numbers, strings or ArtifactRefs to steps (never tensors, models or paths)"
    )


class Step:
    """A cached step; call it like the function inside a flow, or ``.fn(...)`` to bypass Prefect."""

    def __init__(self, fn: Callable, *, name: str, version: str, code: tuple[str, ...], ignore: tuple[str, ...]):
        self.fn = fn
        self.name = name
        self.version = version
        self.code = code
        self.ignore = ignore
        self._signature = inspect.signature(fn)
        self._task_obj: Any = None
        functools.update_wrapper(self, fn)

    # --- keys -----------------------------------------------------------------------

    @property
    def code_hash(self) -> str:
        return _code_hash(self.fn, self.code)

    def base_key(self, parameters: dict[str, Any]) -> str:
        parameters = self.bind(**parameters)  # Prefect may leave defaults out; the key must not care
        inputs = {k: v for k, v in parameters.items() if k not in self.ignore}
        doc = {
            "step": self.name,
            "version": self.version,
            "code": self.code_hash,
            "inputs": canonical(inputs, f"step {self.name}"),
        }
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:40]

    def bind(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        bound = self._signature.bind(*args, **kwargs)
        bound.apply_defaults()
        return dict(bound.arguments)

    # --- the result store: one record per key, committed last ----------------------------

    def _record_path(self, base: str) -> Path:
        return settings.results_dir() / "ace-index" / f"{self.name}-{base}.json"

    def lookup(self, base: str) -> tuple[bool, Any, str]:
        """``(hit, result, reason)``: the committed result of this key when its record loads and
        every artifact it names is intact; otherwise a miss and why (``new input``, ``missing
        artifact``). A record that does not load is a miss with a warning naming the file."""
        path = self._record_path(base)
        try:
            doc = json.loads(path.read_text())
            result = pickle.loads(base64.b64decode(doc["result"]))
            outputs = [ArtifactRef.model_validate(r) for r in doc["outputs"]]
        except FileNotFoundError:
            return False, None, "new input"
        except Exception as err:  # noqa: BLE001 - a damaged record is recomputed, never fatal
            log.warning("step %s: cache record %s does not load (%s: %s); recomputing", self.name, path,
                        type(err).__name__, err)
            return False, None, "new input (damaged cache record)"
        store = ArtifactStore()
        bad = [r for r in outputs if not store.is_valid(r)]
        if bad:
            log.warning("step %s: cached output %s is missing or corrupt; recomputing", self.name,
                        ", ".join(map(str, bad)))
            return False, None, "missing artifact"
        return True, result, ""

    def _commit(self, base: str, result: Any, seconds: float) -> None:
        """Make the result the key's committed one: written to a temporary file, fsynced, renamed.

        The order that makes a kill at any instant safe: the artifacts are durable before
        (the store fsyncs them), the record is the commit point, the ledger line comes after
        (a kill just before it loses one line of counts, never a result)."""
        doc = {"step": self.name, "key": base, "outputs": [r.model_dump() for r in collect_refs(result)],
               "result": base64.b64encode(pickle.dumps(result)).decode(), "seconds": round(seconds, 3),
               "at": time.time(), "cell": current_cell()}
        write_atomic(self._record_path(base), json.dumps(doc).encode())

    # --- execution ------------------------------------------------------------------

    def _run(self, *args: Any, **kwargs: Any) -> Any:
        """The Prefect task's body: the committed result if there is one, else execute and commit."""
        base = self.base_key(self.bind(*args, **kwargs))
        hit, result, _ = self.lookup(base)
        if hit:
            return result
        _inject_failure(self.name)
        started = time.time()
        result = self.fn(*args, **kwargs)
        seconds = time.time() - started
        self._commit(base, result, seconds)
        record_execution(self.name, base, seconds)
        return result

    def _task(self):
        """The Prefect task (no Prefect caching or result persistence: the record above is the cache)."""
        if self._task_obj is None:
            from prefect import task
            from prefect.cache_policies import NO_CACHE

            @functools.wraps(self.fn)
            def run(*args: Any, **kwargs: Any) -> Any:
                return self._run(*args, **kwargs)

            self._task_obj = task(run, name=self.name, cache_policy=NO_CACHE, persist_result=False)
        return self._task_obj

    @property
    def logs_to_tracking(self) -> bool:
        """Steps whose first argument is ``run_id`` only write to an MLflow run."""
        return next(iter(self._signature.parameters), None) == "run_id"

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        parameters = self.bind(*args, **kwargs)
        plan = active_plan()
        if plan is not None:
            return self._plan(plan, parameters)
        memo = getattr(_direct_local, "memo", None)
        if memo is not None:
            return self._direct(memo, parameters)
        base = self.base_key(parameters)
        _append(settings.calls_ledger_path(), {"step": self.name, "key": base, "cell": current_cell(),
                                               "attempt": current_attempt(), "at": time.time()})
        self._remember(base, parameters)
        with key_lock(f"{self.name}-{base}"):  # one execution of a key at a time, everywhere
            cached = self.lookup(base)[0]
            from prefect import tags

            with tags("cached") if cached else contextlib.nullcontext():  # visible in the Prefect UI
                return self._task()(*args, **kwargs)

    def _direct(self, memo: dict[str, Any], parameters: dict[str, Any]) -> Any:
        if self.logs_to_tracking:
            return None
        key = f"{self.name}-{self.base_key(parameters)}"
        if key not in memo:
            memo[key] = self.fn(**parameters)
        return memo[key]

    # --- plans and manifests ------------------------------------------------------------

    def _inputs_hash(self, parameters: dict[str, Any]) -> str:
        inputs = {k: v for k, v in parameters.items() if k not in self.ignore}
        return hashlib.sha256(json.dumps(canonical(inputs, self.name), sort_keys=True).encode()).hexdigest()[:16]

    def _remember(self, base: str, parameters: dict[str, Any]) -> None:
        """Record, per cell, the key this step had, to explain later why it recomputes."""
        cell = current_cell()
        if cell is None:
            return
        _manifest_update(cell, self.name, {"key": base, "code": self.code_hash[:16],
                                           "inputs": self._inputs_hash(parameters)})

    def _plan(self, plan: Plan, parameters: dict[str, Any]) -> Any:
        cell = current_cell()
        estimate = plan._estimates.get(self.name)
        key = self.base_key(parameters)  # pending inputs hash by their producer's key: still deterministic
        if is_pending(parameters):
            status, reason, hit, result = "compute", "upstream recomputes", False, None
        else:
            hit, result, reason = self.lookup(key)  # validated: records load, artifacts intact
            status = "cached" if hit else "compute"
            if not hit and reason == "new input":
                reason = _why_new(cell, self.name, key, self.code_hash[:16], self._inputs_hash(parameters))
        if status == "compute" and key in plan._seen:
            status, reason = "shared", "computed by an earlier cell of this plan"
        plan._seen.add(key)
        plan.steps.append(PlannedStep(cell, self.name, key, status, reason,
                                      estimate if status == "compute" else None))
        if hit:
            return result
        hints = typing.get_type_hints(self.fn)
        return placeholder(hints.get("return"), f"{self.name}:{key}")


def step(
    *,
    version: str,
    code: Iterable[str] = (),
    name: str | None = None,
    ignore: Iterable[str] = (),
) -> Callable[[Callable], Step]:
    """Declare a cached step.

    Args:
        version: bump when the step's meaning changes in a way the code hash cannot see.
        code: modules (or packages) whose source is part of the key, e.g. ``["sim"]``.
        name: the task name; default: the function name.
        ignore: arguments left out of the key (e.g. a progress flag).
    """

    def deco(fn: Callable) -> Step:
        return Step(fn, name=name or fn.__name__, version=version, code=tuple(code), ignore=tuple(ignore))

    return deco


def scratch_path(kind: str, **inputs: Any) -> Path:
    """A deterministic working file for a step (e.g. a training checkpoint), keyed by its inputs."""
    key = hashlib.sha256(json.dumps(canonical(inputs, kind), sort_keys=True).encode()).hexdigest()[:32]
    path = settings.ace_home() / "scratch" / f"{kind}-{key}"
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


# --- the execution ledger -------------------------------------------------------------


def _append(path: Path, entry: dict) -> None:
    """Append one JSON line (one write of a short line: whole lines even with several processes)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with _ledger_lock, open(path, "a") as f:
        f.write(json.dumps(entry) + "\n")


def record_execution(step_name: str, key: str, seconds: float) -> None:
    _append(settings.ledger_path(), {"step": step_name, "key": key, "seconds": round(seconds, 3),
                                     "at": time.time(), "cell": current_cell(), "attempt": current_attempt()})


def read_ledger(path: Path | None = None) -> list[dict]:
    """Every recorded execution (or, given ``settings.calls_ledger_path()``, every call), oldest first."""
    try:
        lines = (path or settings.ledger_path()).read_text().splitlines()
    except FileNotFoundError:
        return []
    out = []
    for line in lines:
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


def _manifest_path(cell: str) -> Path:
    h = hashlib.sha256(cell.encode()).hexdigest()[:24]
    return settings.ace_home() / "manifests" / f"{h}.json"


def _manifest_read(cell: str) -> dict:
    try:
        return json.loads(_manifest_path(cell).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {"cell": cell, "steps": {}}


def _manifest_update(cell: str, step_name: str, entry: dict) -> None:
    with _manifest_lock:
        doc = _manifest_read(cell)
        entries = doc["steps"].setdefault(step_name, [])
        if entry not in entries:
            entries.append(entry)
            del entries[:-8]  # a step may run several times per cell (train_mm twice in ace-lsr)
        write_atomic(_manifest_path(cell), json.dumps(doc).encode())


def _why_new(cell: str | None, step_name: str, key: str, code: str, inputs: str) -> str:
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
