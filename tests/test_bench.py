"""The benchmarks still run (tiny mode); their full figures live in docs/performance.md."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
STUDIES = BENCH / "studies"  # the scripts that recorded a decision (bench/studies/README.md)
ONE_CELL = "<one-cell sweep>"


def one_cell_sweep(folder: Path) -> str:
    """A one-cell sweep (eps-LSR on the smoke profile): what the sweep benchmarks run in tiny mode here."""
    path = folder / "one_cell.yaml"
    path.write_text("sweep:\n  name: one_cell\n  profile: smoke\n  frameworks: [eps-lsr]\n  ratios: [0.5]\n"
                    "  seeds: [0]\n")
    return str(path)


@pytest.mark.parametrize(
    "script, expected",
    [
        (["bench_dataset.py"], "| physics (pymunk settle) |"),
        (["bench_folding.py"], "| F_100 + holdout"),
        pytest.param(["folding_task.py"], "oracle planner per goal", marks=pytest.mark.slow),
        (["bench_roadmap.py"], "partitions equal"),
        pytest.param(["bench_mm.py"], "MM throughput ratio fp32 channels-last / fp32", marks=pytest.mark.slow),
        (["studies/calibration.py"], "choices:"),
        pytest.param(["bench_orchestration.py", ONE_CELL], "orchestration overhead per step call",
                     marks=pytest.mark.slow),
    ],
)
def test_benchmark_runs_in_tiny_mode(script, expected, tmp_path, request):
    args = [one_cell_sweep(tmp_path) if a == ONE_CELL else a for a in script[1:]]
    env = dict(os.environ)
    if ONE_CELL in script:  # a sweep: on the session's Prefect server, not an embedded one per process
        env["PREFECT_API_URL"] = request.getfixturevalue("prefect_api")
    out = subprocess.run([sys.executable, str(BENCH / script[0]), *args, "--tiny"], capture_output=True,
                         text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert expected in out.stdout


@pytest.mark.slow
def test_sweep_benchmark_second_run_is_fully_cached(tmp_path, prefect_api):
    """bench_sweep --tiny runs cold then again on the same home: the second executes nothing."""
    import json

    env = {**os.environ, "PREFECT_API_URL": prefect_api}  # the session's server, not an embedded one per run
    out = subprocess.run([sys.executable, str(BENCH / "bench_sweep.py"), one_cell_sweep(tmp_path), "--tiny"],
                         capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    cold, cached = json.loads(next(line for line in out.stdout.splitlines() if line.startswith("[")))
    assert cold["steps_executed"] > 0 and cached["steps_executed"] == 0
    assert cold["steps_naive"] == cached["steps_naive"]
    assert 0 < cached["peak_tree_rss_gib"] < 24


def test_the_execution_studies_rule_on_hand_made_paired_tables():
    """bench/studies/closed_loop_execution.py's pre-registered rule: a mean paired gain > 2 pp with its 95 % interval
    above 0."""
    import importlib.util

    import pandas as pd

    spec = importlib.util.spec_from_file_location("closed_loop_execution", STUDIES / "closed_loop_execution.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    base = [10.0, 20.0, 30.0, 40.0]

    def decide(gains, baseline="every_step", challenger="on_deviation"):
        df = pd.DataFrame({baseline: base, challenger: [b + g for b, g in zip(base, gains)]})
        return study.decide(df, baseline, challenger)

    adopt, text = decide([5, 4, 6, 4])
    assert adopt and "+4.8 pp" in text and "**on_deviation** becomes" in text
    assert not decide([1, 1.5, 1, 1.5])[0]  # consistent but below 2 pp
    assert not decide([20, -15, 10, -5])[0]  # 2.5 pp on average, the interval spans 0
    adopt, text = decide([5, 4, 6, 4], "node", "latent")
    assert adopt and "**latent** becomes" in text
    adopt, text = decide([-3, -2, -4, -3], "node", "latent")
    assert not adopt and "**node** stays" in text
    adopt, text = decide([3, 2.5, 3.5, 2.5], "on_deviation", "at_end")
    assert adopt and "**at_end** becomes" in text
    assert study.FIRST_STUDY["replan"] == ("every_step", "on_deviation") and "at_end" in study.SETTINGS["replan"]


def test_the_selection_studies_decision_rule_on_hand_made_gaps():
    """bench/studies/selection_study.py: the smallest mean gap wins (ties within 0.5 pp by rule, then constant
    order); a frozen candidate stays unless beaten by more than the margin; --among restricts the field."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("selection_study", STUDIES / "selection_study.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    gaps = {"cmax:10": 7.0, "cmax:20": 6.8, "cmax-base:10": 5.5, "lcc:0.8": 2.0, "lcc-base:0.8": 2.3}
    assert study.decide(gaps) == "lcc:0.8"  # lcc-base:0.8 is tied, lcc comes first
    assert study.decide(gaps, keep="cmax:10", margin=1.0) == "lcc:0.8"
    among = ["cmax:10", "cmax-base:10"]
    assert study.decide(gaps, keep="cmax:10", among=among, margin=1.0) == "cmax-base:10"  # 1.5 pp better
    assert study.decide({**gaps, "cmax-base:10": 6.2}, keep="cmax:10", among=among, margin=1.0) == "cmax:10"
    assert study.decide({"cmax:10": 3.0, "cmax:20": 2.8}) == "cmax:10"  # tied: the constant listed first
    with pytest.raises(SystemExit, match="cmax-base:10"):
        study.decide({"cmax:10": 1.0}, keep="cmax:10", among=among)


def test_the_closed_loop_study_s_decision_rule_on_hand_made_scores():
    """bench/studies/selection_closed_loop.py's pre-registered rule: the frozen lcc:0.8 stays unless a challenger's
    mean paired gain exceeds 2 pp with its 95 % interval above 0; of several, the highest mean."""
    import importlib.util

    import pandas as pd

    spec = importlib.util.spec_from_file_location("selection_closed_loop", STUDIES / "selection_closed_loop.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    keep = [50.0, 60.0, 70.0, 40.0, 55.0, 65.0]

    def table(cmax_gain, lcc9_gain):
        return pd.DataFrame({"lcc:0.8": keep, "cmax:10": [k + g for k, g in zip(keep, cmax_gain)],
                             "lcc:0.9": [k + g for k, g in zip(keep, lcc9_gain)]})

    frozen = study.STUDIES["connect_rule"].keep
    winner, lines = study.decide(table([10, 12, 9, 11, 10, 12], [3, 4, 3, 4, 3, 4]), frozen)
    assert winner == "cmax:10" and len(lines) == 2 and "cmax:10 - lcc:0.8: +10.7 pp" in lines[0]
    assert study.decide(table([3, 4, 3, 4, 3, 4], [10, 12, 9, 11, 10, 12]), frozen)[0] == "lcc:0.9"  # the higher mean
    assert study.decide(table([1, 2, 1, 2, 1, 2], [0, 0, 0, 0, 0, 0]), frozen)[0] == "lcc:0.8"  # consistent, <= 2 pp
    assert study.decide(table([30, -20, 25, -15, 10, -10], [0] * 6), frozen)[0] == "lcc:0.8"  # 3.3 pp, spans 0


def test_the_sixth_study_pairs_cells_and_keeps_the_papers_factor_unless_beaten():
    """The reliability-factor study: the frozen 1.0 is the keep, candidates are the factor's overrides,
    cells pair by (framework, ratio, seed) whatever order each candidate's runs came in."""
    import importlib.util

    import pandas as pd

    spec = importlib.util.spec_from_file_location("selection_closed_loop", STUDIES / "selection_closed_loop.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    six = study.STUDIES["reliability_factor"]
    assert six.keep == "1.0" and six.candidates["0.5"] == ["ace.lpm.reliability_factor=0.5"]
    cells = pd.DataFrame({"framework": ["c-lsr", "ace-lsr", "c-lsr"], "ratio": [0.5] * 3, "seed": [0, 0, 1]})
    by = {"1.0": cells.assign(score=[50.0, 70.0, 60.0]),
          "0.5": cells.iloc[::-1].assign(score=[64.0, 75.0, 55.0])}  # reversed: seed 1's c-lsr first
    table = study.paired_table(by)
    assert list(table["1.0 score"]) == [70.0, 50.0, 60.0]  # ace-lsr first, then c-lsr by seed
    assert list(table["0.5 score"] - table["1.0 score"]) == [5.0, 5.0, 4.0]
    scores = table[["1.0 score", "0.5 score"]].rename(columns=lambda k: k.removesuffix(" score"))
    winner, lines = study.decide(scores, six.keep)
    assert winner == "0.5" and "0.5 - 1.0: +4.7 pp" in lines[0]
    winner, _ = study.decide(scores.assign(**{"0.5": scores["1.0"] + [3.0, -2.0, 4.0]}), six.keep)
    assert winner == "1.0"  # +1.7 pp: not above the 2 pp margin


def test_the_training_budget_study_pairs_a_candidate_with_the_reference_by_seed():
    import importlib.util

    import pandas as pd

    spec = importlib.util.spec_from_file_location("training_budget", STUDIES / "training_budget.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    ref = pd.DataFrame({"framework": ["eps-lsr"] * 3 + ["ace-lsr"], "seed": [0, 1, 2, 0], "m": [80.0, 70.0, 60.0, 5.0]})
    cand = pd.DataFrame({"framework": ["eps-lsr"] * 2, "seed": [2, 0], "m": [61.0, 77.0]})
    diffs = study.paired(ref, cand, "eps-lsr", "m")
    assert diffs.to_dict() == {0: -3.0, 2: 1.0}  # by seed, only the seeds both ran
    assert study.paired(ref, cand, "ace-lsr", "m").empty
    assert list(study.CANDIDATES) == [0, 1, 2, 3, 4] and study.SWEEP == "training_budget"
    good = {"seeds": 5, "ok": True, "test_ok": True}
    assert study.passes([{"framework": "eps-lsr", **good}, {"framework": "ace-lsr", **good}])
    assert not study.passes([{"framework": "eps-lsr", **good}, {"framework": "ace-lsr", **good, "test_ok": False}])
    assert not study.passes([{"framework": "eps-lsr", **good}, {"framework": "ace-lsr", **good, "seeds": 4}])
    assert not study.passes([{"framework": "eps-lsr", **good}])  # one framework not run
    recorded = study.recorded_reference(STUDIES / "training_budget_reference.csv")  # the record docs/ wrote down
    assert len(recorded) == 10 and sorted(set(recorded["framework"])) == ["ace-lsr", "eps-lsr"]
    by_cell = recorded.set_index(["framework", "seed"])
    doc = (BENCH.parent / "docs" / "training-budget.md").read_text()
    table = doc[doc.index("| seed | eps-LSR validation % any | eps-LSR test % any |"):].split("\n")[2:7]
    for line in table:  # the CSV is docs/training-budget.md's reference table, every value
        seed, eps_val, eps_test, ace_val, ace_test = (float(c) for c in line.strip("|").split("|"))
        seed = int(seed)
        assert list(by_cell.loc[("eps-lsr", seed), [study.DECIDES, study.CHECK]]) == [eps_val, eps_test]
        assert list(by_cell.loc[("ace-lsr", seed), [study.DECIDES, study.CHECK]]) == [ace_val, ace_test]
    cand = recorded.assign(**{study.DECIDES: recorded[study.DECIDES] - 1.0, study.CHECK: recorded[study.CHECK] - 3.0})
    rows = study.verdicts(recorded, cand)  # no MM seconds in a record: the ratio is left out
    assert [(r["framework"], r["seeds"], round(r["mean"], 6), r["ok"], r["test_ok"], r["seconds"]) for r in rows] == [
        ("eps-lsr", 5, -1.0, True, False, "-"), ("ace-lsr", 5, -1.0, True, False, "-")]
    assert not study.passes(rows)  # the test pairs disagree


def test_the_sweep_benchmark_on_a_work_pool_asks_for_the_stack_first(tmp_path):
    """--dispatch deployment measures the stack the shell points at: without its variables it stops
    at once, naming what to set, before any cell runs."""
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    out = subprocess.run([sys.executable, str(BENCH / "bench_sweep.py"), one_cell_sweep(tmp_path), "--dispatch",
                          "deployment"], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode != 0 and "ace stack env" in out.stderr


def test_the_folding_depth_probe_enumerates_and_calibrates_a_shallow_task():
    """bench/studies/folding_mix.py depth, at two folds: the nominal states by depth, and the label
    rule calibrated on noise of up to two folds (the probe docs/folding-v2.md ran at four)."""
    out = subprocess.run([sys.executable, str(STUDIES / "folding_mix.py"), "depth", "--depth", "2", "--sequences",
                          "60"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    import json

    probe = json.loads(out.stdout)
    assert probe["by_depth"] == [1, 14, 98] and probe["states"] == 113
    assert 0.5 < probe["own_iou_p1"] <= probe["own_iou_median"] <= 1 and 0 <= probe["pct_mislabelled"] <= 5


@pytest.mark.slow
def test_the_folding_mix_study_scores_a_collection():
    out = subprocess.run([sys.executable, str(STUDIES / "folding_mix.py"), "mix", "--seeds", "1", "--trials", "2"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    import json

    last = out.stdout.splitlines()[-1]
    assert last.startswith("mean ")
    mean = json.loads(last.removeprefix("mean "))  # data seed 0, as docs/folding-v2.md's per-seed table
    assert mean["goals_in_f50"] == 5 and mean["binned_actions"] == 127 and mean["cover_f100"] == 1.0


def test_the_sweep_benchmark_passes_its_overrides_to_every_cell(tmp_path):
    """--set reaches `ace run`: a key no config has stops the sweep before any work (a run with a
    valid one, compute.precision=fp32, is what docs/performance.md measures on a bf16 CPU)."""
    out = subprocess.run([sys.executable, str(BENCH / "bench_sweep.py"), one_cell_sweep(tmp_path), "--home",
                          str(tmp_path / "home"), "--set", "compute.no_such_setting=1"], capture_output=True, text=True,
                         timeout=300, env={k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"})
    assert out.returncode != 0 and "no_such_setting" in out.stderr and "failed with exit status 2" in out.stderr


def test_the_memory_probe_tells_a_live_array_from_memory_the_allocator_keeps():
    """bench/studies/memory_arenas.py: a mapping holding a live numpy array is named by it; in a
    process of its own, whose first 30 MB block glibc maps by itself."""
    code = f"""
import sys; sys.path.insert(0, {str(STUDIES)!r})
import numpy as np, memory_arenas as m
a = np.ones(30_720_000, np.uint8)
print(len(m.mappings(30000)))
m.report(30000, "probe")
del a
print(len(m.mappings(30000)))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["1", "0"], out.stdout  # freed: glibc unmaps a block it mapped by itself
    assert "array (30720000,) uint8" in out.stderr and "nothing live" not in out.stderr, out.stderr


def test_the_sweep_benchmark_samples_the_stack_s_workers_and_their_children(tmp_path, monkeypatch):
    """On a work pool the cells run in children of the stack's process workers, outside the sweep's
    process tree: bench_sweep finds the workers in the stack's state and sums their trees' memory."""
    import importlib.util
    import json
    import time

    spec = importlib.util.spec_from_file_location("bench_sweep", BENCH / "bench_sweep.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    monkeypatch.setenv("ACE_HOME", str(tmp_path))
    assert bench.stack_workers() == []  # no stack in this home
    # a "worker" whose child holds 64 MiB (written, so resident), as a flow run in a process worker
    ready = tmp_path / "ready"
    hold = f"import pathlib, time; b = b'x' * (64 << 20); pathlib.Path({str(ready)!r}).touch(); time.sleep(60)"
    worker = subprocess.Popen([sys.executable, "-c", "import subprocess, sys, time; "
                               f"p = subprocess.Popen([sys.executable, '-c', {hold!r}]); time.sleep(60)"],
                              start_new_session=True)  # its child in its process group, killed with it
    try:
        (tmp_path / "stack").mkdir()
        (tmp_path / "stack" / "state.json").write_text(json.dumps({"workers": [{"name": "w", "pid": worker.pid}]}))
        assert bench.stack_workers() == [worker.pid]
        deadline = time.time() + 60
        while not ready.exists() and time.time() < deadline:
            time.sleep(0.05)
        alone, largest = bench.tree_rss(worker.pid)
        assert largest >= 64 << 20 and alone > largest  # the child's bytes, and the worker's own
        both, _ = bench.tree_rss(os.getpid(), worker.pid)
        assert both >= alone + bench._rss_bytes(os.getpid())  # the roots' trees summed
        # the sampler asks for the workers at every sample (a revived one has a new pid)
        asked = []
        sampler = bench.MemorySampler(os.getpid(), interval=0.05,
                                      more=lambda: asked.append(1) or bench.stack_workers())
        revived = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
        try:
            sampler.start()
            deadline = time.time() + 30
            while len(asked) < 3 and time.time() < deadline:
                time.sleep(0.05)
            assert sampler.roots_seen == {worker.pid}
            # the stack revives a worker: its state names the new pid, which the next samples take
            state = {"workers": [{"name": "w", "pid": worker.pid}, {"name": "w2", "pid": revived.pid}]}
            (tmp_path / "stack" / "state.json").write_text(json.dumps(state))
            seen = len(asked)
            while len(asked) < seen + 3 and time.time() < deadline:
                time.sleep(0.05)
            sampler.stop()
        finally:
            revived.kill()
            revived.wait()
        assert sampler.roots_seen == {worker.pid, revived.pid} and sampler.peak_single >= 64 << 20
        assert sampler.peak_total >= alone
    finally:
        os.killpg(worker.pid, 9)
        worker.wait()


def test_the_interpreter_lock_study_times_a_copy_alone_as_threads_and_as_processes():
    """bench/studies/interpreter_lock.py, tiny: one repetition of each of its three timings."""
    import json

    out = subprocess.run([sys.executable, str(STUDIES / "interpreter_lock.py"), "--pairs", "10", "--reps", "1"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    (row,) = json.loads(out.stdout)
    assert row["rep"] == 0 and all(row[k] > 0 for k in ("alone_s", "two_threads_s", "two_processes_s"))
    assert "two as threads" in out.stderr
