"""The benchmarks still run (tiny mode); their full figures live in docs/performance.md."""

import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


@pytest.mark.parametrize(
    "script, expected",
    [
        ("bench_dataset.py", "| physics (pymunk settle) |"),
        ("bench_roadmap.py", "partitions equal"),
        ("bench_mm.py", "throughput ratio step / plain"),
    ],
)
def test_benchmark_runs_in_tiny_mode(script, expected):
    out = subprocess.run([sys.executable, str(BENCH / script), "--tiny"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert expected in out.stdout
