# Prefect deployments of the sweeps and of one sweep cell, for a work pool of process workers.
#
#   prefect work-pool create ace-local --type process
#   prefect --no-prompt deploy --all          # from this folder; `ace stack up` and compose's deploy job do this
#   prefect worker start --pool ace-local
#   prefect deployment run 'ace-sweep-config/table1-nightly'
#
# Entrypoints are module paths: a worker runs the code of the ace-lsr package installed where it
# runs (the image's /app, a host's checkout installed with `pip install -e .`), never a path of
# the machine that deployed. Workers share step state through ACE_STORAGE_URL (or one ACE_HOME on
# one host), locks through ACE_LOCK_URL, and MLFLOW_TRACKING_URI, so every finished step is a cache
# hit for every worker (docs/stack.md). Without a work pool, `ace serve` does the same for one
# sweep from one long-lived process.
name: ace-lsr
prefect-version: 3.9.4

build: null
push: null
pull: []

deployments:
  - name: cell
    description: One cell of a sweep (a framework, ratio and seed), submitted by a sweep run with --dispatch deployment.
    entrypoint: flows.ace_flow:ace_run
    work_pool: {name: ace-local}

  - name: table1-nightly
    description: The paper's Table I (seven frameworks, T_50, 3 seeds), every night; cached steps are reused.
    entrypoint: flows.sweep:ace_sweep_from_config
    parameters: {config: table1}
    work_pool: {name: ace-local}
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC

  - name: ratio-sweep-weekly
    description: eps-LSR and ACE-LSR from T_30 to T_100, 3 seeds, every Sunday.
    entrypoint: flows.sweep:ace_sweep_from_config
    parameters: {config: ratio_sweep}
    work_pool: {name: ace-local}
    schedules:
      - cron: "0 3 * * 0"
        timezone: UTC

  - name: smoke
    description: The tiny Table I, on demand (checks a new worker end to end in a minute).
    entrypoint: flows.sweep:ace_sweep_from_config
    parameters: {config: smoke_table1}
    work_pool: {name: ace-local}
