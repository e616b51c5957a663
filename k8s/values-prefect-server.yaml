# Values for the Prefect server Helm chart (prefect/prefect-server), the same server as
# docker-compose.yml's prefect-server: basic auth, PostgreSQL outside the chart.
#
#   kubectl create namespace ace
#   kubectl -n ace apply -f k8s/secrets.example.yaml      # after replacing every value
#   helm repo add prefect https://prefecthq.github.io/prefect-helm
#   helm -n ace install prefect-server prefect/prefect-server -f k8s/values-prefect-server.yaml
global:
  prefect:
    image:
      repository: prefecthq/prefect
      prefectTag: 3.9.4-python3.11     # the Prefect of pyproject.toml
server:
  basicAuth:
    enabled: true
    existingSecret: ace-prefect-auth    # key auth-string: user:password (PREFECT_AUTH_STRING)
  uiConfig:
    prefectUiApiUrl: http://localhost:4200/api   # what browsers use (kubectl port-forward, or the ingress)
  env:
    - name: PREFECT_SERVER_ANALYTICS_ENABLED
      value: "false"
# The database: PostgreSQL outside the chart (the one MLflow and the locks use), by a secret
# holding its connection string.
postgresql:
  enabled: false
secret:
  create: false
  name: ace-prefect-db                  # key connection-string: postgresql+asyncpg://ace:...@postgres:5432/prefect
