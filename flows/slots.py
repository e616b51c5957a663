"""The cells' shares of this machine: a cell computes only while it holds a slot.

A sweep runs ``n`` slots' worth of cells at once (flows/sweep.py's ``concurrency``). A cell
that reaches a step another cell (or another host) is computing waits for that step's lock
(flows/ledger.py's ``key_lock``); while it waits it gives its slot up (:func:`given_up`), so a
cell that can run uses the core meanwhile, and it takes a slot again before it goes on.

Slots go to the waiting cell that comes first in the sweep's start order (its ``rank``), so a
cell that was already under way finishes before a later one starts: the expensive first steps
of different seeds still go first (flows/sweep.py's ``interleave``) and no more cells are half
done at once than needed.
"""

from __future__ import annotations

import contextlib
import heapq
import threading
from collections.abc import Iterator


class Slots:
    """``n`` slots, each taken by one thread at a time, granted by rank (lowest first)."""

    def __init__(self, n: int):
        if n < 1:
            raise ValueError(f"a sweep needs at least one slot, got {n}")
        self.n = n
        self._free = n
        self._waiting: list[int] = []  # a heap of the ranks waiting for a slot
        self._lending: set[int] = set()  # the ranks whose slot is lent while they wait for a step
        self._cond = threading.Condition()

    def acquire(self, rank: int) -> None:
        with self._cond:
            heapq.heappush(self._waiting, rank)
            while not (self._free and self._waiting[0] == rank):
                self._cond.wait()
            heapq.heappop(self._waiting)
            self._free -= 1
            self._cond.notify_all()  # the next in line may take another free slot

    def release(self) -> None:
        with self._cond:
            self._free += 1
            self._cond.notify_all()

    @property
    def busy(self) -> int:
        """Slots taken now."""
        with self._cond:
            return self.n - self._free

    def lending(self) -> set[int]:
        """The ranks that gave their slot up while they wait for a step (:func:`given_up`)."""
        with self._cond:
            return set(self._lending)

    @contextlib.contextmanager
    def held(self, rank: int) -> Iterator[None]:
        """Hold a slot for the block (this thread's: :func:`given_up` frees it while it waits)."""
        self.acquire(rank)
        _local.slot = (self, rank)
        try:
            yield
        finally:
            _local.slot = None
            self.release()


_local = threading.local()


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
    with slots._cond:
        slots._lending.add(rank)
    slots.release()
    try:
        yield
    finally:
        with slots._cond:
            slots._lending.discard(rank)
        slots.acquire(rank)
        _local.slot = held
