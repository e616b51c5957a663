# Prefect deployments of the sweeps, for a work pool of process workers.
#
#   prefect work-pool create ace-local --type process
#   ACE_PROJECT_DIR=$PWD prefect --no-prompt deploy --all    # from this folder, on the worker's file layout
#   prefect worker start --pool ace-local
#   prefect deployment run 'ace-sweep-config/table1-nightly'
#
# Workers must share ACE_HOME (artifacts, task results) and MLFLOW_TRACKING_URI so every
# finished step is a cache hit for every worker. Without a work pool, `ace serve` does the
# same for one sweep from one long-lived process.
name: ace-lsr
prefect-version: 3.9.4

build: null
push: null
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $ACE_PROJECT_DIR }}"

deployments:
  - name: table1-nightly
    description: The paper's Table I (seven frameworks, T_50, 3 seeds), every night; cached steps are reused.
    entrypoint: flows/sweep.py:ace_sweep_from_config
    parameters: {config: table1}
    work_pool: {name: ace-local}
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC

  - name: ratio-sweep-weekly
    description: eps-LSR and ACE-LSR from T_30 to T_100, 3 seeds, every Sunday.
    entrypoint: flows/sweep.py:ace_sweep_from_config
    parameters: {config: ratio_sweep}
    work_pool: {name: ace-local}
    schedules:
      - cron: "0 3 * * 0"
        timezone: UTC

  - name: smoke
    description: The tiny Table I, on demand (checks a new worker end to end in a minute).
    entrypoint: flows/sweep.py:ace_sweep_from_config
    parameters: {config: smoke_table1}
    work_pool: {name: ace-local}
