# Values for the Prefect worker Helm chart (prefect/prefect-worker): a kubernetes worker on the
# pool ace-k8s, which runs each sweep cell as a Job from the project image (the pool's base
# job template, k8s/base-job-template.json).
#
#   prefect work-pool create ace-k8s --type kubernetes --base-job-template k8s/base-job-template.json
#   prefect --no-prompt deploy --name cell --pool ace-k8s   # prefect.yaml's cell deployment on this pool
#   helm -n ace install ace-worker prefect/prefect-worker -f k8s/values-prefect-worker.yaml
worker:
  image:
    repository: prefecthq/prefect
    prefectTag: 3.9.4-python3.11-kubernetes
  apiConfig: server
  serverApiConfig:
    apiUrl: http://prefect-server.ace.svc.cluster.local:4200/api
  config:
    workPool: ace-k8s
    type: kubernetes
    limit: 8                             # cells running at once (each a Job of its own)
    queryInterval: 5
  extraEnvVarsSecret: ace-worker-env     # PREFECT_API_AUTH_STRING (k8s/secrets.example.yaml)
  livenessProbe:
    enabled: true
