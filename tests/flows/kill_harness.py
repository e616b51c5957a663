"""Run the ``ace`` command, SIGKILLing itself at a chosen instant (for the torture tests).

    python tests/flows/kill_harness.py POINT N ace-args...

POINT is where the N-th event kills the process (0 = never):
- ``log``: inside a logging step, after its N-th batch of metric points reached MLflow;
- ``checkpoint``: in the middle of the N-th checkpoint write (half the bytes written);
- ``commit``: right after the N-th step result is committed, before its ledger line.
Only the test patches these functions; the project's code has no kill switches.

    python tests/flows/kill_harness.py --serve

A launcher (a "zygote"): it imports what a command needs once, then reads one JSON request a
line on stdin (``argv``: POINT N ace-args, ``env``, ``cwd``, ``out``/``err``: files for the
command's stdout and stderr, ``rc``: a file for its exit status) and forks a process for each,
which goes on as the command line above would after its imports (the kill point, then
``cli.main``): in a session of its own, with that environment, working directory and
``sys.argv``. It answers each request with the new process's pid and, once that process ended,
writes its exit status as ``Popen.returncode`` gives it (``-9`` for a SIGKILL; its CPU seconds
go to the launcher's log). A start then costs a fork, not the 7-12 s of CPU (measured here)
that importing torch, Prefect, MLflow and the project took each of the torture test's ten
``ace`` processes. Each is still a process of its own, killed, signalled and ended as one, and
it exits through the interpreter's own shutdown; Python reseeds ``random`` in a fork, and the
test starts two launchers (two hash seeds) and alternates between them, so that each pair of
processes that must agree (the two on one home, each killed attempt and the next) is as
independent as two ``ace`` commands.
"""

import os
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from ace_tasks import compute, vae_training  # noqa: E402
from flows import caching, tracking  # noqa: E402
from ops import cli  # noqa: E402

# What a sweep imports after the lines above (measured with -X importtime): imported by the
# launcher, before it forks.
PRELOAD = ("flows.sweep", "flows.ace_flow", "flows.report", "ops.session", "ops.display", "torch._dynamo",
           "sklearn.cluster", "scipy.optimize", "mlflow.tracking", "mlflow.store.tracking.sqlalchemy_store",
           "sqlalchemy.dialects.sqlite", "prefect.client.orchestration", "prefect.flow_engine", "matplotlib.pyplot",
           "sim.box.task", "sim.folding", "sim.toy")


def _serve() -> None:
    """The launcher's loop (see the module docstring); returns only in a forked process."""
    import importlib
    import json
    import select
    import threading

    import matplotlib

    matplotlib.use("Agg", force=True)  # as ace_tasks/plots.py does before its first picture
    for name in PRELOAD:
        importlib.import_module(name)
    if threading.active_count() != 1:  # fork copies only the calling thread
        raise SystemExit(f"the launcher must not fork with threads running: {threading.enumerate()}")
    children: dict[int, str] = {}  # pid -> its exit status file
    pending = b""
    while True:
        while children:  # reap every process that ended
            pid, status, usage = os.wait4(-1, os.WNOHANG)
            if pid == 0:
                break
            rc_path, rc = Path(children.pop(pid)), os.waitstatus_to_exitcode(status)
            tmp = rc_path.with_name(rc_path.name + ".tmp")
            tmp.write_text(str(rc))
            tmp.rename(rc_path)  # whole, or not there
            print(f"{rc_path.stem}: pid {pid} ended ({rc}) after {usage.ru_utime + usage.ru_stime:.1f} s of CPU",
                  file=sys.stderr, flush=True)
        if b"\n" not in pending:
            if not select.select([0], [], [], 0.05)[0]:
                continue
            data = os.read(0, 65536)
            if not data:  # the test closed stdin: done (nothing to flush; finalising ~4000 modules takes seconds)
                os._exit(0)
            pending += data
            continue
        line, pending = pending.split(b"\n", 1)
        req = json.loads(line)
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            _become(req)
            return
        children[pid] = req["rc"]
        os.write(1, f"{pid}\n".encode())


def _become(req: dict) -> None:
    """In the forked process: the command's session, environment, files and command line."""
    os.setsid()
    os.environ.clear()
    os.environ.update(req["env"])
    os.chdir(req["cwd"])
    null = os.open(os.devnull, os.O_RDONLY)
    out = os.open(req["out"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    err = os.open(req["err"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    for fd, target in ((null, 0), (out, 1), (err, 2)):
        os.dup2(fd, target)
        os.close(fd)
    sys.argv = [__file__, *req["argv"]]
    cli.STARTED = time.time()  # the command's start, for the wall-clock it prints


if sys.argv[1:] == ["--serve"]:
    _serve()

point, n, argv = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
seen = 0


def _tick() -> None:
    global seen
    seen += 1
    if seen == n:
        os.kill(os.getpid(), signal.SIGKILL)


if point == "log":  # every metric goes through log_metric_history (log_metrics too)
    real_log = tracking.log_metric_history

    def log_metric_history(*args, **kwargs):
        real_log(*args, **kwargs)
        _tick()

    tracking.log_metric_history = log_metric_history
elif point == "checkpoint":
    def save_atomic(obj, path):
        data = compute.save_bytes(obj)
        tmp = Path(path).with_name(f".{Path(path).name}.tmp{os.getpid()}")
        tmp.write_bytes(data[: len(data) // 2])
        _tick()
        compute.write_atomic(path, data)

    vae_training.save_atomic = save_atomic
elif point == "commit":
    real_commit = caching.Step._commit

    def _commit(self, *args, **kwargs):
        committed = real_commit(self, *args, **kwargs)  # the key's result (this one, or another process's)
        _tick()
        return committed

    caching.Step._commit = _commit
elif point != "none":
    raise SystemExit(f"unknown kill point {point!r}")

sys.argv = [sys.argv[0], *argv]  # the command line of the ``ace`` command it runs
sys.exit(cli.main())  # as the ``ace`` script calls it (the same exit)
