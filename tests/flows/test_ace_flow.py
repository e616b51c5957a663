"""End to end through a real Prefect API server and an embedded MLflow store."""

import json
import re
from pathlib import Path

import pytest

from configs.loader import load_config
from flows import tracking
from flows.artifacts import ArtifactRef, ArtifactStore
from flows.ledger import read_ledger

pytestmark = pytest.mark.flow


def executed(step_name: str) -> int:
    return sum(e["step"] == step_name for e in read_ledger())


@pytest.mark.slow
@pytest.mark.fresh_mlflow_store  # the first run makes the MLflow store
def test_dataset_flow_caches_logs_once_and_heals_broken_artifacts(prefect_api, ace_home):
    from flows.ace_flow import ace_run

    cfg = load_config("smoke", ["framework=dataset"])
    first = ace_run(cfg)
    assert executed("generate_dataset") == 1 and executed("log_dataset_card") == 1
    assert (ace_home / "mlflow.db").exists()

    # A second run is served from the cache: no step body runs again.
    second = ace_run(cfg)
    assert second == first
    assert executed("generate_dataset") == 1
    assert executed("describe_dataset") == 1
    assert executed("log_dataset_card") == 1

    # MLflow: one run for the key, one point per metric, the card and config logged.
    c = tracking.client()
    exp = c.get_experiment_by_name(cfg.mlflow.experiment)
    runs = c.search_runs([exp.experiment_id])
    assert len(runs) == 1 and runs[0].info.run_id == first["mlflow_run_id"]
    run = runs[0]
    assert run.info.status == "FINISHED"
    assert run.data.params["dataset.n_pairs"] == "40" and run.data.params["sim.image_size"] == "32"
    assert run.data.metrics["dataset/T100/n_pairs"] == 40
    assert run.data.metrics["dataset/T50/n_pairs"] == 20
    assert len(c.get_metric_history(run.info.run_id, "dataset/T100/transition_coverage")) == 1
    logged = {a.path for a in c.list_artifacts(run.info.run_id, "dataset")}
    assert logged == {"dataset/dataset_card.json", "dataset/dataset_card.md", "dataset/sample_pairs.png"}
    assert "config.yaml" in {a.path for a in c.list_artifacts(run.info.run_id)}

    # A deleted artifact is recomputed, not handed out as a dangling reference.
    store = ArtifactStore()
    pairs = ArtifactRef.model_validate(first["dataset"]["pairs"])
    store.path(pairs).unlink()
    third = ace_run(cfg)
    assert executed("generate_dataset") == 2
    assert store.is_valid(pairs) and third["dataset"] == first["dataset"]  # deterministic: same bytes
    assert executed("describe_dataset") == 1  # downstream inputs unchanged: still cached

    # A corrupted artifact too.
    path = store.path(pairs)
    path.write_bytes(path.read_bytes()[:-10] + b"0123456789")
    ace_run(cfg)
    assert executed("generate_dataset") == 3 and store.is_valid(pairs)
    assert len(c.search_runs([exp.experiment_id])) == 1  # still one run


@pytest.mark.slow
def test_changed_config_is_a_new_run_and_recomputes(prefect_api, ace_home):
    from flows.ace_flow import ace_run

    a = ace_run(load_config("smoke", ["framework=dataset"]))
    b = ace_run(load_config("smoke", ["framework=dataset", "sim.distinctness=0.3"]))
    assert a["mlflow_run_id"] != b["mlflow_run_id"]
    assert a["dataset"]["pairs"] != b["dataset"]["pairs"]
    assert executed("generate_dataset") == 2


@pytest.mark.slow
def test_eps_lsr_flow_logs_every_metric_and_reuses_the_mm(prefect_api, ace_home, tmp_path):
    from flows.ace_flow import ace_run

    cfg = load_config("toy")  # the toy task: its plans succeed, so the scores below are real
    out = ace_run(cfg)
    c = tracking.client()
    run = c.get_run(out["mlflow_run_id"])
    assert run.info.run_name == "eps-lsr__T50__seed0"
    assert run.data.tags["framework"] == "eps-lsr" and run.data.tags["subset"] == "T50"
    m = run.data.metrics
    for prefix in ("eval", "eval_testbest"):
        for k in ("pct_trans", "pct_all", "pct_any", "pct_trans_strict", "pct_any_strict", "pct_all_strict",
                  "plans_per_case", "no_path_cases", "w"):
            assert f"{prefix}/{k}" in m, f"{prefix}/{k} not logged"
    assert 0 <= m["eval/pct_all"] <= m["eval/pct_any"] <= 100
    assert m["eval/pct_any"] >= 80 and m["eval/mean_plan_actions"] >= 2  # plans of 2+ actions, mostly right
    assert m["eval/pct_any"] == out["eval"]["eval/pct_any"]
    # the headline roadmap's plans, executed in closed loop on the first test pairs
    assert m["exec/n_trials"] == min(cfg.execution.n_pairs, cfg.eval.n_test_pairs)
    assert 0 < m["exec/pct_success"] <= 100 and m["exec/pct_success"] == out["eval"]["exec/pct_success"]
    assert sum(m[f"exec/stop_{s}"] for s in ("at_goal", "no_plan", "step_limit", "no_action")) == m["exec/n_trials"]
    assert 0 <= m["exec/success_path_weighted"] <= m["exec/pct_success"] <= m["exec/pct_reachable"] <= 100
    assert {"exec/pct_left_goal", "exec/pct_revisit", "exec/mean_extra_actions"} <= set(m)
    executed_doc = json.loads(Path(c.download_artifacts(run.info.run_id, "exec/execution.json",
                                                        str(tmp_path))).read_text())
    assert executed_doc["budget"]["planner"][-1] == pytest.approx(m["exec/pct_success"], abs=1e-3)  # all allowed
    assert len(executed_doc["budget"]["optimal"]) == cfg.execution.max_steps + 1
    assert {a.path for a in c.list_artifacts(run.info.run_id, "exec")} == {"exec/execution.json",
                                                                          "exec/success_by_budget.png"}
    # per-epoch MM curves and per-w grid curves, one point per step
    assert len(c.get_metric_history(run.info.run_id, "mm/train_loss")) == m["mm/epochs"] >= cfg.vae.min_epochs
    for key in ("mm/beta", "mm/dm", "mm/gap", "mm/val_loss"):
        assert key in m
    assert cfg.roadmap.method == "v2"
    grid = json.loads(Path(c.download_artifacts(run.info.run_id, "lsr/w_grid.json", str(tmp_path))).read_text())
    rows = [r for r in grid["rows"] if "skipped" not in r]
    assert {r["w"] for r in rows} >= set(cfg.roadmap.v2_grid.values)
    assert sum(r.get("optimised", False) for r in rows) <= 1  # V2's optimised cut, unless already on the grid
    assert len(c.get_metric_history(run.info.run_id, "grid/test_pct_any")) == len(rows)
    logged = {a.path for a in c.list_artifacts(run.info.run_id, "lsr")}
    assert logged == {"lsr/w_grid.json", "lsr/w_grid.png", "lsr/plans.png"}
    assert executed("train_mm") == 1

    # Another roadmap method on the same data, MM config and seed: the MM is reused.
    other = ace_run(load_config("toy", ["roadmap.method=epsilon"]))
    assert other["mlflow_run_id"] != out["mlflow_run_id"]
    assert executed("train_mm") == 1 and executed("encode_latents") == 1
    assert executed("evaluate_roadmaps") == 2
    # And a re-run of the first config logs nothing twice.
    ace_run(cfg)
    assert len(c.get_metric_history(run.info.run_id, "mm/train_loss")) == m["mm/epochs"]
    assert len(c.get_metric_history(run.info.run_id, "eval/pct_any")) == 1

    # Execution settings chosen on validation pairs: only the execution reruns, on the validation pairs.
    val = ace_run(load_config("toy", ["execution.pairs=validation", "execution.replan=every_step"]))
    assert executed("execute_plans") == 3 and executed("train_mm") == 1 and executed("evaluate_roadmaps") == 2
    from ace_tasks import datasets, scoring

    store = ArtifactStore()
    hold = datasets.load_holdout(store.open(ArtifactRef.model_validate(out["dataset"]["holdout"])))
    pairs = scoring.sample_eval_pairs(len(hold), cfg.eval.n_test_pairs, cfg.eval.n_val_pairs, cfg.eval.seed)
    doc = json.loads(Path(c.download_artifacts(val["mlflow_run_id"], "exec/execution.json", str(tmp_path))).read_text())
    n = len(doc["trials"])
    assert n == min(cfg.execution.n_pairs, len(pairs.val_start)) > 0
    assert [(t["start"], t["goal"]) for t in doc["trials"]] == list(zip(hold.states[pairs.val_start[:n]].tolist(),
                                                                       hold.states[pairs.val_goal[:n]].tolist()))


@pytest.mark.slow
def test_precision_is_part_of_the_key_and_auto_resolves_per_machine(prefect_api, ace_home, monkeypatch):
    from ace_tasks import compute
    from flows.ace_flow import ace_run

    fp32 = ace_run(load_config("smoke", ["compute.precision=fp32"]))
    bf16 = ace_run(load_config("smoke", ["compute.precision=bf16"]))
    # the model steps recompute, nothing upstream of the MM does
    assert executed("train_mm") == 2 and executed("encode_latents") == 2
    assert executed("generate_dataset") == 1 and executed("describe_dataset") == 1
    assert bf16["mlflow_run_id"] != fp32["mlflow_run_id"]
    params = tracking.client().get_run(bf16["mlflow_run_id"]).data.params
    assert params["compute.precision"] == "bf16"

    # auto is never a key: on a machine with bf16 units it is the bf16 run, elsewhere the fp32 one
    n_steps = len(read_ledger())
    monkeypatch.setattr(compute, "cpu_has_native_bf16", lambda cpuinfo=None: True)
    assert ace_run(load_config("smoke", ["compute.precision=auto"]))["mlflow_run_id"] == bf16["mlflow_run_id"]
    monkeypatch.setattr(compute, "cpu_has_native_bf16", lambda cpuinfo=None: False)
    assert ace_run(load_config("smoke", ["compute.precision=auto"]))["mlflow_run_id"] == fp32["mlflow_run_id"]
    assert len(read_ledger()) == n_steps  # both fully cached
    # bf16 always trains channels-last: asking for it too is the same run, not a second key
    same = ace_run(load_config("smoke", ["compute.precision=bf16", "compute.channels_last=true"]))
    assert same["mlflow_run_id"] == bf16["mlflow_run_id"] and len(read_ledger()) == n_steps


@pytest.mark.slow
def test_compute_channels_last_reaches_the_mm_and_the_sm_trainings(prefect_api, ace_home, monkeypatch):
    from ace_tasks import compute, suggestion, vae_training
    from flows.ace_flow import ace_run

    layouts: list[tuple[str, str, bool]] = []
    for module in (vae_training, suggestion):
        def recording(precision, channels_last=False, _name=module.__name__):
            layouts.append((_name, precision, channels_last))
            return compute.memory_format(precision, channels_last)

        monkeypatch.setattr(module, "memory_format", recording)
    ace_run(load_config("smoke", ["framework=a-lsr", "compute.precision=fp32", "compute.channels_last=true"]))
    used = {(name, cl) for name, precision, cl in layouts if precision == "fp32"}
    assert ("ace_tasks.vae_training", True) in used and ("ace_tasks.suggestion", True) in used
    assert not any(cl is False for _, _, cl in layouts)


FRAMEWORK_NAMES = ("eps-lsr", "ab-lsr", "a-lsr", "c-lsr", "eb-lsr", "e-lsr", "ace-lsr")


@pytest.mark.slow
def test_seven_frameworks_run_end_to_end_and_share_steps(prefect_api, ace_home):
    from collections import Counter

    from flows.ace_flow import ace_run, pipeline
    from flows.plan import planning
    from storage import settings

    with planning() as plan:  # before anything exists: what will the seven runs call and compute?
        for fw in FRAMEWORK_NAMES:
            pipeline(load_config("toy", [f"framework={fw}"]), run_id=f"(new run for {fw})")
    outs = {fw: ace_run(load_config("toy", [f"framework={fw}"])) for fw in FRAMEWORK_NAMES}
    calls = read_ledger(settings.calls_ledger_path())
    assert Counter(p.step for p in plan.steps) == Counter(e["step"] for e in calls)  # the plan saw every call
    assert Counter(p.step for p in plan.to_compute()) == Counter(e["step"] for e in read_ledger())
    c = tracking.client()
    for fw, out in outs.items():
        run = c.get_run(out["mlflow_run_id"])
        assert run.info.status == "FINISHED" and run.data.tags["framework"] == fw
        m = run.data.metrics
        for k in ("eval/pct_trans", "eval/pct_all", "eval/pct_any"):
            assert k in m, f"{fw}: {k} not logged"
        assert 0 <= m["eval/pct_all"] <= m["eval/pct_any"] <= 100
        assert m["eval/pct_any"] > 0 and m["exec/pct_success"] > 0, f"{fw} planned nothing"
    for fw in ("eps-lsr", "ace-lsr"):  # the toy task's plans succeed, with 2+ actions on average
        m = c.get_run(outs[fw]["mlflow_run_id"]).data.metrics
        assert m["eval/pct_any"] >= 80 and m["eval/mean_plan_actions"] >= 2, (fw, m["eval/pct_any"])
    # each framework logs its components' scores, and only those
    expect = {
        "ab-lsr": {"augment/n_pairs", "augment/pct_pairs"},  # A_b's random pairs: never none
        "a-lsr": {"augment/n_pairs", "sm/precision", "sm/recall"},
        "c-lsr": {"connect/n_edges", "sm/precision"},
        "eb-lsr": {"explore/pct_valid"},
        "e-lsr": {"explore/pct_valid", "sm/precision"},
        "ace-lsr": {"augment/n_pairs", "connect/n_edges", "explore/pct_valid", "sm/recall"},
    }
    for fw, keys in expect.items():
        m = c.get_run(outs[fw]["mlflow_run_id"]).data.metrics
        assert keys <= set(m), f"{fw} lacks {keys - set(m)}"
        for count, share in (("augment/n_pairs", "augment/pct_pairs"), ("connect/n_edges", "connect/pct_edges")):
            if count in m:  # a share of no pairs or no shortcuts is undefined: logged only with some
                assert (share in m) == (m[count] > 0), f"{fw}: {count} {m[count]}, {share} {m.get(share)}"
    eps = c.get_run(outs["eps-lsr"]["mlflow_run_id"]).data.metrics
    assert not any(k.startswith(("augment/", "explore/", "connect/", "sm/")) for k in eps)
    # ... and a picture of what each component did
    pictures = {"ab-lsr": {"ace/augment_pairs.png"}, "a-lsr": {"ace/augment_pairs.png"},
                "eb-lsr": {"ace/explore_moves.png"}, "e-lsr": {"ace/explore_moves.png"},
                "ace-lsr": {"ace/augment_pairs.png", "ace/explore_moves.png"}}
    for fw, names in pictures.items():
        logged = {a.path for a in c.list_artifacts(outs[fw]["mlflow_run_id"], "ace")}
        assert names <= logged, f"{fw} lacks {names - logged}"
    for fw in ("c-lsr", "ace-lsr"):  # Connect's picture whenever it found a shortcut
        found = c.get_run(outs[fw]["mlflow_run_id"]).data.metrics["connect/n_edges"] > 0
        assert found == ("ace/connect_roadmap.png" in {a.path for a in c.list_artifacts(outs[fw]["mlflow_run_id"],
                                                                                         "ace")})
    assert not c.list_artifacts(outs["eps-lsr"]["mlflow_run_id"], "ace")
    cfg = load_config("toy")
    n_explore = c.get_run(outs["e-lsr"]["mlflow_run_id"]).data.metrics["explore/n_attempts"]
    assert n_explore == cfg.ace.explore.n_steps

    # Shared steps ran once: one dataset; one MM on T_o for all seven, continued once on the
    # A_b set and once on the A set (a-lsr and ace-lsr share it); one SM (augmentation adds no
    # action records); the unaugmented eps-LSR roadmap grid once for all.
    assert executed("generate_dataset") == 1
    assert executed("train_mm") == 1 and executed("update_mm") == 2
    assert executed("train_sm") == 1
    assert executed("augment_data") == 2  # ACE's (shared by a-lsr and ace-lsr) and A_b's
    assert executed("explore_data") == 3  # E_b, E on T_o, E after Augment (ace-lsr)
    ledger = read_ledger()
    grid_keys = [e["key"] for e in ledger if e["step"] == "evaluate_roadmaps"]
    assert len(grid_keys) == len(set(grid_keys))  # no grid computed twice
    # eps-LSR's grid + one final grid for each of the six others
    assert len(grid_keys) == 1 + 6
    # The report reads the seven runs back; the paper has no numbers for the toy task, so none are
    # put beside them (tests/ace_tasks/test_statistics.py: Table I's numbers beside box-stacking runs).
    from flows import report

    df = report.collect_runs(cfg.mlflow.experiment)
    assert sorted(df["framework"]) == sorted(FRAMEWORK_NAMES) and (df["ratio"] == 0.5).all()
    assert report.paper_table(df) is None and not report.is_goal_table(df)
    table = report.table1_markdown(report.summarise(df, 0.5), 0.5, report.paper_table(df))
    assert len(table.splitlines()) == 2 + 7 and "[" not in table
    ours = c.get_run(outs["ace-lsr"]["mlflow_run_id"]).data.metrics["eval/pct_any"]
    assert "| ace-lsr | " in table and f"{ours:.1f} (n=1)" in table

    # And a second pass over all seven computes nothing.
    before = len(read_ledger())
    again = {fw: ace_run(load_config("toy", [f"framework={fw}"])) for fw in FRAMEWORK_NAMES}
    assert len(read_ledger()) == before
    assert all(again[fw]["eval"] == outs[fw]["eval"] for fw in FRAMEWORK_NAMES)


@pytest.mark.slow
def test_a_continued_mm_update_goes_on_from_the_first_mm(prefect_api, ace_home):
    """ace.update.mm=continue (the default): the A set's MM continues the T_o MM's training for
    exactly mm_epochs epochs instead of a second full training; planned and cached like any
    step. ``retrain`` trains a second MM from scratch."""
    from collections import Counter

    from flows.ace_flow import ace_run, pipeline
    from flows.plan import planning

    over = ["framework=a-lsr", "ace.update.mm_epochs=3"]
    with planning() as plan:
        pipeline(load_config("smoke", over), run_id="(new run)")
    out = ace_run(load_config("smoke", over))
    assert Counter(p.step for p in plan.to_compute()) == Counter(e["step"] for e in read_ledger())
    assert executed("train_mm") == 1 and executed("update_mm") == 1
    c = tracking.client()
    run_id = out["mlflow_run_id"]
    assert c.get_run(run_id).data.metrics["mm/epochs"] == 3
    eps = ace_run(load_config("smoke", ["framework=eps-lsr"]))  # its MM is the T_o MM (cached)
    first = int(c.get_run(eps["mlflow_run_id"]).data.metrics["mm/epochs"])
    assert executed("train_mm") == 1
    steps = [m.step for m in c.get_metric_history(run_id, "mm/train_loss")]
    assert steps == [first, first + 1, first + 2]  # logged at the epochs the schedules reached
    assert c.get_run(run_id).data.params["ace.update.mm"] == "continue"
    # Cached on a re-run; the retrain variant is another step and trains a second full MM.
    ace_run(load_config("smoke", over))
    assert executed("update_mm") == 1
    retrained = ace_run(load_config("smoke", ["framework=a-lsr", "ace.update.mm=retrain"]))
    assert executed("train_mm") == 2 and executed("update_mm") == 1
    retrained_steps = [m.step for m in c.get_metric_history(retrained["mlflow_run_id"], "mm/train_loss")]
    assert retrained_steps[0] == 0  # a fresh training, logged from epoch 0


@pytest.mark.slow
def test_the_orchestrated_pipeline_and_direct_calls_run_the_same_steps_to_the_same_numbers(
        prefect_api, ace_home, tmp_path, monkeypatch):
    """Prefect, the result store and MLflow change how the steps run, never which or what they give."""
    from collections import Counter

    from flows.ace_flow import ace_run, pipeline
    from flows.plan import direct

    cfg = load_config("toy", ["framework=ace-lsr"])  # its plans succeed: real numbers to compare
    orchestrated = ace_run(cfg)
    ran = Counter(e["step"] for e in read_ledger() if not e["step"].startswith("log_"))

    monkeypatch.setenv("ACE_HOME", str(tmp_path / "direct"))
    with direct() as memo:
        plain = pipeline(cfg, run_id="(none)")
    assert Counter(key.split("-")[0] for key in memo) == ran
    assert {k: v for k, v in plain["eval"].items()} == orchestrated["eval"]
    assert any(v > 0 for k, v in plain["eval"].items() if k.startswith("eval/lsr_n_nodes"))
    assert plain["eval"]["eval/pct_any"] >= 80 and plain["eval"]["exec/pct_success"] > 0


def test_a_run_s_name_says_what_differs_from_its_profile():
    from flows.ace_flow import differs_from_profile, mlflow_run_name

    cfg = load_config("smoke", ["roadmap.method=epsilon", "seed=2", "vae.max_epochs=3"])
    assert differs_from_profile(cfg) == ["roadmap.method=epsilon", "vae.max_epochs=3"]  # not the seed: its cell
    assert mlflow_run_name(cfg) == "eps-lsr__T50__seed2 [roadmap.method=epsilon, vae.max_epochs=3]"
    assert mlflow_run_name(load_config("smoke")) == "eps-lsr__T50__seed0"


def test_a_worker_refuses_the_cell_of_a_client_that_runs_other_versions_or_code():
    from flows.ace_flow import RuntimeMismatch, refuse_other_runtime, runtime

    mine = runtime()
    assert set(mine) == {"python", "torch", "code"} and len(mine["code"]) == 16
    refuse_other_runtime(mine)  # the same: the cell runs
    with pytest.raises(RuntimeMismatch, match=rf"refuses the cell: torch {re.escape(mine['torch'])} here, 9\.9 on"):
        refuse_other_runtime({**mine, "torch": "9.9"})
    with pytest.raises(RuntimeMismatch, match=r"code \w+ here, 0{16} on the client; python [\d.]+ here, 3\.99 on"):
        refuse_other_runtime({**mine, "python": "3.99", "code": "0" * 16})
