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
the step's name, key and duration. Tests use it to prove what ran; sweeps use it to
count executed steps against the naive count and to estimate times.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import inspect
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from flows import settings
from flows.artifacts import ArtifactRef, ArtifactStore, collect_refs

log = logging.getLogger(__name__)
_ledger_lock = threading.Lock()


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

    def _write_index(self, base: str, generation: int, outputs: list[ArtifactRef] | None) -> None:
        path = self._index_path(base)
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = {
            "step": self.name,
            "generation": generation,
            "outputs": None if outputs is None else [r.model_dump() for r in outputs],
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
        started = time.time()
        result = self.fn(*args, **kwargs)
        seconds = time.time() - started
        index = self._read_index(base)
        self._write_index(base, index["generation"] if index else 0, collect_refs(result))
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

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self._task()(*args, **kwargs)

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


def record_execution(step_name: str, key: str, seconds: float) -> None:
    line = json.dumps({"step": step_name, "key": key, "seconds": round(seconds, 3), "at": time.time()})
    path = settings.ledger_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    with _ledger_lock, open(path, "a") as f:
        f.write(line + "\n")


def read_ledger() -> list[dict]:
    """Every recorded execution, oldest first."""
    try:
        lines = settings.ledger_path().read_text().splitlines()
    except FileNotFoundError:
        return []
    return [json.loads(line) for line in lines if line.strip()]
