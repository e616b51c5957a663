"""Ending a home's or a process's Prefect runs, found by their tags (ops/session.py tags every
flow and task run a process creates with its home and its process)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

PAGE = 200  # the API's largest page


def _read_all(read: Callable[..., list], **filters: Any) -> list:
    """Every page of a query, read before any run changes state (which would shift the pages)."""
    found: list = []
    while batch := read(**filters, limit=PAGE, offset=len(found)):
        found += batch
    return found


def end_prefect_runs(tag: str, state: str, message: str, keep: Callable[[Any], bool] | None = None) -> tuple[int, int]:
    """Set the RUNNING or PENDING flow runs tagged ``tag`` (only those ``keep`` accepts, if
    given) and their live task runs to ``state`` (``crashed`` or ``cancelled``); returns the
    counts. Task runs are found through those flow runs and by their own tags: one created
    after its flow run was ended (a cell starting as a signal came) has no live flow run to be
    found by."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (
        FlowRunFilter,
        FlowRunFilterId,
        FlowRunFilterState,
        FlowRunFilterStateType,
        FlowRunFilterTags,
        TaskRunFilter,
        TaskRunFilterState,
        TaskRunFilterStateType,
        TaskRunFilterTags,
    )
    from prefect.client.schemas.objects import StateType
    from prefect.states import Cancelled, Crashed

    make = {"crashed": Crashed, "cancelled": Cancelled}[state]
    live = [StateType.RUNNING, StateType.PENDING]
    accept = keep or (lambda run: True)
    with get_client(sync_client=True) as client:
        runs = [r for r in _read_all(client.read_flow_runs, flow_run_filter=FlowRunFilter(
            tags=FlowRunFilterTags(all_=[tag]), state=FlowRunFilterState(type=FlowRunFilterStateType(any_=live))))
            if accept(r)]
        live_tasks = TaskRunFilterState(type=TaskRunFilterStateType(any_=live))
        tasks = {t.id: t for t in _read_all(client.read_task_runs, task_run_filter=TaskRunFilter(
            tags=TaskRunFilterTags(all_=[tag]), state=live_tasks)) if accept(t)}
        for i in range(0, len(runs), PAGE):
            of_runs = FlowRunFilter(id=FlowRunFilterId(any_=[r.id for r in runs[i : i + PAGE]]))
            tasks |= {t.id: t for t in _read_all(client.read_task_runs, flow_run_filter=of_runs,
                                                   task_run_filter=TaskRunFilter(state=live_tasks))}
        for task_id in tasks:
            client.set_task_run_state(task_id, make(message=message), force=True)
        for r in runs:
            client.set_flow_run_state(r.id, make(message=message), force=True)
    return len(runs), len(tasks)
