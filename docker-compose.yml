# The scale-out stack: PostgreSQL (the Prefect and MLflow databases, and the locks every worker
# shares), an S3 object store (SeaweedFS, Apache-2.0) holding the step state and MLflow's
# artifacts, a one-shot job that creates its bucket, the Prefect server, the MLflow server
# (basic auth, artifacts proxied to the bucket), a one-shot job that applies prefect.yaml's
# deployments and the zombie-run automation, and process workers that share nothing but the
# services: a worker may run on any host that reaches them.
#
#   cp .env.example .env && $EDITOR .env       # every secret; compose refuses to start without them
#   docker compose build
#   docker compose up -d --scale worker=2
#   docker compose run --rm worker ace run smoke_table1 --dispatch deployment
#   UIs: Prefect http://localhost:4200, MLflow http://localhost:5000 (this machine only)
#   docker compose --profile gpu up -d worker-gpu  # a worker on an NVIDIA GPU (image ace-lsr:gpu)
#
# Workers on other hosts need the services published beyond 127.0.0.1 (an override file),
# the services' host name in MLflow's --allowed-hosts, and that name instead of the service
# names in their settings: docs/stack.md, "Several hosts". As shipped, ports are published on
# 127.0.0.1 only; docs/stack.md says what is exposed and how to open it deliberately.

x-project-env: &project-env
  PREFECT_API_URL: http://prefect-server:4200/api
  PREFECT_API_AUTH_STRING: ${PREFECT_AUTH_STRING:?set PREFECT_AUTH_STRING in .env (see .env.example)}
  MLFLOW_TRACKING_URI: http://mlflow:5000
  MLFLOW_TRACKING_USERNAME: ace
  MLFLOW_TRACKING_PASSWORD: ${MLFLOW_ADMIN_PASSWORD:?set MLFLOW_ADMIN_PASSWORD in .env (see .env.example)}
  # step state (artifacts, step records, ledgers, manifests, checkpoints, reports) in the bucket
  ACE_STORAGE_URL: s3://ace/steps
  AWS_ENDPOINT_URL: http://objectstore:8333
  AWS_ACCESS_KEY_ID: ${S3_ACCESS_KEY:?set S3_ACCESS_KEY in .env (see .env.example)}
  AWS_SECRET_ACCESS_KEY: ${S3_SECRET_KEY:?set S3_SECRET_KEY in .env (see .env.example)}
  AWS_DEFAULT_REGION: us-east-1
  ACE_LOCK_URL: postgresql://ace@postgres:5432/ace   # one key's step at a time on every worker (storage/locks.py)
  PGPASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env (see .env.example)}
  ACE_HOME: /home/ace/ace          # this container's own: the local copy of the bucket's artifacts
  PREFECT_RESULTS_LOCAL_STORAGE_PATH: /home/ace/ace/prefect-results
  PREFECT_FLOWS_HEARTBEAT_FREQUENCY: "30"   # flow runs beat; a dead worker's run is crashed (ops/automations.py)
  PREFECT_SERVER_ANALYTICS_ENABLED: "false"
  MLFLOW_DISABLE_TELEMETRY: "true"
  DO_NOT_TRACK: "1"

x-python-health: &python-health
  interval: 5s
  timeout: 5s
  retries: 30

services:
  postgres:
    image: postgres:16.4
    environment:
      POSTGRES_USER: ace
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env (see .env.example)}
      POSTGRES_DB: ace
    volumes:
      - pgdata:/var/lib/postgresql/data
      - ./docker/postgres-init.sql:/docker-entrypoint-initdb.d/init.sql:ro
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U ace -d ace"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  objectstore:
    # SeaweedFS honours If-None-Match (a step record's create-once put) in releases after 3.96
    # (seaweedfs#7154) for puts one after another; concurrent ones were not refused in 4.16 (seaweedfs#8800). Here one key's
    # step runs on one worker at a time anyway (ACE_LOCK_URL), and `ace run` refuses a store that
    # ignores the header when no shared locks are set.
    image: chrislusf/seaweedfs:4.16
    # The S3 identity is written from the environment at start (no secret in a file or in the
    # command line: the shell expands the variables inside the container).
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        printf '{"identities":[{"name":"ace","credentials":[{"accessKey":"%s","secretKey":"%s"}],
        "actions":["Admin","Read","Write","List","Tagging"]}]}' "$$S3_ACCESS_KEY" "$$S3_SECRET_KEY"
        > /tmp/s3.json && exec weed server -dir=/data -ip=objectstore -s3 -s3.port=8333 -s3.config=/tmp/s3.json
    environment:
      S3_ACCESS_KEY: ${S3_ACCESS_KEY:?set S3_ACCESS_KEY in .env (see .env.example)}
      S3_SECRET_KEY: ${S3_SECRET_KEY:?set S3_SECRET_KEY in .env (see .env.example)}
    volumes:
      - objectdata:/data
    healthcheck:  # busybox wget is in the image; the master's status answers once the cluster is up
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9333/cluster/status"]
      interval: 5s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  bucket:  # one shot: the bucket the step state and MLflow's artifacts live in (made if missing)
    image: ace-lsr:dev
    build: .
    command: ace storage init --wait 120
    environment: *project-env
    depends_on:
      objectstore: {condition: service_healthy}
    restart: "no"

  prefect-server:
    image: prefecthq/prefect:3.9.4-python3.11
    command: prefect server start --host 0.0.0.0 --port 4200
    environment:
      PREFECT_SERVER_DATABASE_CONNECTION_URL: postgresql+asyncpg://ace:${POSTGRES_PASSWORD}@postgres:5432/prefect
      PREFECT_SERVER_API_AUTH_STRING: ${PREFECT_AUTH_STRING:?set PREFECT_AUTH_STRING in .env (see .env.example)}
      PREFECT_SERVER_CORS_ALLOWED_ORIGINS: http://localhost:4200,http://127.0.0.1:4200
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      PREFECT_UI_API_URL: http://localhost:4200/api
    ports:
      - "127.0.0.1:4200:4200"
    depends_on:
      postgres: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:4200/api/health', timeout=3)"]
      <<: *python-health
    restart: unless-stopped

  mlflow:
    # The project image: it has MLflow with its auth app (mlflow[auth]), psycopg2 and boto3.
    image: ace-lsr:dev
    build: .
    command: >-
      mlflow server --app-name basic-auth --host 0.0.0.0 --port 5000 --workers 1
      --serve-artifacts --artifacts-destination s3://ace/mlflow-artifacts
      --allowed-hosts "mlflow:5000,localhost:5000,127.0.0.1:5000"
    environment:
      # secrets in the environment, never on the command line (a process listing shows that)
      MLFLOW_BACKEND_STORE_URI: postgresql+psycopg2://ace:${POSTGRES_PASSWORD}@postgres:5432/mlflow
      MLFLOW_AUTH_CONFIG_PATH: /app/docker/mlflow-auth.ini
      MLFLOW_AUTH_ADMIN_PASSWORD: ${MLFLOW_ADMIN_PASSWORD:?set MLFLOW_ADMIN_PASSWORD in .env (see .env.example)}
      MLFLOW_FLASK_SERVER_SECRET_KEY: ${MLFLOW_SECRET_KEY:?set MLFLOW_SECRET_KEY in .env (see .env.example)}
      MLFLOW_S3_ENDPOINT_URL: http://objectstore:8333
      AWS_ACCESS_KEY_ID: ${S3_ACCESS_KEY:?set S3_ACCESS_KEY in .env (see .env.example)}
      AWS_SECRET_ACCESS_KEY: ${S3_SECRET_KEY:?set S3_SECRET_KEY in .env (see .env.example)}
      MLFLOW_SERVER_ENABLE_JOB_EXECUTION: "false"
      MLFLOW_DISABLE_TELEMETRY: "true"
    volumes:
      - mlflowauth:/home/ace/mlflow-auth   # its users (docker/mlflow-auth.ini)
    ports:
      - "127.0.0.1:5000:5000"
    depends_on:
      postgres: {condition: service_healthy}
      bucket: {condition: service_completed_successfully}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:5000/health', timeout=3)"]
      <<: *python-health
    restart: unless-stopped

  deploy:  # one shot: the work pool, prefect.yaml's deployments, the zombie-run automation
    image: ace-lsr:dev
    build: .
    command: >-
      sh -c "prefect work-pool create ace-local --type process --overwrite
      && prefect --no-prompt deploy --all && python -m ops.automations"
    environment: *project-env
    depends_on:
      prefect-server: {condition: service_healthy}
    restart: "no"

  worker:
    image: ace-lsr:dev
    build: .
    # one flow run (one sweep cell) at a time; scale with --scale worker=N or on other hosts
    command: prefect worker start --pool ace-local --type process --limit 1 --with-healthcheck
    environment:
      <<: *project-env
      OMP_NUM_THREADS: ${WORKER_THREADS:-4}
    depends_on:
      prefect-server: {condition: service_healthy}
      mlflow: {condition: service_healthy}
      bucket: {condition: service_completed_successfully}
      deploy: {condition: service_completed_successfully}
    healthcheck:
      # the worker's own health server (--with-healthcheck): it answers while the worker polls its pool
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:8080/health', timeout=5)"]
      interval: 30s
      timeout: 20s
      retries: 5
    restart: unless-stopped
    stop_grace_period: 30s   # SIGTERM: the running step stops and the cell stays resumable
    deploy:
      resources:
        limits: {cpus: "${WORKER_CPUS:-4}", memory: "${WORKER_MEMORY:-16g}"}

  worker-gpu:  # optional (profile gpu): the CUDA image on one NVIDIA GPU
    profiles: ["gpu"]
    image: ace-lsr:gpu
    build:
      context: .
      args: {TORCH_INDEX: "https://download.pytorch.org/whl/cu128"}
    command: prefect worker start --pool ace-local --type process --limit 1 --with-healthcheck
    environment: *project-env
    depends_on:
      prefect-server: {condition: service_healthy}
      mlflow: {condition: service_healthy}
      deploy: {condition: service_completed_successfully}
    healthcheck:
      # the worker's own health server (--with-healthcheck): it answers while the worker polls its pool
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:8080/health', timeout=5)"]
      interval: 30s
      timeout: 20s
      retries: 5
    restart: unless-stopped
    stop_grace_period: 30s
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]

volumes:
  pgdata:
  objectdata:
  mlflowauth:
