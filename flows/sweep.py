"""Sweeps: every cell (framework x ratio x seed) of a sweep config as a child flow run.

- Cells run on a bounded thread pool: ``max_concurrency`` cells at once (default: cores //
  ``compute.threads``, and a spare one: :func:`concurrency`); every model step sets its own
  thread count from the config, so a cell's numbers do not depend on how many run beside it;
  they start round-robin over (ratio, seed) (:func:`interleave`).
- A failed cell does not stop the others; the sweep ends failed, after everything that
  could run has run, with a summary of what failed and why.
- Steps several cells need execute once (the cache plus a per-key lock, see
  ``flows/caching.py``); the sweep counts executed steps against the naive count (every
  call) and logs both.
- MLflow: one parent run per sweep (found by its key tag), one child run per cell; a
  re-run of the same sweep reuses them, and cached logging steps log nothing twice.
- Progress: cells done / cached / running / failed, on the terminal and as a Prefect
  progress artifact plus a Markdown table artifact.
- After the cells, the report (``flows/report.py``) is written and logged to the parent.
"""

# No ``from __future__ import annotations`` here: Prefect builds the deployment's parameter
# model from ace_sweep's signature, which needs real (not string) annotations.
import concurrent.futures
import contextlib
import contextvars
import logging
import os
import threading
import time
import traceback
import uuid
from dataclasses import dataclass, field
from typing import Any

import yaml
from prefect import flow, get_run_logger

from configs.loader import expand
from configs.schema import ExperimentConfig, SweepConfig
from flows import report, tracking
from flows.ace_flow import ace_run, on_this_machine
from flows.caching import failure_line
from flows.ledger import cell_scope, step_counts
from flows.plan import Plan
from flows.sweep_plan import cell_label, cell_runs, plan_summary, plan_sweep, sweep_key, up_to_date_cells
from flows.sweep_progress import Outcome, Progress, live_display
from flows.work_pool import pool_capacity, run_on_worker
from storage import slots

log = logging.getLogger(__name__)
POOL_POLL_S = 30.0  # how often a sweep on a work pool reads the pool's capacity again
SPARE_CELLS = 1  # cells at once beyond the cores' share: docs/performance.md, section 11, item 3


def concurrency(sweep: SweepConfig, cells: list[ExperimentConfig]) -> int:
    """Cells at once on this machine: ``max_concurrency``, else as many as the cores hold at the
    cells' ``compute.threads`` each (the thread count is config, never the machine's), plus
    :data:`SPARE_CELLS`. The spare cell can compute while another is between two steps or waits
    for the interpreter lock (the cells are threads of one process); measured on a cold ``table1``
    on 2 cores: 0.94 of the wall-clock with 3 at once against 2, the same bytes in every artifact."""
    cores = os.cpu_count() or 1
    threads = max((c.compute.threads for c in cells), default=1)
    return max(1, min(len(cells), sweep.max_concurrency or cores // threads + SPARE_CELLS))


def interleave(cells: list[ExperimentConfig]) -> list[ExperimentConfig]:
    """The order to start cells in: round-robin over (ratio, seed), so the cells that run at
    the same time mostly need different first steps (each its own first MM) instead of
    waiting for one shared training; within a (ratio, seed) the sweep's order is kept."""
    groups: dict[tuple[float, int], list[ExperimentConfig]] = {}
    for c in cells:
        groups.setdefault((c.ratio, c.seed), []).append(c)
    lanes = list(groups.values())
    return [lane[i] for i in range(max(map(len, lanes), default=0)) for lane in lanes if i < len(lane)]


class SweepFailed(RuntimeError):
    """Some cells failed; the message lists them. Everything else ran."""


def open_parent(sweep: SweepConfig, cells: list[ExperimentConfig]) -> str:
    exp_id = tracking.experiment_id(cells[0].mlflow.experiment)
    run_id, created = tracking.get_or_create_run(
        exp_id, sweep_key(sweep, cells), f"sweep__{sweep.name}",
        tags={"ace.sweep": sweep.name, "profile": sweep.profile, **tracking.code_version_tags()},
        params={"sweep.frameworks": ",".join(sweep.frameworks), "sweep.ratios": ",".join(map(str, sweep.ratios)),
                "sweep.seeds": ",".join(map(str, sweep.seeds)), "sweep.profile": sweep.profile,
                "sweep.overrides": " ".join(sweep.overrides) or "-", "sweep.n_cells": len(cells)},
    )
    if created:
        c = tracking.client()
        c.log_text(run_id, yaml.safe_dump(sweep.model_dump(mode="json"), sort_keys=False), "sweep.yaml")
        c.log_dict(run_id, tracking.package_versions(), "environment/packages.json")
    else:
        tracking.set_tags(run_id, tracking.code_version_tags())
    return run_id


@flow(name="ace-sweep", flow_run_name="{sweep.name}", log_prints=True)
def ace_sweep(sweep: SweepConfig) -> dict[str, Any]:
    """Run every cell of a sweep, then its report; fails at the end if any cell failed."""
    logger = get_run_logger()
    began = time.time()  # the sweep's own time (plan, cells, report), apart from the command's start-up
    cells = [on_this_machine(c) for c in expand(sweep)]  # precision resolved once, here: one for every cell
    n_workers = cells_at_once(sweep, cells)  # on a work pool: refused here if the server has no cell deployment
    parent = open_parent(sweep, cells)
    attempt = uuid.uuid4().hex  # this run's steps are counted under it, whoever else works here
    logger.info("sweep %s: %d cells, %d at once; MLflow parent run %s", sweep.name, len(cells), n_workers, parent)
    runs = cell_runs(sweep)
    plan = plan_sweep(sweep, runs)
    logger.info(plan_summary(plan))  # tell the user what will recompute, and why
    skip = up_to_date_cells(plan, runs)
    sweep_run = SweepAttempt.begin(sweep, cells, parent, attempt, logger)
    started = time.time()
    sweep_run.skip_up_to_date(skip)
    sweep_run.run_cells(start_order(sweep, cells, skip), plan, n_workers)
    naive, executed = step_totals(sweep_run, plan, skip)
    metrics = {"sweep/cells": len(cells), "sweep/cells_failed": len(sweep_run.failures),
               "sweep/cells_cached": sweep_run.progress.cached, "sweep/steps_naive": naive,
               "sweep/steps_executed": executed, "sweep/steps_cached": naive - executed,
               "sweep/wall_seconds": round(time.time() - started, 2)}
    sweep_run.summarise(naive, executed)
    log_sweep_metrics(parent, metrics, executed)
    summary = close_sweep(sweep, parent, sweep_run.failures, metrics)
    return {**summary, "sweep_seconds": round(time.time() - began, 2)}


def cells_at_once(sweep: SweepConfig, cells: list[ExperimentConfig]) -> int:
    """How many cells run at once: :func:`concurrency`'s share of this machine, or, dispatched to
    a work pool, ``max_concurrency`` if set, else what the pool runs at once
    (:func:`flows.work_pool.pool_capacity`; every cell where it does not say)."""
    if sweep.dispatch != "deployment":
        return concurrency(sweep, cells)
    capacity = pool_capacity()  # raises, before anything is created, where the server has no cell deployment
    return min(len(cells), sweep.max_concurrency or capacity or len(cells))


def start_order(sweep: SweepConfig, cells: list[ExperimentConfig], skip: dict[str, str]) -> list[ExperimentConfig]:
    """The cells to run (all but the up-to-date ones, ``skip``), in the order they start (:func:`interleave`)."""
    return interleave([c for c in cells if cell_label(sweep, c) not in skip])


@dataclass
class SweepAttempt:
    """One attempt at a sweep while its cells run: where they log (the MLflow ``parent`` run),
    the ``attempt`` id their steps are counted under, the progress shown, and each finished
    cell's result or failure (by cell label, in the order they finished)."""

    sweep: SweepConfig
    labels: set[str]  # every cell's label
    parent: str
    attempt: str
    logger: Any
    progress: Progress
    progress_id: Any  # the Prefect progress artifact
    results: dict[str, dict] = field(default_factory=dict)
    failures: dict[str, str] = field(default_factory=dict)  # label -> one line: why

    @classmethod
    def begin(cls, sweep: SweepConfig, cells: list[ExperimentConfig], parent: str, attempt: str,
              logger: Any) -> "SweepAttempt":
        """Every cell waiting, and the sweep's Prefect progress artifact at 0 %."""
        from prefect.artifacts import create_progress_artifact

        labels = [cell_label(sweep, c) for c in cells]
        progress = Progress(total=len(cells), rows=dict.fromkeys(labels, "waiting"))
        progress_id = create_progress_artifact(0.0, key=_artifact_key(sweep, "progress"),
                                               description=f"sweep {sweep.name}: share of cells finished")
        return cls(sweep, set(labels), parent, attempt, logger, progress, progress_id)

    def skip_up_to_date(self, skip: dict[str, str]) -> None:
        """The up-to-date cells ({label: MLflow run id}) count as cached, with their runs as results."""
        for label, run_id in skip.items():
            self.results[label] = {"mlflow_run_id": run_id, "skipped": True}
            self.progress.up_to_date(label)
        if skip:
            self.logger.info("%d of %d cells are up to date (every step cached, MLflow run finished): not run "
                             "again", len(skip), self.progress.total)
            self.logger.info(self.progress.line())

    def run_cells(self, todo: list[ExperimentConfig], plan: Plan, n_workers: int) -> None:
        """Run ``todo``, ``n_workers`` at a time, recording each cell as it finishes; an abort
        (SIGTERM, Ctrl-C) does not wait for the running cells (:func:`_no_wait_on_abort`). Here,
        each cell has a thread and computes while it holds one of ``n_workers`` slots, in
        ``todo``'s order, lent while it waits for another's step (storage/slots.py). On a work
        pool a slot is a flow run submitted; a cell that reaches a step another cell computes
        ends deferred while other cells wait, and its slot is lent until that step's lock is
        free (:func:`run_on_worker`)."""
        shares = slots.Slots(n_workers)
        self.progress.waiting = lambda: {cell_label(self.sweep, todo[rank]) for rank in shares.lending()}
        pool = concurrent.futures.ThreadPoolExecutor(max(1, len(todo)), "cell")
        with live_display(self.progress, self.attempt, plan, n_workers, self.logger), \
                _no_wait_on_abort(pool, shares), self._following_the_pool(shares, len(todo)):
            futures = {pool.submit(contextvars.copy_context().run, self.dispatch, cfg, shares.held(rank)): cfg
                       for rank, cfg in enumerate(todo)}
            for fut in concurrent.futures.as_completed(futures):
                self.record(cell_label(self.sweep, futures[fut]), fut)

    @contextlib.contextmanager
    def _following_the_pool(self, shares: slots.Slots, cells: int, every_s: float = POOL_POLL_S):
        """Dispatched to a work pool without ``max_concurrency``: the slots follow the pool's
        capacity (workers that start or stop while the sweep runs), read every ``every_s``."""
        stop = threading.Event()

        def follow() -> None:
            while not stop.wait(every_s):
                with contextlib.suppress(Exception):  # an unreachable server for a moment: keep the last count
                    if (n := pool_capacity()) is not None and min(cells, n) != shares.n:
                        self.logger.info("the work pool runs %d cells at once now (%d to run)", n, cells)
                        shares.resize(min(cells, n))

        following = self.sweep.dispatch == "deployment" and not self.sweep.max_concurrency
        thread = threading.Thread(target=contextvars.copy_context().run, args=(follow,), name="pool-capacity",
                                  daemon=True)  # in the flow run's context: pool_capacity knows where it runs
        if following:
            thread.start()
        try:
            yield
        finally:
            stop.set()

    def dispatch(self, cfg: ExperimentConfig, share: contextlib.AbstractContextManager) -> dict:
        """Run one cell (on a cell thread) holding its ``share`` of the machine: a child flow run
        here, or a flow run on the work pool."""
        label = cell_label(self.sweep, cfg)
        # refused once stopping (a freed slot must not start the next one), and a start in flight
        # until the cell's flow body begins
        with share, tracking.starting_cell(f"cell {label}"):
            self.progress.started(label)
            if self.sweep.dispatch == "deployment":  # a flow run on the work pool (ace stack): any worker may take it
                tracking.cell_started()  # its runs are the worker's: nothing here for a stop to wait for
                return run_on_worker(cfg, self.parent, label, self.attempt, self.logger)
            with cell_scope(label, self.attempt):
                return ace_run.with_options(flow_run_name=label.replace("/", "-"))(
                    cfg, parent_run_id=self.parent, cell=label, attempt=self.attempt)

    def record(self, label: str, fut: concurrent.futures.Future) -> None:
        """A finished cell's outcome: its result, or its failure (logged with its traceback), in
        the progress, the log and the progress artifact. A cell stopped because the process is
        ending is only marked: the signal handler ends the process in a moment."""
        from prefect.artifacts import update_progress_artifact

        outcome, err = self._outcome(label, fut)
        finished = self.progress.ended(label, outcome, type(err).__name__ if err is not None else "")
        if err is not None:
            self.logger.error("cell %s failed:\n%s", label, "".join(traceback.format_exception(err))[-2000:])
        if outcome == "stopped":
            return
        self.logger.info(self.progress.line())
        update_progress_artifact(self.progress_id, 100.0 * finished / self.progress.total)  # type: ignore[arg-type]  # sync

    def _outcome(self, label: str, fut: concurrent.futures.Future) -> tuple[Outcome, Exception | None]:
        """(how the cell ended, its error if it failed): ``cached`` when it executed no step."""
        try:
            self.results[label] = fut.result()
            cached = step_counts({label}, self.attempt)[label]["executed"] == 0
        except (tracking.Stopping, slots.SlotsClosed):  # the process or the sweep is ending (a cell that
            # ended on closed slots is only recorded if the loop still runs: close() comes with an abort)
            return "stopped", None
        except Exception as err:  # noqa: BLE001 - a failed cell must not stop the sweep
            self.failures[label] = failure_line(err)
            return "failed", err
        return ("cached" if cached else "done"), None

    def summarise(self, naive: int, executed: int) -> None:
        """The state of every cell as a Markdown artifact, and the step counts in the log."""
        from prefect.artifacts import create_markdown_artifact

        create_markdown_artifact(self.progress.markdown(), key=_artifact_key(self.sweep, "cells"),
                                 description=f"sweep {self.sweep.name}: state of every cell")
        self.logger.info("steps executed %d of %d called (%d served by the cache or by another cell)", executed,
                         naive, naive - executed)


def step_totals(sweep_run: SweepAttempt, plan: Plan, skip: dict[str, str]) -> tuple[int, int]:
    """(step calls, step executions) of the attempt: the naive count (every call, an up-to-date
    cell's calls included: all served by the cache) and what executed."""
    counts = step_counts(sweep_run.labels - set(skip), sweep_run.attempt).values()
    naive, executed = sum(c["calls"] for c in counts), sum(c["executed"] for c in counts)
    naive += sum(p.cell in skip for p in plan.steps)  # a skipped cell's calls, all served by the cache
    return naive, executed


def log_sweep_metrics(parent: str, metrics: dict[str, float], executed: int) -> None:
    """Every attempt's own counts as a history; the headline counts only when this attempt computed
    something, so a fully cached re-run keeps the last real execution's numbers in the UI."""
    tracking.log_metrics(parent, {f"{k}_this_attempt": v for k, v in metrics.items()
                                  if k in ("sweep/steps_executed", "sweep/wall_seconds")}, step=_attempt(parent))
    if executed or "sweep/steps_executed" not in tracking.client().get_run(parent).data.metrics:
        tracking.log_metrics(parent, metrics, step=_attempt(parent))


def close_sweep(sweep: SweepConfig, parent: str, failures: dict[str, str], metrics: dict[str, Any]
                ) -> dict[str, Any]:
    """The sweep's summary, with its report when no cell failed; the parent run finished (or failed).

    Raises:
        SweepFailed: some cells failed (listed with why); the others finished.
    """
    summary: dict[str, Any] = {"mlflow_run_id": parent, "cells": metrics["sweep/cells"], "failed": failures,
                               **metrics}
    if not failures:
        summary["report"] = report.write_sweep_report(sweep, parent)
    tracking.finish_run(parent, "FAILED" if failures else "FINISHED")
    if failures:
        lines = "\n".join(f"  {k}: {v}" for k, v in failures.items())
        raise SweepFailed(f"sweep {sweep.name}: {len(failures)} of {metrics['sweep/cells']} cells failed (the others "
                          f"finished; finished steps are kept):\n{lines}")
    return summary


@contextlib.contextmanager
def _no_wait_on_abort(pool: concurrent.futures.ThreadPoolExecutor, shares: slots.Slots):
    """Shut the cells' pool down after the block, waiting for its running cells, unless the block
    is aborted (SIGTERM, which Prefect's flow engine raises here as ``TerminationSignal``, Ctrl-C,
    an exit: a ``BaseException`` that is not an ``Exception``): then the queued cells are cancelled,
    the slots closed (a cell waiting to start ends as stopped; one under way is left to the handler), and
    the abort goes on at once to the process's handler (ops/session.py), which marks the runs
    killed and ends the process; finished steps are kept."""
    try:
        yield
    except Exception:
        pool.shutdown(wait=True)
        raise
    except BaseException:
        shares.close()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _attempt(run_id: str) -> int:
    """The step for this attempt's sweep metrics: one point per attempt, never two on one step."""
    hist = tracking.client().get_metric_history(run_id, "sweep/steps_naive")
    return len(hist)


def _artifact_key(sweep: SweepConfig, what: str) -> str:
    import re

    return re.sub(r"[^a-z0-9-]", "-", f"sweep-{sweep.name}-{what}".lower())


@flow(name="ace-sweep-config", flow_run_name="{config}", log_prints=True)
def ace_sweep_from_config(config: str, overrides: list[str] | None = None, dispatch: str | None = None
                          ) -> dict[str, Any]:
    """A sweep named by its config (``table1``, a path): what ``prefect.yaml``'s deployments run."""
    from configs.loader import load_sweep

    sweep, _ = load_sweep(config, overrides or [])
    if dispatch is not None:
        sweep = sweep.model_copy(update={"dispatch": dispatch})
    return ace_sweep(sweep)
