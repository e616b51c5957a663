"""The servers ``ops`` starts as child processes: whether one answers on its health URL, waiting
until it does, and stopping one. Imports nothing of the project, so every module of ``ops`` (and
the tests' fixtures) can use it without importing another that imports it back."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from pathlib import Path


class NotHealthy(RuntimeError):
    """A server did not answer on its health URL in time, or exited; the message names its log."""


def health_problem(url: str, timeout: float = 3.0, auth: str | None = None) -> str | None:
    """One probe: None when ``url`` answers with HTTP 200 within ``timeout`` s, else what went
    wrong. ``auth``: ``user:password`` sent as HTTP basic auth, or ``Bearer <token>`` as it is;
    a 401 or 403 then says that the credentials were refused."""
    import base64
    import urllib.error
    import urllib.request  # here: `ace info` and the like probe nothing

    request = urllib.request.Request(url)
    if auth is not None:
        header = auth if auth.startswith("Bearer ") else "Basic " + base64.b64encode(auth.encode()).decode()
        request.add_header("Authorization", header)
    try:
        with urllib.request.urlopen(request, timeout=timeout) as r:
            return None if r.status == 200 else f"HTTP {r.status}"
    except urllib.error.HTTPError as err:
        if err.code in (401, 403):
            return f"it refused the credentials (HTTP {err.code})"
        return f"HTTP {err.code}"
    except OSError as err:
        return str(getattr(err, "reason", None) or err)


def is_healthy(url: str, timeout: float = 3.0) -> bool:
    """Whether ``url`` answers with HTTP 200 now (one probe, see :func:`health_problem`)."""
    return health_problem(url, timeout) is None


def wait_healthy(url: str, what: str, proc: subprocess.Popen | None, log: Path, timeout: float, *,
                 interval: float = 0.5, probe_timeout: float = 3.0,
                 error: type[Exception] = NotHealthy) -> None:
    """Probe ``url`` every ``interval`` s until it answers with HTTP 200. Raises ``error`` (a
    :class:`NotHealthy` unless told) naming ``what`` and ``log`` when ``proc`` exits first or
    ``timeout`` s pass."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if proc is not None and proc.poll() is not None:
            raise error(f"{what} exited with code {proc.returncode}; see {log}")
        if is_healthy(url, probe_timeout):
            return
        time.sleep(interval)
    raise error(f"{what} not healthy at {url} after {timeout:.0f} s; see {log}")


def stop_process(proc: subprocess.Popen | None, *, group: bool = False) -> None:
    """SIGTERM, then SIGKILL after 5 s, and reap. ``group``: ``proc`` leads a session of its own
    (``start_new_session``) and every process in it is signalled, and whatever is left of it once
    ``proc`` ended is killed (a server's workers, which a SIGKILL of their parent would orphan)."""
    if proc is None or (proc.poll() is not None and not group):
        return
    if proc.poll() is None:
        _send(proc, signal.SIGTERM, group)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            _send(proc, signal.SIGKILL, group)
            proc.wait()
    if group:
        _send(proc, signal.SIGKILL, group)  # stragglers of the group


def _send(proc: subprocess.Popen, sig: signal.Signals, group: bool) -> None:
    with contextlib.suppress(ProcessLookupError):  # it (or its whole group) is gone already
        if group:
            os.killpg(proc.pid, sig)
        elif proc.poll() is None:
            proc.send_signal(sig)
