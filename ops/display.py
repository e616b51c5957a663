"""What a researcher sees: a console without Prefect's engine chatter (:func:`quiet_console`) and,
when a run or a sweep ends, a compact table of the headline scores per cell, where the report
and the MLflow UI are, and the wall-clock from the command's start.

Tables are drawn with rich; without a terminal (a pipe, a log file) rich writes plain text.
"""

from __future__ import annotations

import logging
import math
import sys
from collections.abc import Mapping, Sequence
from typing import Any

from rich.console import Console
from rich.table import Table

# (metric key, column header): the label-free headline, the validation diagnostic, closed-loop success.
COLUMNS = (
    ("eval/pct_any", "% any"),
    ("eval/pct_all", "% all"),
    ("eval/pct_trans", "% trans."),
    ("eval/pct_any_strict", "strict % any"),
    ("eval_val/pct_any", "% any (val. w)"),
    ("exec/pct_success", "% success (exec.)"),
    ("eval/w", "w"),
)


def _fmt(value: Any, key: str = "") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if key.endswith("/w") or not isinstance(value, (int, float)):
        return f"{value:g}" if isinstance(value, (int, float)) else str(value)
    return f"{value:.1f}"


def _console(stderr: bool = False) -> Console:
    """A console as wide as the terminal, or 140 columns without one (rich's 80 would wrap the table)."""
    wide = sys.stderr.isatty() if stderr else sys.stdout.isatty()
    return Console(stderr=stderr, highlight=False, soft_wrap=True, width=None if wide else 140)


def cells_table(rows: Sequence[Mapping[str, Any]], title: str) -> Table:
    """One row per cell: framework, subset, seed and the headline columns (``rows`` are dicts of metrics)."""
    table = Table(title=title, title_justify="left")
    for name in ("framework", "subset", "seed"):
        table.add_column(name)
    for _, header in COLUMNS:
        table.add_column(header, justify="right")
    for r in rows:
        subset = r.get("subset") or (f"T{round(float(r['ratio']) * 100)}" if r.get("ratio") is not None else "-")
        table.add_row(str(r.get("framework", "-")), subset, str(r.get("seed", "-")),
                      *(_fmt(r.get(key), key) for key, _ in COLUMNS))
    return table


def ui_hint(tracking_uri: str) -> str:
    """The command that opens the MLflow UI on this store."""
    return f"ace ui   (MLflow UI on 127.0.0.1 for {tracking_uri})"


def finish(table: Table | None, lines: Sequence[str], seconds: float, console: Console | None = None) -> None:
    """Print the table (stdout), then where things are and the wall-clock (stderr)."""
    if table is not None:
        (console or _console()).print(table)
    err = _console(stderr=True) if console is None else console
    for line in lines:
        err.print(line, markup=False)
    err.print(f"Done in {seconds:.1f} s (wall-clock, from the command's start).", markup=False)


def run_rows(cfg, summary: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The single row of a run's table, from its config and the flow's summary."""
    from ace_tasks.datasets import subsample_name

    if cfg.framework == "dataset":
        return []
    return [{"framework": cfg.framework, "subset": subsample_name(cfg.ratio), "seed": cfg.seed,
             **summary.get("eval", {})}]


def sweep_rows(runs_csv: str | None) -> list[dict[str, Any]]:
    """The rows of a sweep's table, from its report's per-run CSV (empty if there is none)."""
    import pandas as pd

    if not runs_csv:
        return []
    try:
        df = pd.read_csv(runs_csv)
    except (FileNotFoundError, pd.errors.EmptyDataError):
        return []
    df = df.sort_values([c for c in ("ratio", "framework", "seed") if c in df.columns])
    return [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()}
            for row in df.to_dict("records")]


def run_status(name: str, since: float, now: float | None = None) -> str:
    """A single run's line for a log (no terminal, so no progress bars): the step it is in, for how
    long, and how many steps it has called and computed since ``since`` (read from the ledgers; a
    sweep's cells on the same home, which name their cell there, are left out)."""
    import time

    from flows.ledger import read_ledger
    from storage import settings

    def mine(e: dict) -> bool:
        return e.get("at", 0.0) >= since and e.get("cell") is None

    calls = [e for e in read_ledger(settings.calls_ledger_path()) if mine(e)]
    computed = [e for e in read_ledger() if mine(e)]
    if not calls:
        return f"{name}: starting"
    last, now = calls[-1], time.time() if now is None else now
    finished = any(e.get("key") == last.get("key") and e.get("step") == last["step"] for e in computed)
    where = f"after {last['step']}" if finished else f"in {last['step']} for {now - last['at']:.0f} s"
    return f"{name}: {where}; {len(calls)} steps called, {len(computed)} computed (the rest cached)"


class _QuietEngine(logging.Filter):
    """Drops Prefect's engine chatter from the console: below WARNING every task run's lines, and a
    flow run's start, link and final-state lines; and the engine's copies of a failure (its
    traceback is printed once, by the sweep or the command). All stay in Prefect's own logs."""

    CHATTER = ("Beginning subflow run", "Beginning flow run", "View at ", "Finished in state", "Created task run",
               "Executing ", "Submitting task run")

    FAILURE = ("Task run failed with exception", "Finished in state Failed", "Encountered exception during execution",
               "Task run encountered an exception")

    def filter(self, record: logging.LogRecord) -> bool:
        engine = record.name.startswith(("prefect.task_runs", "prefect.flow_runs"))
        if engine and record.levelno >= logging.ERROR and str(record.msg).startswith(self.FAILURE):
            return False  # the engine's copies of a failure's traceback: the command prints it once
        if record.levelno >= logging.WARNING:
            return True
        if record.name.startswith("prefect.task_runs"):
            return False
        if record.name.startswith("prefect.flow_runs"):
            return not str(record.msg).startswith(self.CHATTER)
        return True


def quiet_console(verbose: bool = False) -> None:
    """Console logging for a person: without ``verbose``, Prefect's engine lines are left out
    (:class:`_QuietEngine`)."""
    for handler in logging.getLogger().handlers:
        for f in [f for f in handler.filters if isinstance(f, _QuietEngine)]:
            handler.removeFilter(f)
        if not verbose:
            handler.addFilter(_QuietEngine())


def this_command() -> str:
    """The command line that was run (the same one resumes: finished steps are cached)."""
    import shlex

    return shlex.join(["ace", *sys.argv[1:]])
