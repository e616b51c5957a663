"""One "host" of the cross-host tests: a process with its own ACE_HOME calls a slow step that
another host may be calling at the same moment (tests/storage/test_locks.py).

    python -m tests.storage.two_hosts VALUE   # from the checkout; prints the step's result as JSON

The step sleeps 2 s, so two hosts started together overlap unless the lock serialises them.
"""

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from flows.artifacts import ArtifactStore  # noqa: E402
from flows.caching import step  # noqa: E402


@step(version="1")
def slow_shared_step(value: int) -> dict:
    time.sleep(2.0)
    return {"value": value, "ref": ArtifactStore().save_text("v.txt", f"{value} computed at {time.time()}")}


if __name__ == "__main__":
    from prefect import flow

    @flow(name="two-hosts")
    def one_call(value: int) -> dict:
        return slow_shared_step(value)

    out = one_call(int(sys.argv[1]))
    print(json.dumps({"value": out["value"], "sha256": out["ref"].sha256}))
