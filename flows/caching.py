"""The project-wide way to declare a cached step: ``@step(version=...)``.

A step is a Prefect task whose cache key covers exactly what determines its result
(flows/keys.py): its inputs, canonicalised (configs by value, :class:`ArtifactRef` by content
hash, never by path); its code, the step function and every project module it reaches,
found by itself (no list to keep up to date), plus an explicit ``version`` for deliberate
bumps; never the flow-run id, so a new run of the same sweep reuses every finished step.

Results (small values and artifact references) are kept in one place: a record per key in
the store's ``records`` area (``settings.results_dir()/ace-index`` by default, or the shared
S3 bucket: storage/settings.py), holding the step's outputs, its pickled result and which host,
CPU and versions computed it, written after the artifacts it names and created only if none
exists. The record is the commit point: a kill before it re-executes the step, a kill after it
never does, and of two hosts that computed one key the first to commit wins for both. A
record that does not load, or whose artifacts are missing or corrupt, is a miss (with a
warning naming it) and the step recomputes instead of handing out a dangling reference.
Prefect runs each step as a task (visible in its UI, tagged ``cached`` on a hit) but keeps
no cache or result of its own, so there is no second record to disagree with the first.

Concurrency: a call holds a file lock on its key (flows/ledger.py), so when several threads,
processes or workers on one file system need the same step at once it executes once and the
others wait and then hit the cache. What ran is written to the ledgers (flows/ledger.py);
plans and direct calls are in flows/plan.py.

Failure injection, for tests and for trying resume by hand: ``ACE_FAIL_STEP=<step name>``
(optionally ``<step name>:<text in the cell label>``) makes that step raise
:class:`InjectedFailure` instead of running.
"""

from __future__ import annotations

import base64
import contextlib
import functools
import inspect
import json
import logging
import os
import pickle
import time
import typing
from collections.abc import Callable, Iterable
from typing import Any

from flows.artifacts import ArtifactRef, ArtifactStore, collect_refs
from flows.keys import canonical, code_hash, digest
from flows.ledger import (
    append,
    code_changed,
    current_attempt,
    current_cell,
    key_lock,
    manifest_update,
    record_execution,
    why_new,
)
from flows.plan import Plan, PlannedStep, active_plan, direct_memo, is_pending, placeholder
from flows.tracking import computed_by, refuse_if_stopping
from storage import StorageError, settings, slots

log = logging.getLogger(__name__)



def note_step(err: BaseException, name: str) -> None:
    """Mark an exception with the step it came from (once: the innermost step)."""
    if failed_step(err) is None:
        err.add_note(f"in step {name}")


def failed_step(err: BaseException) -> str | None:
    """The step an exception came from (:func:`note_step`), if any."""
    for note in getattr(err, "__notes__", []):
        if note.startswith("in step "):
            return note.removeprefix("in step ")
    return None


def failure_line(err: BaseException) -> str:
    """One line: the step, the error's type and the first line of its message."""
    first = (str(err).strip().splitlines() or [""])[0]
    step = failed_step(err)
    return f"{'step ' + step + ': ' if step else ''}{type(err).__name__}: {first[:300]}"

class InjectedFailure(RuntimeError):
    """Raised by a step named in ``ACE_FAIL_STEP`` (tests, and trying resume by hand)."""


def return_freed_memory() -> None:
    """Hand the memory a step freed back to the system (glibc's ``malloc_trim``; nothing elsewhere).

    A step runs in a Prefect worker thread, and glibc gives each thread an arena of its own; a
    step's big buffers (its datasets' images, 30 MB each at the default size, its batches) are freed
    into that arena when it returns, and stay part of the process's resident memory while other
    blocks in the arena keep it from shrinking. A sweep runs hundreds of steps in many threads, so
    that memory added up (a cold 5-seed Table I ended at 4.65 GiB; a 4-cell sweep's peak fell from
    2.36 to 1.36 GiB with this: docs/performance.md, section 8). ``malloc_trim(0)`` returns every
    free page of every arena, holding each arena's lock a moment: 74 ms with 4 GiB allocated and
    nothing to give back, 0.52 s giving back 1.9 GiB freed in 64 kB blocks (measured here), against
    steps of seconds to minutes."""
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


def _glibc() -> Any:
    """The C library this process runs on, if it has ``malloc_trim`` (glibc); else None. Its own
    symbols (``CDLL(None)``), so no search for a library file: ``ctypes.util.find_library`` runs
    ``ldconfig`` in a subprocess, 6 ms of every process's start-up here."""
    import ctypes

    try:
        libc = ctypes.CDLL(None)
    except (OSError, TypeError):  # TypeError: Windows has no process-wide symbol table
        return None
    return libc if hasattr(libc, "malloc_trim") else None  # musl and macOS have none: nothing to trim


_LIBC = _glibc()


def _inject_failure(step_name: str) -> None:
    spec = os.environ.get("ACE_FAIL_STEP", "")
    if not spec:
        return
    name, _, where = spec.partition(":")
    if name == step_name and (not where or where in (current_cell() or "")):
        raise InjectedFailure(f"ACE_FAIL_STEP={spec}: injected failure in step {step_name}")


class Step:
    """A cached step; call it like the function inside a flow, or ``.fn(...)`` to bypass Prefect."""

    def __init__(self, fn: Callable, *, name: str, version: str, ignore: tuple[str, ...]):
        self.fn = fn
        self.name = name
        self.version = version
        self.ignore = ignore
        self._signature = inspect.signature(fn)
        self._task_obj: Any = None
        functools.update_wrapper(self, fn)

    # --- keys -----------------------------------------------------------------------

    @property
    def code_hash(self) -> str:
        return code_hash(self.fn)

    def base_key(self, parameters: dict[str, Any]) -> str:
        parameters = self.bind(**parameters)  # Prefect may leave defaults out; the key must not care
        inputs = {k: v for k, v in parameters.items() if k not in self.ignore}
        doc = {
            "step": self.name,
            "version": self.version,
            "code": self.code_hash,
            "inputs": canonical(inputs, f"step {self.name}"),
        }
        return digest(doc, 40)

    def bind(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        bound = self._signature.bind(*args, **kwargs)
        bound.apply_defaults()
        return dict(bound.arguments)

    # --- the result store: one record per key, committed last ----------------------------

    def _record_key(self, base: str) -> str:
        return f"{self.name}-{base}.json"

    def lookup(self, base: str) -> tuple[bool, Any, str]:
        """``(hit, result, reason)``: the committed result of this key when its record loads and
        every artifact it names is intact; otherwise a miss and why (``new input``, ``missing
        artifact``). A record that does not load is a miss with a warning naming it."""
        records = settings.backend("records")
        try:
            doc = json.loads(records.read(self._record_key(base)))
            result = pickle.loads(base64.b64decode(doc["result"]))
            outputs = [ArtifactRef.model_validate(r) for r in doc["outputs"]]
        except FileNotFoundError:
            return False, None, "new input"
        except StorageError:
            raise
        except Exception as err:  # noqa: BLE001 - a damaged record is recomputed, never fatal
            log.warning("step %s: cache record %s/%s does not load (%s: %s); recomputing", self.name, records.url,
                        self._record_key(base), type(err).__name__, err)
            return False, None, "new input (damaged cache record)"
        store = ArtifactStore()
        bad = [r for r in outputs if not store.is_valid(r)]
        if bad:
            log.warning("step %s: cached output %s is missing or corrupt; recomputing", self.name,
                        ", ".join(map(str, bad)))
            return False, None, "missing artifact"
        return True, result, ""

    def _commit(self, base: str, result: Any, seconds: float) -> Any:
        """Make the result the key's committed one, once for every host that shares the store, and
        return the committed result: this one, or the one another process committed first.

        The order that makes a kill at any instant safe: the artifacts are durable before (the
        store fsyncs or PUTs them whole), the record is the commit point (created only if none
        exists: a hard link, or an S3 put with ``If-None-Match``), the ledger line comes after (a
        kill just before it loses one line of counts, never a result). A record that exists but
        is no hit (damaged, or naming a lost artifact) is deleted and the create tried again, so
        a good record another host commits meanwhile is taken, not overwritten."""
        doc = {"step": self.name, "key": base, "outputs": [r.model_dump() for r in collect_refs(result)],
               "result": base64.b64encode(pickle.dumps(result)).decode(), "seconds": round(seconds, 3),
               "at": time.time(), "cell": current_cell(), "computed_by": computed_by()}
        records, key, data = settings.backend("records"), self._record_key(base), json.dumps(doc).encode()
        for _ in range(3):
            if records.create(key, data):
                return result
            hit, theirs, _ = self.lookup(base)
            if hit:  # another process (another host) committed first: its result is the key's
                return theirs
            records.delete(key)  # damaged, or naming a lost artifact: out of the way, then create again
        records.write(key, data)  # still no good record after three tries: this one
        return result

    # --- execution ------------------------------------------------------------------

    def _run(self, *args: Any, **kwargs: Any) -> Any:
        """The Prefect task's body: the committed result if there is one, else execute and commit."""
        base = self.base_key(self.bind(*args, **kwargs))
        hit, result, _ = self.lookup(base)
        if hit:
            return result
        started = time.time()
        try:
            _inject_failure(self.name)
            result = self.fn(*args, **kwargs)
        except Exception as err:
            note_step(err, self.name)
            raise
        finally:
            return_freed_memory()
        seconds = time.time() - started
        result = self._commit(base, result, seconds)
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
        memo = direct_memo()
        if memo is not None:
            return self._direct(memo, parameters)
        refuse_if_stopping(f"step {self.name}")
        base = self.base_key(parameters)
        append(settings.calls_ledger_path(), {"step": self.name, "key": base, "cell": current_cell(),
                                               "attempt": current_attempt(), "at": time.time()})
        self._remember(base, parameters)
        # One execution of a key at a time, everywhere. A deferring cell (a work pool's) gives up
        # only at a step still to compute: another reading a cached one holds the lock a moment.
        computing = slots.is_deferring() and not self.lookup(base)[0]
        with key_lock(f"{self.name}-{base}", may_defer=computing):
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
        return digest(canonical(inputs, self.name), 16)

    def _remember(self, base: str, parameters: dict[str, Any]) -> None:
        """Record, per cell, the key this step had, to explain later why it recomputes."""
        cell = current_cell()
        if cell is None:
            return
        manifest_update(cell, self.name, {"key": base, "code": self.code_hash[:16],
                                           "inputs": self._inputs_hash(parameters)})

    def _plan(self, plan: Plan, parameters: dict[str, Any]) -> Any:
        cell = current_cell()
        estimate = plan._estimates.get(self.name)
        key = self.base_key(parameters)  # pending inputs hash by their producer's key: still deterministic
        if is_pending(parameters):
            status, reason, hit, result = "compute", "upstream recomputes", False, None
            if code_changed(cell, self.name, self.code_hash[:16]):
                reason = "changed code; upstream recomputes"
        else:
            hit, result, reason = self.lookup(key)  # validated: records load, artifacts intact
            status = "cached" if hit else "compute"
            if not hit and reason == "new input":
                reason = why_new(cell, self.name, key, self.code_hash[:16], self._inputs_hash(parameters))
        if status == "compute" and key in plan._seen:
            status, reason = "shared", "computed by an earlier cell of this plan"
        plan._seen.add(key)
        plan.steps.append(PlannedStep(cell, self.name, key, status, reason,
                                      estimate if status == "compute" else None))
        if hit:
            return result
        hints = typing.get_type_hints(self.fn)
        return placeholder(hints.get("return"), f"{self.name}:{key}")


def step(*, version: str, name: str | None = None, ignore: Iterable[str] = ()) -> Callable[[Callable], Step]:
    """Declare a cached step.

    Args:
        version: bump when the step's meaning changes in a way its code cannot show (the code
            it reaches is part of the key by itself, flows/keys.py).
        name: the task name; default: the function name.
        ignore: arguments left out of the key (e.g. a progress flag).
    """

    def deco(fn: Callable) -> Step:
        return Step(fn, name=name or fn.__name__, version=version, ignore=tuple(ignore))

    return deco
