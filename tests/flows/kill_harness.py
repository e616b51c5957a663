"""Run the ``ace`` command, SIGKILLing itself at a chosen instant (for the torture tests).

    python tests/flows/kill_harness.py POINT N ace-args...

POINT is where the N-th event kills the process (0 = never):
- ``log``: inside a logging step, after its N-th batch of metric points reached MLflow;
- ``checkpoint``: in the middle of the N-th checkpoint write (half the bytes written);
- ``commit``: right after the N-th step result is committed, before its ledger line.
Only the test patches these functions; the project's code has no kill switches.
"""

import os
import signal
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from ace_tasks import compute, vae_training  # noqa: E402
from flows import caching, tracking
from ops import cli  # noqa: E402

point, n, argv = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
seen = 0


def _tick() -> None:
    global seen
    seen += 1
    if seen == n:
        os.kill(os.getpid(), signal.SIGKILL)


if point == "log":
    real_log = tracking.log_metrics

    def log_metrics(*args, **kwargs):
        real_log(*args, **kwargs)
        _tick()

    tracking.log_metrics = log_metrics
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
        real_commit(self, *args, **kwargs)
        _tick()

    caching.Step._commit = _commit
elif point != "none":
    raise SystemExit(f"unknown kill point {point!r}")

sys.exit(cli.main(argv))
