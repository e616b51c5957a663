"""What a sweep would do, before it does it: its cells' labels and MLflow runs, the plan of every
step call (cached or to compute, and why), and which cells are already up to date.

``ace plan`` prints :func:`plan_markdown`; :func:`flows.sweep.ace_sweep` plans first, logs
:func:`plan_summary` and starts no flow run for the cells :func:`up_to_date_cells` names.
"""

from __future__ import annotations

from configs.loader import expand
from configs.schema import ExperimentConfig, SweepConfig
from flows import report, tracking
from flows.ace_flow import on_this_machine, pipeline, run_key, run_name
from flows.ledger import cell_scope
from flows.plan import Plan, planning


def cell_label(sweep: SweepConfig, cfg: ExperimentConfig) -> str:
    return f"{sweep.name}/{run_name(cfg)}"


def sweep_key(sweep: SweepConfig, cells: list[ExperimentConfig]) -> str:
    ident = [on_this_machine(c).model_dump(mode="json", exclude={"name", "mlflow"}) for c in cells]
    return tracking.run_key("sweep", {"name": sweep.name, "cells": ident})


def parent_run(sweep: SweepConfig, cells: list[ExperimentConfig] | None = None) -> str | None:
    """The sweep's MLflow parent run, found by its deterministic key tag; None if it has not run here."""
    cells = expand(sweep) if cells is None else cells
    exp = tracking.client().get_experiment_by_name(cells[0].mlflow.experiment)
    return tracking.find_run(exp.experiment_id, sweep_key(sweep, cells)) if exp else None


class NotRunHere(LookupError):
    """A sweep (with these overrides) has no MLflow parent run at this tracking URI; the message says how to run it."""


def finished_cells(sweep_name: str, overrides: list[str]):
    """The finished cells of a sweep run here with ``overrides`` (:func:`flows.report.collect_runs`'s rows,
    ``run_id`` included), for the studies that compare runs of one sweep under different settings."""
    from configs.loader import load_sweep

    sweep, cells = load_sweep(sweep_name, overrides)
    parent = parent_run(sweep, cells)
    if parent is None:
        raise NotRunHere(f"{sweep_name} with {' '.join(overrides)} has not run here: ace run experiments/"
                         f"{sweep_name} " + " ".join(f"--set {o}" for o in overrides))
    return report.collect_runs(cells[0].mlflow.experiment, parent_run_id=parent)


def cell_runs(sweep: SweepConfig) -> dict[str, str | None]:
    """Each cell's existing MLflow child run (None where there is none yet), by cell label."""
    cells = expand(sweep)
    parent = parent_run(sweep, cells)
    if parent is None:
        return {cell_label(sweep, cfg): None for cfg in cells}
    exp_id = tracking.client().get_run(parent).info.experiment_id
    return {cell_label(sweep, cfg): tracking.find_run(exp_id, run_key(cfg, parent)) for cfg in cells}


def plan_sweep(sweep: SweepConfig, runs: dict[str, str | None] | None = None) -> Plan:
    """What running the sweep would execute now, step by step, with reasons and estimates.

    Creates nothing: existing MLflow runs (``runs``, else looked up by :func:`cell_runs`)
    have their logging steps cached when they already logged; a cell without a run yet
    will log into a new one.
    """
    runs = cell_runs(sweep) if runs is None else runs
    with planning() as plan:
        for cfg in expand(sweep):
            label = cell_label(sweep, cfg)
            with cell_scope(label):
                pipeline(cfg, run_id=runs[label] or f"(new MLflow run for {label})")
    return plan


def up_to_date_cells(plan: Plan, runs: dict[str, str | None]) -> dict[str, str]:
    """The cells with nothing to do: every step call cached (logging included) and the cell's
    MLflow run finished; {label: run id}. The sweep does not start a flow run for them, so
    a re-run of a finished sweep costs the plan, not one cached task run per step."""
    pending = {p.cell for p in plan.steps if p.status != "cached"}
    c = tracking.client()
    return {label: run_id for label, run_id in runs.items()
            if run_id and label not in pending and c.get_run(run_id).info.status == "FINISHED"}


def plan_summary(plan: Plan) -> str:
    """One paragraph: how many steps will compute, grouped by reason, with examples."""
    todo = plan.to_compute()
    if not todo:
        return f"plan: all {len(plan.steps)} step calls are cached; nothing to compute"
    by_reason: dict[str, list[str]] = {}
    for p in todo:
        by_reason.setdefault(p.reason, []).append(p.step)
    parts = [f"{len(v)} {reason} ({', '.join(sorted(set(v))[:4])}{', ...' if len(set(v)) > 4 else ''})"
             for reason, v in sorted(by_reason.items(), key=lambda kv: -len(kv[1]))]
    return (f"plan: {len(todo)} of {len(plan.steps)} step calls will compute, about "
            f"{plan.total_estimate() / 60:.1f} min from earlier runs: " + "; ".join(parts))


def plan_markdown(plan: Plan) -> str:
    lines = ["| cell | step | status | reason | estimate |", "|---|---|---|---|---|"]
    for p in plan.steps:
        est = f"{p.estimate_s:.0f} s" if p.estimate_s is not None else ("?" if p.status == "compute" else "")
        lines.append(f"| {p.cell or '-'} | {p.step} | {p.status} | {p.reason} | {est} |")
    todo = plan.to_compute()
    unknown = sum(p.estimate_s is None for p in todo)
    lines.append("")
    lines.append(f"{len(todo)} step executions to compute of {len(plan.steps)} calls; estimated "
                 f"{plan.total_estimate() / 60:.1f} min from earlier runs"
                 + (f" ({unknown} steps never ran here: no estimate)" if unknown else ""))
    return "\n".join(lines)
