"""Named exclusive locks: one host's file locks, or PostgreSQL advisory locks every host shares.

:func:`file_lock` (the default) is an ``flock`` on a file: it holds among the threads and
processes of one host (one file system). :func:`postgres_lock` holds among every process that
reaches one PostgreSQL server (``ACE_LOCK_URL=postgresql://user@host:port/db``, the password
in ``PGPASSWORD`` or ``~/.pgpass``, never on a command line): a session-level
``pg_advisory_lock`` on a 64-bit hash of the name, taken by polling ``pg_try_advisory_lock``
(so a waiting process still stops at once on a signal) on a connection of its own, released
when the block ends or the connection does. A holder that vanishes without closing its
connection (its host's network cut, its machine gone) is noticed by the server's TCP
keepalives, which each lock connection sets to give up after about 25 s
(``tcp_keepalives_idle`` 10 s, then 3 probes 5 s apart) with ``tcp_user_timeout`` at 30 s: the
lock is free again well within a minute, and a waiting host takes over.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import socket
import time
import urllib.parse
from collections.abc import Callable, Iterator
from pathlib import Path

from storage.errors import StorageError

KEEPALIVE = {"tcp_keepalives_idle": 10, "tcp_keepalives_interval": 5, "tcp_keepalives_count": 3,
             "tcp_user_timeout": 30000}  # the server's side of each lock connection
POLL_S = (0.05, 1.0)  # the first and the longest wait between tries of a held lock


Waiting = Callable[[], contextlib.AbstractContextManager]  # entered while a lock is held elsewhere


@contextlib.contextmanager
def file_lock(path: Path, while_waiting: Waiting | None = None) -> Iterator[None]:
    """An exclusive ``flock`` on ``path``, shared by every thread and process on this file system.

    ``while_waiting()`` (e.g. lending a sweep slot: storage/slots.py) is entered for as long as
    another holds the lock; the lock is taken only after it is left (a waiter that was let in
    lets go at once and tries again), so no one holds it while only waiting for something else."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        while True:
            if while_waiting is None:
                fcntl.flock(f, fcntl.LOCK_EX)
                break
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                with while_waiting():
                    fcntl.flock(f, fcntl.LOCK_EX)  # the holder is done ...
                    fcntl.flock(f, fcntl.LOCK_UN)  # ... let go, and take it again after the block
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def lock_key(name: str) -> int:
    """The advisory lock's 64-bit key for ``name``."""
    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "big", signed=True)


def redacted(url: str) -> str:
    """``url`` without a password, for messages."""
    parts = urllib.parse.urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f":{parts.password}@", ":***@")
    return urllib.parse.urlunsplit(parts._replace(netloc=netloc))


def connect(url: str):
    """A connection to the lock service, with the server-side keepalives above; one error line
    naming the service (without its password) when it cannot be reached or refuses."""
    import psycopg2

    options = " ".join(f"-c {k}={v}" for k, v in KEEPALIVE.items())
    try:
        conn = psycopg2.connect(url, connect_timeout=10, options=options, keepalives=1, keepalives_idle=10,
                                keepalives_interval=5, keepalives_count=3,
                                application_name=f"ace-lock {socket.gethostname()}:{os.getpid()}")
    except psycopg2.OperationalError as err:
        first = (str(err).strip().splitlines() or ["?"])[0]
        raise StorageError(f"the lock service {redacted(url)} (ACE_LOCK_URL) cannot be used: {first}") from err
    conn.autocommit = True
    return conn


def check(url: str) -> None:
    """Reach the lock service with these credentials, before any work starts."""
    connect(url).close()


@contextlib.contextmanager
def postgres_lock(url: str, name: str, while_waiting: Waiting | None = None) -> Iterator[None]:
    """Hold the advisory lock ``name`` on the PostgreSQL server at ``url`` for the block;
    ``while_waiting()`` is entered for as long as another holds it (as :func:`file_lock`)."""
    conn = connect(url)
    try:
        with conn.cursor() as cur:
            def take() -> bool:
                cur.execute("SELECT pg_try_advisory_lock(%s)", (lock_key(name),))
                return bool(cur.fetchone()[0])

            def wait_and_take() -> None:
                wait = POLL_S[0]
                while not take():
                    time.sleep(wait)
                    wait = min(wait * 2, POLL_S[1])

            while not take():
                if while_waiting is None:
                    wait_and_take()
                    break
                with while_waiting():
                    wait_and_take()  # the holder is done ...
                    cur.execute("SELECT pg_advisory_unlock(%s)", (lock_key(name),))  # ... let go, try again
        yield
    finally:
        with contextlib.suppress(Exception):  # a connection the server dropped: its lock is gone with it
            conn.close()
