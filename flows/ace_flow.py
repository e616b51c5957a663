"""The main flow: one configured run, its steps cached, its results in one MLflow run.

The body reads like the pipeline it runs: generate the data set and log its card, then
for ``eps-lsr``: subsample -> train the MM -> encode -> build and score the roadmap at
every w -> draw plans -> log. Every step is cached on its inputs and code, so a second
framework that shares the same data, MM config and seed reuses the trained MM.
"""

from __future__ import annotations

from typing import Any

import yaml
from prefect import flow, get_run_logger

from ace_tasks.datasets import subsample_name
from configs.schema import ExperimentConfig
from flows import tasks, tracking
from flows.artifacts import ArtifactStore


def run_name(cfg: ExperimentConfig) -> str:
    if cfg.framework == "dataset":
        return f"dataset__data{cfg.dataset.seed}"
    return f"{cfg.framework}__{subsample_name(cfg.ratio)}__seed{cfg.seed}"


def cell_tags(cfg: ExperimentConfig) -> dict[str, str]:
    tags = {"profile": cfg.name, "framework": cfg.framework}
    if cfg.framework != "dataset":
        tags.update(ratio=str(cfg.ratio), subset=subsample_name(cfg.ratio), seed=str(cfg.seed))
    return tags


def open_run(cfg: ExperimentConfig) -> str:
    """Get or create this config's MLflow run (in the flow's main thread)."""
    resolved = cfg.model_dump(mode="json")
    identity = {k: v for k, v in resolved.items() if k not in ("mlflow", "name")}
    exp_id = tracking.experiment_id(cfg.mlflow.experiment)
    run_id, created = tracking.get_or_create_run(
        exp_id,
        tracking.run_key("run", identity),
        run_name(cfg),
        tags=cell_tags(cfg),
        params=tracking.flatten(identity),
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
    summary: dict[str, Any] = {"mlflow_run_id": run_id}
    try:
        data = tasks.generate_dataset(config.sim, config.dataset)
        card = tasks.describe_dataset(data)
        tasks.log_dataset_card(run_id, card)
        summary.update(dataset=data.model_dump(mode="json"), card=card.model_dump(mode="json"))
        if config.framework == "eps-lsr":
            summary["eval"] = eps_lsr(config, data, run_id)
        ok = True
    finally:
        tracking.finish_run(run_id, ok)
    return summary


def eps_lsr(cfg: ExperimentConfig, data: tasks.DatasetRefs, run_id: str) -> dict[str, float]:
    """The eps-LSR baseline of Table I on one subsample and seed; returns the headline scores."""
    train = tasks.TrainingSet(pairs=data.pairs, subsamples=data.subsamples, subset=subsample_name(cfg.ratio))
    mm = tasks.train_mm(train, cfg.sim.image_size, cfg.vae, cfg.seed)
    latents = tasks.encode_latents(train, data.holdout, mm)
    grid = tasks.evaluate_roadmaps(train, data.holdout, latents, cfg.roadmap, cfg.eval)
    plans = tasks.draw_plans(train, data.holdout, latents, mm, grid, cfg.roadmap, cfg.eval)
    tasks.log_eps_lsr(run_id, mm, grid, plans)
    return tasks.headline_metrics(ArtifactStore().load_json(grid.results))
