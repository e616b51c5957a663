"""The multihost fixture: the stack's services on a bridge, hosts A, B and C in network
namespaces of their own, a process worker on A and on B (tests/multihost/cluster.py)."""

from __future__ import annotations

import os
import shutil

import pytest

from tests.multihost.cluster import cluster as start_cluster


def _missing() -> str | None:
    if os.geteuid() != 0:
        return "the multihost tests need root (network namespaces)"
    for tool in ("ip", "unshare"):
        if shutil.which(tool) is None:
            return f"the multihost tests need `{tool}`"
    return None


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    if (missing := _missing()) is not None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"CI=true: {missing}")
        pytest.skip(missing)
    with start_cluster(tmp_path_factory.mktemp("multihost"), ["host-a", "host-b", "host-c"],
                       workers_on=["host-a", "host-b"]) as running:
        yield running
