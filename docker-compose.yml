# The scale-out stack: PostgreSQL, a Prefect server with process workers on a work pool,
# a one-shot job that applies the deployments, and an MLflow tracking server on PostgreSQL
# that serves the artifacts itself. Workers share one volume for the artifact store and
# the task results, so any worker's finished step is a cache hit for every other.
#
#   docker compose up -d --scale worker=2
#   docker compose run --rm worker ace run smoke_table1       # or through a deployment:
#   docker compose run --rm worker prefect deployment run 'ace-sweep-config/smoke'
#   UIs: Prefect http://localhost:4200, MLflow http://localhost:5000 (on this machine only)
#
# Secrets come from .env (copy .env.example and fill it in); ports are published on
# 127.0.0.1 only. docs/stack.md says what is exposed and how to open it deliberately.
#
# Optional S3-compatible artifact store: `docker compose --profile s3 up -d` (see mlflow-s3).

x-project-env: &project-env
  PREFECT_API_URL: http://prefect-server:4200/api
  MLFLOW_TRACKING_URI: http://mlflow:5000
  PREFECT_API_AUTH_STRING: ${PREFECT_AUTH_STRING:?set PREFECT_AUTH_STRING in .env (see .env.example)}
  ACE_HOME: /data/ace
  PREFECT_RESULTS_LOCAL_STORAGE_PATH: /data/ace/prefect-results
  ACE_LOCK_URL: postgresql://ace@postgres:5432/ace   # one key's step at a time on every worker (storage/locks.py)
  PGPASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env (see .env.example)}
  PREFECT_FLOWS_HEARTBEAT_FREQUENCY: "30"   # flow runs beat; a dead worker's run is crashed (ops/automations.py)
  PREFECT_SERVER_ANALYTICS_ENABLED: "false"
  MLFLOW_DISABLE_TELEMETRY: "true"
  DO_NOT_TRACK: "1"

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
      interval: 5s
      timeout: 5s
      retries: 30

  mlflow:
    image: ghcr.io/mlflow/mlflow:v3.18.0-full
    command: >-
      mlflow server --host 0.0.0.0 --port 5000 --workers 2
      --backend-store-uri postgresql+psycopg2://ace:${POSTGRES_PASSWORD}@postgres:5432/mlflow
      --serve-artifacts --artifacts-destination /mlartifacts
      --allowed-hosts "mlflow:5000,localhost:5000,127.0.0.1:5000"
    environment:
      MLFLOW_DISABLE_TELEMETRY: "true"
    volumes:
      - mlartifacts:/mlartifacts
    ports:
      - "127.0.0.1:5000:5000"
    depends_on:
      postgres: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:5000/health', timeout=3)"]
      interval: 5s
      timeout: 5s
      retries: 30

  deploy:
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
    command: prefect worker start --pool ace-local --type process
    environment: *project-env
    volumes:
      - ace-data:/data
    depends_on:
      prefect-server: {condition: service_healthy}
      mlflow: {condition: service_healthy}
      deploy: {condition: service_completed_successfully}
    healthcheck:
      test: ["CMD", "prefect", "work-pool", "inspect", "ace-local"]
      interval: 30s
      timeout: 20s
      retries: 5

  # --- optional: an S3-compatible artifact store (profile s3) -------------------------
  objectstore:
    profiles: ["s3"]
    image: quay.io/minio/minio:RELEASE.2025-04-22T22-12-26Z
    command: server /data --console-address ":9001"
    environment:
      MINIO_ROOT_USER: ace
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-}
    volumes:
      - objectdata:/data
    healthcheck:
      test: ["CMD", "curl", "-fs", "http://localhost:9000/minio/health/live"]
      interval: 5s
      timeout: 5s
      retries: 20

  mlflow-s3:
    profiles: ["s3"]
    image: ghcr.io/mlflow/mlflow:v3.18.0-full
    command: >-
      mlflow server --host 0.0.0.0 --port 5000 --workers 2
      --backend-store-uri postgresql+psycopg2://ace:${POSTGRES_PASSWORD}@postgres:5432/mlflow
      --serve-artifacts --artifacts-destination s3://mlflow
      --allowed-hosts "mlflow-s3:5000,mlflow:5000,localhost:5001,127.0.0.1:5001"
    environment:
      MLFLOW_S3_ENDPOINT_URL: http://objectstore:9000
      AWS_ACCESS_KEY_ID: ace
      AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:-}
      MLFLOW_DISABLE_TELEMETRY: "true"
    ports:
      - "127.0.0.1:5001:5000"
    depends_on:
      postgres: {condition: service_healthy}
      objectstore: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:5000/health', timeout=3)"]
      interval: 5s
      timeout: 5s
      retries: 30

volumes:
  pgdata:
  mlartifacts:
  ace-data:
  objectdata:
