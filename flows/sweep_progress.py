"""What a running sweep shows: the state of every cell (:class:`Progress`), as a live table in a
terminal or a status line every 30 s in a log (:func:`live_display`)."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from flows.plan import Plan

Outcome = Literal["done", "cached", "failed", "stopped"]  # how a cell's run ended (see Progress.ended)


@dataclass
class Progress:
    """The counts of a sweep's cells and each cell's state (its row); the cells' threads update
    it through :meth:`started` and :meth:`ended`, under one lock."""

    total: int
    done: int = 0
    cached: int = 0
    running: int = 0
    failed: int = 0
    rows: dict[str, str] = field(default_factory=dict)
    # the running cells that lent their slot while they wait for a step another cell computes
    waiting: Callable[[], set[str]] = field(default=lambda: set(), repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def up_to_date(self, cell: str) -> None:
        """``cell`` has nothing to do: it counts as cached and is not run again."""
        with self._lock:
            self.cached += 1
            self.rows[cell] = "cached (up to date: not run again)"

    def started(self, cell: str) -> None:
        """``cell`` starts running."""
        with self._lock:
            self.running += 1
            self.rows[cell] = "running"

    def ended(self, cell: str, outcome: Outcome, detail: str = "") -> int:
        """``cell`` stopped running with ``outcome`` (its row: the outcome, then ``detail`` if any);
        a ``stopped`` cell (the process is ending) is not counted. Returns the cells finished so far."""
        with self._lock:
            self.running -= 1
            self.done += outcome == "done"
            self.cached += outcome == "cached"
            self.failed += outcome == "failed"
            self.rows[cell] = f"{outcome}: {detail}" if detail else outcome
            return self.finished

    @property
    def finished(self) -> int:
        """Cells done, cached or failed."""
        return self.done + self.cached + self.failed

    def line(self) -> str:
        waiting = len(self.waiting())
        of_them = f" ({waiting} of them waiting for a step another cell computes)" if waiting else ""
        return (f"cells: {self.done + self.cached}/{self.total} finished ({self.cached} fully cached), "
                f"{self.running} running{of_them}, {self.failed} failed")

    def markdown(self) -> str:
        lines = ["| cell | state |", "|---|---|"] + [f"| {k} | {v} |" for k, v in self.rows.items()]
        return f"**{self.line()}**\n\n" + "\n".join(lines)

    def snapshot(self, attempt: str, plan: Plan, n_workers: int) -> tuple[str, dict[str, str]]:
        """(the counts with an ETA, {running cell: the step it is in}): the step is the cell's last
        step call in this attempt; the ETA comes from earlier runs' step times (the plan's estimates
        of what is left, less the time the running steps have been at it, up to their estimates,
        shared out over the cells that run at once)."""
        import time

        from flows.ledger import read_ledger
        from storage import settings

        running = {k for k, v in self.rows.items() if v == "running"}
        where = dict.fromkeys(sorted(running), "starting")
        last: dict[str, dict] = {}  # running cell -> its last step call
        for e in read_ledger(settings.calls_ledger_path()):
            if e.get("attempt") == attempt and e.get("cell") in running:
                where[e["cell"]] = e["step"]
                last[e["cell"]] = e
        for cell in self.waiting() & set(where):
            where[cell] = f"waiting for {where[cell]}"
        executed = [e for e in read_ledger() if e.get("attempt") == attempt]
        done_s = sum(plan._estimates.get(e["step"], 0.0) for e in executed)
        finished = {(e.get("cell"), e.get("key")) for e in executed}
        now = time.time()
        at_it_s = sum(min(max(now - e["at"], 0.0), plan._estimates.get(e["step"], 0.0)) for cell, e in last.items()
                      if "at" in e and (cell, e.get("key")) not in finished)  # a long step counts down too
        left = max(plan.total_estimate() - done_s - at_it_s, 0.0) / max(n_workers, 1)
        eta = f"ETA ~{left / 60:.0f} min" if plan.total_estimate() else "ETA unknown (no earlier runs)"
        return f"{self.line()}; {eta}", where

    def status(self, attempt: str, plan: Plan, n_workers: int) -> str:
        """:meth:`snapshot` as one line (the log's display)."""
        line, where = self.snapshot(attempt, plan, n_workers)
        cells = "; ".join(f"{c.split('/', 1)[-1]}: {step}" for c, step in where.items())
        return line + (f" | {cells}" if cells else "")

    def table(self, attempt: str, plan: Plan, n_workers: int):
        """:meth:`snapshot` as a rich table (the terminal's live display): every cell and its state."""
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text

        line, where = self.snapshot(attempt, plan, n_workers)
        table = Table()
        table.add_column("cell")
        table.add_column("state")
        for cell, state in self.rows.items():
            table.add_row(cell.split("/", 1)[-1], f"running: {where[cell]}" if cell in where else state)
        return Group(Text(line, no_wrap=True, overflow="ellipsis"), table)


HEARTBEAT_S = 30.0  # how often a running sweep says where it is in a log
LIVE_S = 2.0  # how often the terminal's live display is redrawn


@contextlib.contextmanager
def live_display(progress: Progress, attempt: str, plan: Plan, n_workers: int, logger):
    """Where the sweep is, while it runs. In a terminal: one live table of every cell (its state,
    the step a running cell is in) under the counts and an ETA, redrawn in place, with the steps'
    own progress bars off (the table says what each cell does). Elsewhere (a log, a pipe): that
    line every 30 s (:meth:`Progress.status`)."""
    import sys

    from flows import tasks

    if not sys.stderr.isatty():
        with heartbeat(lambda: logger.info(progress.status(attempt, plan, n_workers))):
            yield
        return
    from rich.console import Console
    from rich.live import Live

    token = tasks.SHOW_BARS.set(False)  # the cells' threads copy this context
    try:
        with Live(progress.table(attempt, plan, n_workers), console=Console(stderr=True), refresh_per_second=1,
                  transient=False) as live, \
                heartbeat(lambda: live.update(progress.table(attempt, plan, n_workers)), every=LIVE_S):
            yield
    finally:
        tasks.SHOW_BARS.reset(token)


@contextlib.contextmanager
def heartbeat(say, every: float = HEARTBEAT_S):
    """Call ``say()`` every ``every`` seconds in a background thread while the block runs."""
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(every):
            try:
                say()
            except Exception:  # noqa: BLE001 - a status line must never break the sweep
                pass

    thread = threading.Thread(target=beat, name="sweep-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=5)
