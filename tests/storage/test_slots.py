"""A sweep's slots (storage/slots.py): at most n cells compute at once, granted in start order, and
a cell waiting for a step another cell holds lets the next cell have its slot meanwhile."""

import threading
import time

import pytest

from flows import ledger
from storage import slots


def until(condition, timeout: float = 10.0) -> None:
    """Wait for ``condition()`` (the tests poll rather than sleep a guess: 2 busy cores are slow)."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def _run_cells(shares: slots.Slots, ranks: list[int]) -> tuple[list[int], int]:
    """Queue cells of ``ranks`` (in that order) while every slot is taken, then free the slots:
    (the order the cells got a slot in, the most that computed at once)."""
    order, busy, most = [], [0], [0]
    gate = threading.Lock()

    def cell(rank: int) -> None:
        with shares.held(rank):
            with gate:
                order.append(rank)
                busy[0] += 1
                most[0] = max(most[0], busy[0])
            time.sleep(0.05)
            with gate:
                busy[0] -= 1

    for _ in range(shares.n):
        shares.acquire(-1)
    threads = [threading.Thread(target=cell, args=(r,)) for r in ranks]
    for t in threads:
        t.start()
    until(lambda: len(shares._waiting) == len(ranks))  # every cell queued up, none started
    assert order == []
    for _ in range(shares.n):
        shares.release()
    for t in threads:
        t.join(5)
    assert shares.busy == 0
    return order, most[0]


def test_slots_are_granted_in_rank_order_and_never_more_than_n_at_once():
    assert _run_cells(slots.Slots(1), [5, 3, 4, 0, 2, 1]) == ([0, 1, 2, 3, 4, 5], 1)
    order, most = _run_cells(slots.Slots(2), [5, 3, 4, 0, 2, 1])
    assert sorted(order) == [0, 1, 2, 3, 4, 5] and most == 2


def test_a_cell_waiting_for_a_step_s_lock_lends_its_slot_to_the_next_cell(ace_home):
    """One slot. Another host (a thread without a slot) computes step k; cell 0 reaches k and
    waits; cell 1 runs meanwhile on cell 0's slot; cell 0 goes on once k is free and cell 1
    is done with the slot."""
    shares = slots.Slots(1)
    computing, k_done, cell1_ran = threading.Event(), threading.Event(), threading.Event()
    events: list[str] = []

    def other_host() -> None:
        with ledger.key_lock("step-k"):
            computing.set()
            k_done.wait(10)
            events.append("k computed")

    def cell0() -> None:
        with shares.held(0):
            with ledger.key_lock("step-k"):  # held by the other host: cell 0 waits without its slot
                events.append("cell 0 has k")

    def cell1() -> None:
        with shares.held(1):
            events.append("cell 1 runs")
            cell1_ran.set()
            time.sleep(0.1)
            events.append("cell 1 done")

    host = threading.Thread(target=other_host)
    host.start()
    assert computing.wait(5)
    c0 = threading.Thread(target=cell0)
    c0.start()
    until(lambda: shares.lending() == {0})  # cell 0 reached k and lent its slot
    c1 = threading.Thread(target=cell1)
    c1.start()
    assert cell1_ran.wait(5), "cell 1 did not get the slot cell 0 was waiting with"
    assert shares.lending() == {0}  # what the sweep's progress line shows as waiting
    assert not c0.is_alive() or "cell 0 has k" not in events
    k_done.set()
    for t in (host, c0, c1):
        t.join(5)
    assert events == ["cell 1 runs", "k computed", "cell 1 done", "cell 0 has k"] and shares.busy == 0
    assert shares.lending() == set()


def test_the_progress_line_says_how_many_running_cells_wait_for_another_cell_s_step():
    from flows.sweep_progress import Progress

    p = Progress(total=3, rows=dict.fromkeys(["s/a", "s/b", "s/c"], "waiting"))
    for cell in ("s/a", "s/b"):
        p.started(cell)
    assert p.line() == "cells: 0/3 finished (0 fully cached), 2 running, 0 failed"
    p.waiting = lambda: {"s/b"}
    assert p.line() == ("cells: 0/3 finished (0 fully cached), 2 running (1 of them waiting for a step another cell "
                        "computes), 0 failed")


def test_a_lock_that_is_free_is_taken_without_giving_the_slot_up(ace_home, monkeypatch):
    given = []
    monkeypatch.setattr(slots, "given_up", lambda: given.append(1) or pytest.fail("gave its slot up"))
    shares = slots.Slots(1)
    with shares.held(0), ledger.key_lock("free"):
        assert shares.busy == 1
    assert given == [] and shares.busy == 0


def test_at_most_n_plus_lenders_cells_are_under_way_at_once():
    """Cells that lend their slot let others start, but not without end: each waiting cell holds
    a connection to the lock service."""
    shares = slots.Slots(1)
    release, started = threading.Event(), []

    def cell(rank: int) -> None:
        with shares.held(rank):
            started.append(rank)
            with slots.given_up():  # waits for a step another holds, its slot lent
                release.wait(10)

    threads = [threading.Thread(target=cell, args=(r,)) for r in range(slots.LENDERS + 3)]
    for t in threads:
        t.start()
    until(lambda: len(started) == 1 + slots.LENDERS)
    time.sleep(0.1)
    assert sorted(started) == list(range(1 + slots.LENDERS))  # the others wait to start
    release.set()
    for t in threads:
        t.join(10)
    assert sorted(started) == list(range(slots.LENDERS + 3)) and shares.busy == 0


def test_an_exception_while_waiting_leaves_the_line_and_close_refuses_every_cell_not_started():
    shares = slots.Slots(1)
    shares.acquire(0)
    errors: list[BaseException] = []

    def waiter(rank: int) -> None:
        try:
            with shares.held(rank):
                pass
        except slots.SlotsClosed as err:
            errors.append(err)

    original = shares._cond.wait
    calls = []

    def interrupted_once(*a, **k):  # an exception raised in a waiting thread (an async exception)
        if not calls:
            calls.append(1)
            raise KeyboardInterrupt
        return original(*a, **k)

    shares._cond.wait = interrupted_once
    with pytest.raises(KeyboardInterrupt):
        shares.acquire(1)
    shares._cond.wait = original
    assert shares._waiting == {}  # it left the line: rank 1 does not block the others
    t = threading.Thread(target=waiter, args=(2,))
    t.start()
    until(lambda: shares._waiting == {2: True})
    shares.close()
    t.join(5)
    assert len(errors) == 1 and shares._waiting == {}
    with pytest.raises(slots.SlotsClosed):
        shares.acquire(3, start=True)
    shares.release()
    shares.acquire(4)  # a cell under way is never refused: it goes on (or ends with the process)


def test_a_cell_that_may_not_start_never_blocks_one_that_would_go_on():
    """Every cell under way is lending (the cap is full) and one that has not started, of a lower
    rank, waits: a lender whose step is done still gets the free slot back (else no cell would
    ever finish to make room: a deadlock)."""
    shares = slots.Slots(1)
    locks_held = {rank: threading.Event() for rank in range(-1, 1 + slots.LENDERS)}  # each cell's step
    went_on: list[int] = []

    def cell(rank: int) -> None:
        with shares.held(rank):
            with slots.given_up():
                locks_held[rank].wait(10)
            went_on.append(rank)

    cells = [threading.Thread(target=cell, args=(r,)) for r in range(1 + slots.LENDERS)]
    for t in cells:
        t.start()
    until(lambda: len(shares.lending()) == 1 + slots.LENDERS)  # all lending, the slot free, the cap full
    late = threading.Thread(target=cell, args=(-1,))  # the lowest rank, not started: it may not start
    late.start()
    until(lambda: -1 in shares._waiting)
    locks_held[2].set()  # cell 2's step is done: it takes the slot back, ahead of the lower rank
    until(lambda: went_on == [2])
    for e in locks_held.values():
        e.set()
    for t in (*cells, late):
        t.join(10)
    assert sorted(went_on) == [-1, *range(1 + slots.LENDERS)] and shares.busy == 0


def test_resizing_grants_new_slots_at_once_and_a_smaller_size_only_once_cells_are_below_it():
    """A work pool whose workers come or go (flows/sweep.py follows its capacity)."""
    shares = slots.Slots(1)
    got: list[int] = []

    def cell(rank: int, leave: threading.Event) -> None:
        with shares.held(rank):
            got.append(rank)
            leave.wait(5)

    leave = {r: threading.Event() for r in range(4)}
    threads = {r: threading.Thread(target=cell, args=(r, leave[r])) for r in range(4)}
    threads[0].start()
    until(lambda: got == [0])
    for r in (1, 2, 3):
        threads[r].start()
    until(lambda: len(shares._waiting) == 3)
    assert shares.wanted()
    shares.resize(3)  # two more workers: cells 1 and 2 start at once
    until(lambda: sorted(got) == [0, 1, 2])
    shares.resize(1)  # two went away: cell 3 waits until fewer than one computes
    for r in (0, 1):
        leave[r].set()
        threads[r].join(5)
    time.sleep(0.1)
    assert 3 not in got and shares.busy == 1  # cell 2 still holds the one slot
    leave[2].set()
    until(lambda: 3 in got)
    leave[3].set()
    threads[3].join(5)
    assert shares.busy == 0 and not shares.wanted()
    with pytest.raises(ValueError):
        shares.resize(0)


def test_a_cell_knows_whether_another_waits_for_its_slot():
    shares = slots.Slots(1)
    assert not slots.others_wait()  # no slot held by this thread
    with shares.held(0):
        assert not slots.others_wait()
        other = threading.Thread(target=shares.acquire, args=(1,))
        other.start()
        until(shares.wanted)
        assert slots.others_wait()
    other.join(5)  # it got the slot cell 0 left
    assert not other.is_alive() and not shares.wanted() and shares.busy == 1
    shares.release()


def test_a_deferring_cell_ends_at_a_step_another_computes_instead_of_waiting(ace_home):
    """A cell on a work pool (flows/work_pool.py) raises StepBusy, naming the lock, at a step's
    lock another holds; one not deferring waits for it, and locks other than steps' never defer."""
    held, leave = threading.Event(), threading.Event()

    def other_cell() -> None:
        with ledger.key_lock("train_mm-k"):
            held.set()
            leave.wait(10)

    t = threading.Thread(target=other_cell)
    t.start()
    assert held.wait(5)
    with slots.deferring():
        with pytest.raises(slots.StepBusy) as busy:
            with ledger.key_lock("train_mm-k", may_defer=True):
                pytest.fail("took a held lock")
        assert busy.value.lock == "train_mm-k" and "train_mm-k" in str(busy.value)
        with ledger.key_lock("free-k", may_defer=True):  # a free one is taken
            pass
        threading.Timer(0.2, leave.set).start()
        with ledger.key_lock("train_mm-k"):  # not a step's lock: waits, even here
            assert leave.is_set()
    t.join(5)
    with ledger.key_lock("train_mm-k", may_defer=True):  # outside deferring(): taken (free now)
        pass


def test_a_cell_held_back_by_the_cap_does_not_count_as_wanting_a_slot():
    """Only a waiter that could take a free slot makes a submission defer: with n + LENDERS cells
    under way, one waiting to start could not."""
    shares = slots.Slots(1)
    for rank in range(1 + slots.LENDERS):
        shares.acquire(rank, start=True)
        shares.release()  # under way, not holding a slot (as a lender)
    starter = threading.Thread(target=shares.acquire, args=(99,), kwargs={"start": True})
    starter.start()
    until(lambda: 99 in shares._waiting)
    assert not shares.wanted()  # the cap is full: it may not start
    back = threading.Thread(target=shares.acquire, args=(0,))  # a lender coming back may
    shares.acquire(-1)  # the slot taken, so both wait
    back.start()
    until(lambda: 0 in shares._waiting)
    assert shares.wanted()
    shares.release()
    back.join(5)
    shares.release(finish=True)  # cell 0 done: now 99 may start
    starter.join(5)
    assert not starter.is_alive()
    shares.release(finish=True)


def test_a_call_repeated_by_a_deferred_cell_counts_once(ace_home):
    from storage import settings

    for step, key in (("a", "1"), ("b", "2"), ("a", "1")):  # the second submission calls a again
        ledger.append(settings.calls_ledger_path(), {"step": step, "key": key, "cell": "s/c", "attempt": "x"})
    ledger.append(settings.calls_ledger_path(), {"step": "a", "key": "1", "cell": "s/c", "attempt": "y"})
    counts = ledger.step_counts({"s/c"}, "x")
    assert counts["s/c"]["calls"] == 2 and counts["s/c"]["executed"] == 0
