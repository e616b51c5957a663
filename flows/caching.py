"""The project-wide way to declare a cached step: ``@step(version=..., code=[...])``.

A step is a Prefect task whose cache key covers exactly what determines its result:

- its inputs, canonicalised (configs by value, :class:`ArtifactRef` by content hash,
  never by path), so equal inputs hash equally in every process;
- its code version: an explicit ``version`` salt plus a hash of the step function's
  source and of the source files of the modules it names in ``code`` (Prefect's own
  ``TASK_SOURCE`` sees only the task body, not the algorithm it calls);
- never the flow-run id, so a new run of the same sweep reuses every finished step.

Results (small values and artifact references) persist as Prefect cache records under
``settings.results_dir()``. Next to each record the step keeps an index of the artifacts
it returned. When a later run finds the record but one of those artifacts is missing or
corrupt, the key moves to a new generation, so Prefect misses and the step recomputes
instead of handing out a dangling reference.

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
def cell_scope(label: str) -> Iterator[None]:
    """Attribute the steps this thread calls to one cell (for manifests, counts, injection)."""
    before = getattr(_local, "cell", None)
    _local.cell = label
    try:
        yield
    finally:
        _local.cell = before


def current_cell() -> str | None:
    return getattr(_local, "cell", None)


def step_counts(cells: set[str], since: float) -> dict[str, Counter]:
    """Calls and executions per cell since a time, from the two ledgers (every process writes them,
    so this counts what process workers did too): {cell: Counter(calls=..., executed=...)}."""
    out: dict[str, Counter] = {c: Counter() for c in cells}
    for kind, entries in (("calls", read_ledger(settings.calls_ledger_path())), ("executed", read_ledger())):
        for e in entries:
            if e.get("cell") in out and e["at"] >= since:
                out[e["cell"]][kind] += 1
    return out


@contextlib.contextmanager
def _key_lock(name: str) -> Iterator[None]:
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

    def __init__(
        self,
        fn: Callable,
        *,
        name: str,
        version: str,
        code: tuple[str, ...],
        ignore: tuple[str, ...],
        retries: int,
    ):
        self.fn = fn
        self.name = name
        self.version = version
        self.code = code
        self.ignore = ignore
        self.retries = retries
        self._signature = inspect.signature(fn)
        self._tasks: dict[str, Any] = {}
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

    def _index_path(self, base: str) -> Path:
        return settings.results_dir() / "ace-index" / f"{self.name}-{base}.json"

    def _read_index(self, base: str) -> dict | None:
        try:
            return json.loads(self._index_path(base).read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None

    def _write_index(self, base: str, generation: int, outputs: list[ArtifactRef] | None, result: Any = None) -> None:
        path = self._index_path(base)
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = {
            "step": self.name,
            "generation": generation,
            "outputs": None if outputs is None else [r.model_dump() for r in outputs],
            "result": None if outputs is None else base64.b64encode(pickle.dumps(result)).decode(),
        }
        tmp = path.with_suffix(f".tmp{os.getpid()}.{threading.get_ident()}")
        tmp.write_text(json.dumps(doc))
        os.replace(tmp, path)

    def cache_key(self, parameters: dict[str, Any]) -> str:
        """The Prefect cache key; moves to a new generation when a stored output went bad."""
        base = self.base_key(parameters)
        index = self._read_index(base)
        generation = 0
        if index is not None:
            generation = index["generation"]
            outputs = index["outputs"]
            if outputs is not None:
                store = ArtifactStore()
                bad = [r for r in map(ArtifactRef.model_validate, outputs) if not store.is_valid(r)]
                if bad:
                    generation += 1
                    log.warning(
                        "step %s: cached output %s is missing or corrupt; recomputing",
                        self.name,
                        ", ".join(map(str, bad)),
                    )
                    self._write_index(base, generation, None)
        return f"{self.name}-{base}-g{generation}"

    # --- execution ------------------------------------------------------------------

    def _execute(self, *args: Any, **kwargs: Any) -> Any:
        parameters = self.bind(*args, **kwargs)
        base = self.base_key(parameters)
        _inject_failure(self.name)
        started = time.time()
        result = self.fn(*args, **kwargs)
        seconds = time.time() - started
        index = self._read_index(base)
        self._write_index(base, index["generation"] if index else 0, collect_refs(result), result)
        record_execution(self.name, base, seconds)
        return result

    def _task(self):
        """The Prefect task, built per result location (``ACE_HOME`` may change in tests)."""
        storage = settings.results_dir()
        key = str(storage)
        if key not in self._tasks:
            from prefect import task

            @functools.wraps(self.fn)
            def run(*args: Any, **kwargs: Any) -> Any:
                return self._execute(*args, **kwargs)

            storage.mkdir(parents=True, exist_ok=True)
            self._tasks[key] = task(
                run,
                name=self.name,
                cache_key_fn=lambda ctx, params: self.cache_key(params),
                persist_result=True,
                result_storage=storage,
                result_serializer="pickle",
                cache_result_in_memory=False,
                retries=self.retries,
            )
        return self._tasks[key]

    @property
    def logs_to_tracking(self) -> bool:
        """Steps whose first argument is ``run_id`` only write to an MLflow run."""
        return next(iter(self._signature.parameters), None) == "run_id"

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        plan = active_plan()
        if plan is not None:
            return self._plan(plan, self.bind(*args, **kwargs))
        memo = getattr(_direct_local, "memo", None)
        if memo is not None:
            return self._direct(memo, self.bind(*args, **kwargs))
        base = self.base_key(self.bind(*args, **kwargs))
        _append(settings.calls_ledger_path(), {"step": self.name, "key": base, "cell": current_cell(),
                                               "at": time.time()})
        self._remember(base, self.bind(*args, **kwargs))
        with _key_lock(f"{self.name}-{base}"):  # one execution of a key at a time, everywhere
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

    def _cached_result(self, base: str) -> tuple[bool, Any, str]:
        index = self._read_index(base)
        if index is None or index.get("outputs") is None:
            return False, None, "new input"
        store = ArtifactStore()
        if any(not store.is_valid(ArtifactRef.model_validate(r)) for r in index["outputs"]):
            return False, None, "missing artifact"
        if index.get("result") is not None:
            return True, pickle.loads(base64.b64decode(index["result"])), ""
        result = self._prefect_record(f"{self.name}-{base}-g{index['generation']}")
        if result is None:
            return False, None, "new input"
        return True, result, ""

    @staticmethod
    def _prefect_record(cache_key: str) -> Any:
        """The value in Prefect's own result record (an index written before it held the result).

        Prefect 3 writes ``{"metadata": ..., "result": base64(cloudpickle)}`` under the cache key
        in the result storage; the pickle serializer's output is readable with ``pickle``.
        """
        try:
            doc = json.loads((settings.results_dir() / cache_key).read_text())
            return pickle.loads(base64.b64decode(doc["result"]))
        except (OSError, ValueError, KeyError, pickle.UnpicklingError):
            return None

    def _plan(self, plan: Plan, parameters: dict[str, Any]) -> Any:
        cell = current_cell()
        estimate = plan._estimates.get(self.name)
        key = self.base_key(parameters)  # pending inputs hash by their producer's key: still deterministic
        if is_pending(parameters):
            status, reason, hit, result = "compute", "upstream recomputes", False, None
        else:
            hit, result, reason = self._cached_result(key)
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

    def submit(self, *args: Any, **kwargs: Any):
        return self._task().submit(*args, **kwargs)


def step(
    *,
    version: str,
    code: Iterable[str] = (),
    name: str | None = None,
    ignore: Iterable[str] = (),
    retries: int = 0,
) -> Callable[[Callable], Step]:
    """Declare a cached step.

    Args:
        version: bump when the step's meaning changes in a way the code hash cannot see.
        code: modules (or packages) whose source is part of the key, e.g. ``["sim"]``.
        name: the task name; default: the function name.
        ignore: arguments left out of the key (e.g. a progress flag).
        retries: Prefect retries on failure.
    """

    def deco(fn: Callable) -> Step:
        return Step(
            fn,
            name=name or fn.__name__,
            version=version,
            code=tuple(code),
            ignore=tuple(ignore),
            retries=retries,
        )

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
                                     "at": time.time(), "cell": current_cell()})


def read_ledger(path: Path | None = None) -> list[dict]:
    """Every recorded execution (or, given ``settings.calls_ledger_path()``, every call), oldest first."""
    try:
        lines = (path or settings.ledger_path()).read_text().splitlines()
    except FileNotFoundError:
        return []
    return [json.loads(line) for line in lines if line.strip()]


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
        path = _manifest_path(cell)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}.{threading.get_ident()}")
        tmp.write_text(json.dumps(doc))
        os.replace(tmp, path)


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
