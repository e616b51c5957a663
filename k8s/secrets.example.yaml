# The secrets the Kubernetes setup reads. Replace every change-me (the same values as .env),
# then: kubectl -n ace apply -f secrets.example.yaml. Never commit the filled-in copy.
apiVersion: v1
kind: Secret
metadata: {name: ace-prefect-auth}
stringData:
  auth-string: ace:change-me                       # PREFECT_AUTH_STRING
---
apiVersion: v1
kind: Secret
metadata: {name: ace-prefect-db}
stringData:
  connection-string: postgresql+asyncpg://ace:change-me@postgres:5432/prefect
---
apiVersion: v1
kind: Secret
metadata: {name: ace-worker-env}
stringData:
  PREFECT_API_AUTH_STRING: ace:change-me
---
# What each cell's Job gets (envFrom in k8s/base-job-template.json): the services' credentials.
apiVersion: v1
kind: Secret
metadata: {name: ace-cell-env}
stringData:
  PREFECT_API_AUTH_STRING: ace:change-me
  MLFLOW_TRACKING_PASSWORD: change-me               # MLFLOW_ADMIN_PASSWORD
  AWS_ACCESS_KEY_ID: change-me                      # S3_ACCESS_KEY
  AWS_SECRET_ACCESS_KEY: change-me                  # S3_SECRET_KEY
  PGPASSWORD: change-me                             # POSTGRES_PASSWORD
