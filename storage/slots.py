"""The cells' shares of this machine: a cell computes only while it holds a slot.

A sweep runs ``n`` slots' worth of cells at once (flows/sweep.py's ``concurrency``). A cell
that reaches a step another cell (or another host) is computing waits for that step's lock
(flows/ledger.py's ``key_lock``); while it waits it gives its slot up (:func:`given_up`), so a
cell that can run uses the core meanwhile, and it takes a slot again before it goes on.

Slots go to the waiting cell that comes first in the sweep's start order (its ``rank``), so a
cell that was already under way usually finishes before a later one starts, and the expensive
first steps of different seeds still go first (flows/sweep.py's ``interleave``). At most
``n + LENDERS`` cells are under way at once (started, not finished), so waiting cells do not
pile up (each holds a connection to the lock service while it waits); a cell that may not start
for that reason never holds back one that would go on.

A cell on a work pool cannot lend the worker its flow run holds; instead it defers
(:func:`deferring`): at a step another holds, it raises :class:`StepBusy`, its flow run ends,
and the sweep lends its slot until the step's lock is free (flows/work_pool.py).
"""

from __future__ import annotations

import contextlib
import functools
import threading
from collections.abc import Callable, Iterator

LENDERS = 4  # cells that may wait for another's step, beyond the n that compute


class SlotsClosed(RuntimeError):
    """The sweep is ending (aborted): no cell starts (one under way goes on, or ends with the process)."""


class Slots:
    """``n`` slots, each taken by one thread at a time, granted by rank (lowest first); at most
    ``n + LENDERS`` holders started and not finished."""

    def __init__(self, n: int):
        if n < 1:
            raise ValueError(f"a sweep needs at least one slot, got {n}")
        self.n = n
        self._free = n
        self._started = 0  # cells under way: holding a slot or lending it
        self._waiting: dict[int, bool] = {}  # rank -> whether it waits to start (False: to go on)
        self._lending: set[int] = set()  # the ranks whose slot is lent while they wait for a step
        self._closed = False
        self._cond = threading.Condition()

    def _may(self) -> list[int]:
        """The waiting ranks that may take a free slot: a cell waiting to start may not while
        ``n + LENDERS`` are under way; one going on always may, so a cell that cannot start never
        blocks those that would finish and make room."""
        return [r for r, start in self._waiting.items()
                if not start or (not self._closed and self._started < self.n + LENDERS)]

    def _next(self) -> int | None:
        """The rank a free slot goes to: the lowest waiting one that may take it."""
        may = self._may()
        return min(may) if self._free > 0 and may else None

    def acquire(self, rank: int, start: bool = False) -> None:
        """Take a slot (``start``: as a cell that is not under way yet, which waits while
        ``n + LENDERS`` are, and raises :class:`SlotsClosed` once :meth:`close` was called; a
        cell under way is never refused: it finishes, or ends with the process)."""
        with self._cond:
            self._waiting[rank] = start
            try:
                while not ((start and self._closed) or self._next() == rank):
                    self._cond.wait()
            finally:  # granted, closed, or an exception raised in this thread while it waited: out of the line
                del self._waiting[rank]
                self._cond.notify_all()
            if start and self._closed:
                raise SlotsClosed("the sweep is ending: no cell starts")
            self._free -= 1
            self._started += start

    def release(self, finish: bool = False, free: bool = True) -> None:
        """Give the slot back (``finish``: the cell is done; ``free=False``: its slot was freed
        already, when the cell lost it while re-taking it)."""
        with self._cond:
            self._free += free
            self._started -= finish
            self._cond.notify_all()

    def lend(self, rank: int) -> None:
        """``rank`` waits for another's step: its slot is free meanwhile (:meth:`take_back`)."""
        with self._cond:
            self._lending.add(rank)
        self.release()

    def take_back(self, rank: int) -> None:
        with self._cond:
            self._lending.discard(rank)
        self.acquire(rank)

    def resize(self, n: int) -> None:
        """``n`` slots from now on (a work pool's workers came or went): more are granted at once;
        with fewer, the cells holding slots go on, and none is granted until they are below ``n``."""
        if n < 1:
            raise ValueError(f"a sweep needs at least one slot, got {n}")
        with self._cond:
            self._free += n - self.n
            self.n = n
            self._cond.notify_all()

    def close(self) -> None:
        """The sweep is aborted: every cell waiting to start, and any later one, raises
        :class:`SlotsClosed`. Cells under way are left alone: the process's signal handler marks
        their runs killed and ends it (a cell ended here would be a failed run, not a killed one)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def busy(self) -> int:
        """Slots taken now."""
        with self._cond:
            return self.n - self._free  # above n for a while after a resize down

    def wanted(self) -> bool:
        """Whether a cell waits for a slot now that could take one (to start, or to go on)."""
        with self._cond:
            return bool(self._may())

    def lending(self) -> set[int]:
        """The ranks that gave their slot up while they wait for a step (:func:`given_up`)."""
        with self._cond:
            return set(self._lending)

    @contextlib.contextmanager
    def held(self, rank: int) -> Iterator[None]:
        """Hold a slot for the block, a cell from start to end (this thread's: :func:`given_up`
        frees it while it waits)."""
        self.acquire(rank, start=True)
        _local.slot = (self, rank)
        try:
            yield
        finally:
            owned = getattr(_local, "slot", None) is not None  # None: lost while re-taking it (closed)
            _local.slot = None
            self.release(finish=True, free=owned)


_local = threading.local()


def others_wait() -> bool:
    """Whether this thread holds a slot that another cell waits for (one it could give up to)."""
    held = getattr(_local, "slot", None)
    return held is not None and held[0].wanted()


@contextlib.contextmanager
def given_up() -> Iterator[None]:
    """Within the block, this thread's slot (if it holds one) is free for another cell; it is
    taken again, in rank order, before the block's caller goes on."""
    held = getattr(_local, "slot", None)
    if held is None:
        yield
        return
    slots, rank = held
    _local.slot = None
    slots.lend(rank)
    try:
        yield
    finally:
        slots.take_back(rank)
        _local.slot = held


class StepBusy(RuntimeError):
    """A deferring cell (:func:`deferring`) reached a step another cell is computing: it ends
    here, its worker free for another cell, and is submitted again once the step's lock is free
    (flows/work_pool.py's ``run_on_worker``). ``lock``: the lock's name."""

    def __init__(self, lock: str):
        super().__init__(f"step lock {lock} is held by another cell")
        self.lock = lock


@contextlib.contextmanager
def deferring() -> Iterator[None]:
    """Within the block, this thread does not wait for a step another holds the lock of: the
    step raises :class:`StepBusy` (a cell on a work pool, whose sweep has other cells to run)."""
    before = getattr(_local, "defer", False)
    _local.defer = True
    try:
        yield
    finally:
        _local.defer = before


def is_deferring() -> bool:
    """Whether this thread is in a :func:`deferring` block."""
    return getattr(_local, "defer", False)


@contextlib.contextmanager
def _busy(name: str) -> Iterator[None]:
    raise StepBusy(name)
    yield  # pragma: no cover - a generator, never reached


def while_waiting(name: str, may_defer: bool) -> Callable[[], contextlib.AbstractContextManager]:
    """What this thread does while another holds lock ``name`` (flows/ledger.py's ``key_lock``):
    raise :class:`StepBusy` if it may defer and is :func:`deferring`, else give its slot up."""
    return functools.partial(_busy, name) if may_defer and is_deferring() else given_up
