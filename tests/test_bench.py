"""The benchmarks still run (tiny mode); their full figures live in docs/performance.md."""

import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


@pytest.mark.parametrize(
    "script, expected",
    [
        (["bench_dataset.py"], "| physics (pymunk settle) |"),
        (["bench_folding.py"], "| F_100 + holdout"),
        (["bench_roadmap.py"], "partitions equal"),
        (["bench_mm.py"], "MM throughput ratio bf16 / fp32"),
        (["calibrate.py"], "choices:"),
        (["bench_orchestration.py", "smoke_ratio"], "orchestration overhead per step call"),
    ],
)
def test_benchmark_runs_in_tiny_mode(script, expected):
    out = subprocess.run([sys.executable, str(BENCH / script[0]), *script[1:], "--tiny"], capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert expected in out.stdout


def test_sweep_benchmark_second_run_is_fully_cached():
    """bench_sweep --tiny runs cold then again on the same home: the second executes nothing."""
    import json

    out = subprocess.run([sys.executable, str(BENCH / "bench_sweep.py"), "smoke_ratio", "--tiny"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    cold, cached = json.loads(next(line for line in out.stdout.splitlines() if line.startswith("[")))
    assert cold["steps_executed"] > 0 and cached["steps_executed"] == 0
    assert cold["steps_naive"] == cached["steps_naive"]
    assert 0 < cached["peak_tree_rss_gib"] < 24
