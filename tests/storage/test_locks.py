"""Locks: a host's file locks and the PostgreSQL advisory locks every host shares (a real server
the fixtures start). Hosts of their own that need one step at once run it once: tests/multihost/."""

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from storage import StorageError, locks


def _overlaps(intervals: list[tuple[float, float]]) -> bool:
    s = sorted(intervals)
    return any(b0 < a1 for (_, a1), (b0, _) in zip(s, s[1:]))


@pytest.fixture(params=["file", "postgres"])
def lock(request, tmp_path):
    if request.param == "file":
        return lambda name, **kw: locks.file_lock(tmp_path / f"{name}.lock", **kw)
    url = request.getfixturevalue("lock_service")
    return lambda name, **kw: locks.postgres_lock(url, name, **kw)


def test_while_another_holds_a_lock_the_waiter_s_block_is_entered_and_left_before_it_holds(lock):
    """What a sweep cell does while it waits (storage/slots.py: it lends its slot) runs exactly
    while the lock is held elsewhere, and not at all for a free lock."""
    events: list[str] = []

    @contextlib.contextmanager
    def waiting():
        events.append("waiting")
        yield
        # the waiter let go of the lock before it re-takes its slot: someone else can take it now
        free: list[bool] = []

        def take() -> None:
            with lock("k"):
                free.append(True)

        probe = threading.Thread(target=take)
        probe.start()
        probe.join(10)
        events.append("done waiting" if free == [True] else "held while waiting for a slot")

    with lock("free", while_waiting=waiting):
        events.append("held free")
    taken, release = threading.Event(), threading.Event()

    def other() -> None:
        with lock("k"):
            taken.set()
            release.wait(10)
            events.append("released by the other")

    t = threading.Thread(target=other)
    t.start()
    assert taken.wait(10)
    threading.Timer(0.3, release.set).start()
    with lock("k", while_waiting=waiting):
        events.append("held k")
    t.join()
    assert events[:4] == ["held free", "waiting", "released by the other", "done waiting"]
    assert events[-1] == "held k"
    # Under load the waiter can find "k" taken once more and wait again (seen twice in the suite on
    # 2 busy cores, PostgreSQL locks; the likely holder is the probe that checks it was let go): any
    # further wait must be entered and left like the first, and the lock held only after them.
    assert events[4:-1] == ["waiting", "done waiting"] * (len(events[4:-1]) // 2)


def test_a_lock_is_held_by_one_thread_at_a_time_and_names_are_independent(lock):
    held: list[tuple[float, float]] = []
    other: list[float] = []

    def holder() -> None:
        with lock("k"):
            t0 = time.time()
            time.sleep(0.3)
            held.append((t0, time.time()))

    threads = [threading.Thread(target=holder) for _ in range(3)]
    for t in threads:
        t.start()
    time.sleep(0.1)
    with lock("another name"):  # not kept waiting by "k"
        other.append(time.time())
    for t in threads:
        t.join()
    assert len(held) == 3 and not _overlaps(held)
    assert other[0] < max(end for _, end in held) - 0.25


def _holder(url: str, password: str, name: str) -> subprocess.Popen:
    code = ("import sys, time; from storage import locks\n"
            "with locks.postgres_lock(sys.argv[1], sys.argv[2]):\n    print('held', flush=True); time.sleep(600)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, url, name], env={**os.environ, "PGPASSWORD": password},
                            cwd=Path(__file__).resolve().parents[2], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_killed_holder_s_lock_is_taken_over_at_once(lock_service, postgres_server):
    proc = _holder(lock_service, postgres_server["password"], "cell-x")
    got: list[float] = []
    waiter = threading.Thread(target=lambda: locks.postgres_lock(lock_service, "cell-x").__enter__()
                              or got.append(time.time()))
    waiter.start()
    time.sleep(1.0)
    assert not got  # held by the other process
    killed = time.time()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    waiter.join(timeout=30)
    assert got and got[0] - killed < 5


def test_each_lock_connection_asks_the_server_to_drop_a_silent_holder_within_a_minute(lock_service):
    conn = locks.connect(lock_service)
    with conn.cursor() as cur:
        cur.execute("SHOW tcp_keepalives_idle")
        idle = cur.fetchone()[0]
        cur.execute("SHOW tcp_keepalives_interval")
        interval = cur.fetchone()[0]
        cur.execute("SHOW tcp_keepalives_count")
        count = int(cur.fetchone()[0])
        cur.execute("SHOW tcp_user_timeout")
        user_timeout = cur.fetchone()[0]
    conn.close()
    # SHOW gives the keepalives in seconds and tcp_user_timeout in milliseconds, without units
    assert int(idle) + count * int(interval) <= 30 and int(user_timeout) <= 30_000 and int(idle) > 0


def test_the_lock_service_unreachable_or_refusing_is_one_clear_error(postgres_server, monkeypatch):
    from tests.conftest import _free_port

    with pytest.raises(StorageError, match=r"the lock service postgresql://u@127.0.0.1:\d+/db \(ACE_LOCK_URL\)"):
        locks.check(f"postgresql://u@127.0.0.1:{_free_port()}/db")
    monkeypatch.setenv("PGPASSWORD", "not-the-password")
    url = postgres_server["url"].replace("postgres@", "postgres:wrong-secret@")
    with pytest.raises(StorageError, match="password authentication failed") as err:
        locks.check(url)
    assert "wrong-secret" not in str(err.value) and ":***@" in str(err.value)
