"""The folding task end to end through Prefect and MLflow (tiny profile): data, ACE, closed loop, report."""

import pytest

from configs.loader import load_config
from flows import tracking
from flows.artifacts import ArtifactRef, ArtifactStore
from flows.ledger import read_ledger

pytestmark = pytest.mark.flow


@pytest.mark.slow
def test_ace_lsr_on_the_folding_task_logs_the_folding_protocol(prefect_api, ace_home):
    from flows import report
    from flows.ace_flow import ace_run

    cfg = load_config("smoke_folding", ["framework=ace-lsr"])
    assert cfg.task.name == "folding" and cfg.roadmap.directed
    out = ace_run(cfg)
    run = tracking.client().get_run(out["mlflow_run_id"])
    assert run.data.params["task.name"] == "folding"
    m = run.data.metrics
    assert m["exec/n_trials"] == 5 * cfg.execution.fold_trials  # flat shirt -> each of the five goal folds
    for k in range(1, 6):
        assert 0 <= m[f"exec/success_fold{k}"] <= 100
    assert m["exec/pct_success"] == pytest.approx(sum(m[f"exec/success_fold{k}"] for k in range(1, 6)) / 5)
    assert m["exec/pct_success"] > 0  # the closed loop reaches a goal fold (smoke_folding.yaml)
    assert m["sm/n_records"] > 0 and "explore/n_attempts" in m and "connect/n_edges" in m
    card = ArtifactStore().load_json(ArtifactRef.model_validate(out["card"]["card"]))
    assert card["subsets"]["T100"]["n_pairs"] == cfg.dataset.n_pairs
    assert len(card["holdout"]["state_counts"]) == 146  # the folding task's states, not the box task's 288
    logged = {a.path for a in tracking.client().list_artifacts(run.info.run_id, "exec")}
    # the visual plan to each goal fold, and success by the actions allowed
    assert logged == {"exec/execution.json", "exec/fold_plans.png", "exec/success_by_budget.png"}
    steps = {e["step"] for e in read_ledger()}
    assert {"generate_dataset", "train_sm", "explore_data", "execute_plans", "log_execution"} <= steps
    df = report.collect_runs(cfg.mlflow.experiment)
    assert "Folding, F_50" in "\n".join(report.report_sections(df))
