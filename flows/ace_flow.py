"""The main flow: one configured run, its steps cached, its results in one MLflow run.

The body reads like the pipeline it runs. So far: generate the data set, describe it,
log the card. Later stages (train the MM, build the roadmap, ACE) plug in as steps.
"""

from __future__ import annotations

import logging
from typing import Any

import yaml
from prefect import flow, get_run_logger

from configs.schema import ExperimentConfig
from flows import tasks, tracking

log = logging.getLogger(__name__)


def run_name(cfg: ExperimentConfig) -> str:
    return f"{cfg.name}__data{cfg.dataset.seed}"


def open_run(cfg: ExperimentConfig) -> str:
    """Get or create this config's MLflow run (in the flow's main thread)."""
    resolved = cfg.model_dump(mode="json")
    exp_id = tracking.experiment_id(cfg.mlflow.experiment)
    key = tracking.run_key("run", {k: v for k, v in resolved.items() if k != "mlflow"})
    run_id, created = tracking.get_or_create_run(
        exp_id,
        key,
        run_name(cfg),
        tags={"profile": cfg.name},
        params=tracking.flatten({k: v for k, v in resolved.items() if k != "mlflow"}),
    )
    if created:
        tracking.client().log_text(run_id, yaml.safe_dump(resolved, sort_keys=False), "config.yaml")
    return run_id


@flow(name="ace-run", flow_run_name="{config.name}", log_prints=True)
def ace_run(config: ExperimentConfig) -> dict[str, Any]:
    """Run one configured experiment and return a summary (MLflow run id, artifacts)."""
    logger = get_run_logger()
    run_id = open_run(config)
    logger.info("MLflow run %s at %s", run_id, tracking.client().tracking_uri)
    ok = False
    try:
        data = tasks.generate_dataset(config.sim, config.dataset)
        card = tasks.describe_dataset(data)
        tasks.log_dataset_card(run_id, card)
        ok = True
    finally:
        tracking.finish_run(run_id, ok)
    return {"mlflow_run_id": run_id, "dataset": data.model_dump(mode="json"), "card": card.model_dump(mode="json")}
