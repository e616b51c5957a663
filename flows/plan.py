"""Running a pipeline without running its steps: plans (``ace plan``) and direct calls.

Inside :func:`planning` a step call executes nothing: it returns the cached result when there
is one, or a placeholder of its return type whose artifact references are marked pending,
and records what it would do and why (:class:`Plan`). Inside :func:`direct` steps are plain
function calls (no Prefect, no store, no ledgers).
"""

from __future__ import annotations

import contextlib
import threading
import types
import typing
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel

from flows.artifacts import ArtifactRef, collect_refs
from flows.keys import PENDING
from flows.ledger import median_seconds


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
    memo: dict[str, Any] = {}
    _direct_local.memo = memo
    try:
        yield memo
    finally:
        _direct_local.memo = None


def direct_memo() -> dict[str, Any] | None:
    """The memo of the active :func:`direct` block of this thread, if any."""
    return getattr(_direct_local, "memo", None)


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


