"""A sweep's cells as flow runs of the ``ace-run/cell`` deployment on a work pool (``dispatch:
deployment``): how many run at once (:func:`pool_capacity`), the submission of one cell and the
wait for it (:func:`run_on_worker`), with its idempotency, resubmission and deferral.

Where the work pool has room for ``n`` cells, the sweep holds ``n`` slots (storage/slots.py), as a
local sweep holds one per share of its cores: a cell is submitted while it holds one. A cell whose
flow run reaches a step another cell is computing, while cells wait for a slot, ends deferred; its
slot is lent until the step's lock is free, then the cell is submitted again.
"""

import inspect
import logging
import os
import time
from typing import Any

from configs.schema import ExperimentConfig
from flows import tracking
from flows.ace_flow import DEFERRED, DEFERRED_PREFIX, runtime
from flows.ledger import key_lock
from storage import settings, slots

log = logging.getLogger(__name__)


CELL_DEPLOYMENT = "ace-run/cell"  # the deployment a worker runs cells from (ops/stack.py deploys it)


class NoCellDeployment(LookupError):
    """The Prefect server has no ``ace-run/cell`` deployment to run a sweep's cells from."""


def pool_capacity() -> int | None:
    """How many cells the cell deployment's work pool runs at once, now: its concurrency limit,
    else, for a pool of process workers (each runs one flow run at a time: ``ace stack``, compose
    and docs/stack.md start them with ``--limit 1``), its online workers; None when neither says
    (a pool whose worker starts a job per flow run, without a limit). A worker of that pool
    running this sweep's own flow run takes one of them.

    Raises:
        NoCellDeployment: the server has no cell deployment (before any cell is submitted).
    """
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import WorkerFilter, WorkerFilterStatus
    from prefect.context import FlowRunContext
    from prefect.exceptions import ObjectNotFound

    with get_client(sync_client=True) as client:
        try:
            deployment = client.read_deployment_by_name(CELL_DEPLOYMENT)
        except ObjectNotFound:
            raise NoCellDeployment(f"dispatch: deployment needs the {CELL_DEPLOYMENT} deployment on the Prefect server "
                                   f"at {client.api_url}: start a stack (ace stack up) or deploy it (prefect deploy "
                                   "--name cell)") from None
        if deployment.work_pool_name is None:
            return None
        pool = client.read_work_pool(deployment.work_pool_name)
        if pool.concurrency_limit is not None:
            n = pool.concurrency_limit
        elif pool.type == "process":
            online = WorkerFilter(status=WorkerFilterStatus(any_=["ONLINE"]))
            n = len(client.read_workers_for_work_pool(pool.name, worker_filter=online))
        else:
            return None
    ctx = FlowRunContext.get()
    if ctx is not None and ctx.flow_run is not None and ctx.flow_run.work_pool_name == pool.name:
        n -= 1  # the sweep itself holds one of the pool's workers while it waits for its cells
    return max(1, n)


class CellFailed(RuntimeError):
    """A cell's flow run on a worker did not complete."""


CELL_RESUBMISSIONS = 2  # a cell whose flow run crashed (its worker died) is submitted again, twice at most
PENDING_LIMIT_S = 180  # a flow run a worker took but never started (it died first) is crashed after this
DEFER_BACKOFF_S = 5.0  # a deferred cell whose step lock is free at once waits this long before its next submission


def wait_for_flow_run(flow_run_id: Any, poll_s: float = 2.0) -> Any:
    """The flow run once it is final. One left Pending (a worker took it, then died before its
    process started, so no heartbeat ever came for ops/automations.py to miss) for
    :data:`PENDING_LIMIT_S` is set Crashed here; one Running without heartbeats is crashed by the
    stack's automation. A Scheduled one waits for a free worker as long as it takes."""
    from prefect.client.orchestration import get_client
    from prefect.states import Crashed

    with get_client(sync_client=True) as client:
        while True:
            fr = client.read_flow_run(flow_run_id)
            state = fr.state
            if state is not None and state.is_final():
                return fr
            if state is not None and state.is_pending() and time.time() - state.timestamp.timestamp() > PENDING_LIMIT_S:
                # not forced: Prefect's rules refuse it if the run started meanwhile
                client.set_flow_run_state(flow_run_id, Crashed(message=f"Pending for {PENDING_LIMIT_S} s: its worker "
                                                                       "never started it"))
            time.sleep(poll_s)


def run_on_worker(cfg: ExperimentConfig, parent: str, label: str, attempt: str, logger: Any = log) -> dict:
    """Run one cell as a flow run of the ``ace-run/cell`` deployment and wait for it. The cell's
    config comes resolved by this client (its precision), and the worker refuses it unless it runs
    this client's Python, torch and project code (:func:`flows.ace_flow.refuse_other_runtime`).

    Each submission has an idempotency key (the sweep's MLflow parent run, the cell, the code and
    a submission number), so a resumed sweep finds the flow run it submitted before instead of
    creating a second while that one still runs, and waits for it. One that ended in an earlier
    attempt is passed over (the cell runs anew: its steps are cached if their results are still
    there). A flow run of this attempt that crashed (its worker died: ops/automations.py marks
    it) is submitted again, up to :data:`CELL_RESUBMISSIONS` times; one that failed fails the cell.

    While another cell waits for a slot and the locks are a service every host shares
    (``ACE_LOCK_URL``), the flow run defers (``ace_run``'s ``defer``): one that ended at a step
    another cell computes gives its slot up until that step's lock is free
    (:func:`flows.ledger.key_lock`), then the cell is submitted again (its finished steps cached)."""
    from prefect.deployments import run_deployment

    client = runtime()
    base = tracking.run_key("cell-submission", {"parent": parent, "cell": label, "code": client["code"]})
    crashed = 0
    for number in range(1000):  # the numbers earlier attempts used are passed over
        parameters: dict[str, Any] = {"config": cfg.model_dump(mode="json"), "parent_run_id": parent, "cell": label,
                      "attempt": attempt, "client": client}
        if settings.lock_url() and slots.others_wait():  # only a lock every host shares can be waited for here
            parameters.update(defer=True, resubmitter=f"{tracking.HOST}:{os.getpid()}")
        fr = run_deployment(CELL_DEPLOYMENT, parameters=parameters, flow_run_name=label.replace("/", "-"), timeout=0,
                            as_subflow=True, idempotency_key=f"{base}-{number}")
        assert not inspect.isawaitable(fr)  # called from sync code: Prefect returns the flow run here
        ours = (fr.parameters or {}).get("attempt") == attempt
        if not ours and fr.state is not None and fr.state.is_final():
            continue  # an earlier attempt's run that ended (even completed: what it made may be gone): a new one
        fr = wait_for_flow_run(fr.id)  # ours, or an earlier attempt's still running: wait for it
        state = fr.state
        if state is not None and state.is_completed() and state.name == DEFERRED:
            lock = (state.message or "").removeprefix(DEFERRED_PREFIX)
            logger.info("cell %s waits for step lock %s, its slot given to another cell", label, lock)
            began = time.monotonic()
            with key_lock(lock):  # the slot is lent while another holds it
                pass
            if time.monotonic() - began < 1.0:
                with slots.given_up():  # free already: the step is done, or its holder between steps
                    time.sleep(DEFER_BACKOFF_S)
            continue
        if state is not None and state.is_completed():
            return {"flow_run_id": str(fr.id), "submissions": number + 1}
        ended = f"{state.type.value}: {state.message}" if state is not None else "without a state"
        if state is not None and state.is_crashed() and crashed < CELL_RESUBMISSIONS:
            crashed += 1
            logger.warning("cell %s: flow run %s crashed (%s); submitting it again", label, fr.name, state.message)
            continue
        raise CellFailed(f"flow run {fr.name} ended {ended}")
    raise CellFailed(f"cell {label}: no submission number left")
