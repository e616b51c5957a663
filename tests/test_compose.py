"""The compose file, the Dockerfile and the Kubernetes files agree with each other and with the
project (no docker engine or cluster here: parsed, not run)."""

import configparser
import json
import re
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
ONE_SHOT = {"deploy", "bucket"}
PROJECT_IMAGES = {"ace-lsr:dev", "ace-lsr:gpu"}
# the programs each image has, for its health check (none installs curl)
TOOLS = {"postgres:16.4": {"pg_isready", "CMD-SHELL"}, "chrislusf/seaweedfs:4.16": {"wget"},
         "prefecthq/prefect:3.9.4-python3.11": {"python"}, "ace-lsr:dev": {"python"}, "ace-lsr:gpu": {"python"}}


def compose() -> dict:
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


def worker_env() -> dict:
    return compose()["services"]["worker"]["environment"]


def test_services_volumes_health_checks_and_restart_policies():
    doc = compose()
    services = doc["services"]
    expected = {"postgres", "objectstore", "bucket", "prefect-server", "mlflow", "deploy", "worker", "worker-gpu"}
    assert expected <= set(services)
    for name, svc in services.items():
        image = svc["image"]
        assert ":" in image and not image.endswith(":latest"), f"{name}: image {image} is not pinned"
        if name in ONE_SHOT:
            assert svc["restart"] == "no"
            continue
        assert svc["restart"] == "unless-stopped", f"{name} is not restarted"
        test = svc["healthcheck"]["test"]
        program = test[1].split()[0] if test[0] == "CMD-SHELL" else test[1]
        assert program in TOOLS[image], f"{name}: its health check runs {program}, which {image} lacks"
    for name, svc in services.items():
        for vol in svc.get("volumes", []):
            src = vol.split(":")[0]
            assert src.startswith("./") or src in doc["volumes"], f"{name}: volume {src} is not declared"
    for worker in ("worker", "worker-gpu"):  # nothing on a volume one host holds: any host may run one
        assert "volumes" not in services[worker]
        assert services[worker]["depends_on"]["deploy"]["condition"] == "service_completed_successfully"
        assert "--limit 1" in services[worker]["command"] and "--with-healthcheck" in services[worker]["command"]
    assert services["worker"]["deploy"]["resources"]["limits"].keys() == {"cpus", "memory"}
    gpu = services["worker-gpu"]
    assert gpu["profiles"] == ["gpu"] and "cu" in gpu["build"]["args"]["TORCH_INDEX"]
    assert gpu["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]


def test_pinned_versions_match_the_installed_packages():
    import mlflow
    import prefect

    services = compose()["services"]
    assert services["prefect-server"]["image"] == f"prefecthq/prefect:{prefect.__version__}-python3.11"
    assert services["mlflow"]["image"] == "ace-lsr:dev"  # the project image: mlflow[auth], psycopg2, boto3
    pyproject = (REPO / "pyproject.toml").read_text()
    assert f'"mlflow[auth]=={mlflow.__version__}"' in pyproject and '"boto3' in pyproject
    dockerfile = (REPO / "Dockerfile").read_text()
    assert f"FROM prefecthq/prefect:{prefect.__version__}-python3.11" in dockerfile
    assert '"torch==2.13.0"' in dockerfile


def test_mlflow_asks_for_credentials_and_keeps_its_artifacts_in_the_bucket():
    services = compose()["services"]
    mlflow = services["mlflow"]
    cmd, env = mlflow["command"], mlflow["environment"]
    hosts = re.search(r'--allowed-hosts "([^"]+)"', cmd).group(1).split(",")
    assert "mlflow:5000" in hosts and "localhost:5000" in hosts
    assert "--app-name basic-auth" in cmd and "--serve-artifacts" in cmd
    bucket = worker_env()["ACE_STORAGE_URL"].removeprefix("s3://").split("/")[0]
    assert f"--artifacts-destination s3://{bucket}/" in cmd
    assert "${" not in cmd and "postgresql" not in cmd  # no secret on its command line
    assert env["MLFLOW_BACKEND_STORE_URI"].startswith("postgresql+psycopg2://")
    assert env["MLFLOW_S3_ENDPOINT_URL"] == worker_env()["AWS_ENDPOINT_URL"]
    ini_path = env["MLFLOW_AUTH_CONFIG_PATH"]
    assert ini_path.startswith("/app/")
    assert f"COPY {ini_path.removeprefix('/app/')} " in (REPO / "Dockerfile").read_text()
    ini = configparser.ConfigParser()
    ini.read(REPO / ini_path.removeprefix("/app/"))
    assert ini["mlflow"]["default_permission"] == "NO_PERMISSIONS"
    assert int(ini["mlflow"]["auth_cache_ttl_seconds"]) > 0  # no scrypt check (0.13 s of CPU) per request
    assert ini["mlflow"]["admin_username"] == worker_env()["MLFLOW_TRACKING_USERNAME"]
    auth_db = ini["mlflow"]["database_uri"].removeprefix("sqlite:///")
    assert any(auth_db.startswith(v.split(":")[1]) for v in mlflow["volumes"])  # its users survive a restart
    assert env["MLFLOW_AUTH_ADMIN_PASSWORD"].startswith("${MLFLOW_ADMIN_PASSWORD:?")


def test_the_object_store_and_its_bucket():
    services = compose()["services"]
    store = services["objectstore"]
    text = " ".join(store["command"])
    port = re.search(r"-s3\.port=(\d+)", text).group(1)
    assert worker_env()["AWS_ENDPOINT_URL"] == f"http://objectstore:{port}"
    assert "$$S3_ACCESS_KEY" in text and "$$S3_SECRET_KEY" in text  # expanded in the container, not here
    assert "minio" not in (REPO / "docker-compose.yml").read_text().lower()  # AGPL: not shipped
    bucket = services["bucket"]
    assert bucket["command"].startswith("ace storage init")
    assert bucket["environment"] == services["deploy"]["environment"]
    for svc in ("mlflow", "worker"):
        assert services[svc]["depends_on"]["bucket"]["condition"] == "service_completed_successfully"


def test_databases_exist_and_the_workers_get_the_documented_settings():
    services = compose()["services"]
    init = (REPO / "docker" / "postgres-init.sql").read_text()
    prefect_db = services["prefect-server"]["environment"]["PREFECT_SERVER_DATABASE_CONNECTION_URL"].rsplit("/", 1)[1]
    mlflow_db = services["mlflow"]["environment"]["MLFLOW_BACKEND_STORE_URI"].rsplit("/", 1)[1]
    for db in (prefect_db, mlflow_db):
        assert f"CREATE DATABASE {db};" in init
    env = worker_env()
    assert env["PREFECT_API_URL"] == "http://prefect-server:4200/api"
    assert env["MLFLOW_TRACKING_URI"] == "http://mlflow:5000"
    assert env["PREFECT_RESULTS_LOCAL_STORAGE_PATH"].startswith(env["ACE_HOME"])
    settings_src = (REPO / "storage" / "settings.py").read_text()
    for var in ("ACE_HOME", "ACE_STORAGE_URL", "ACE_LOCK_URL", "MLFLOW_TRACKING_URI"):
        assert var in settings_src
    assert services["deploy"]["environment"] == services["worker-gpu"]["environment"]
    assert {k: v for k, v in env.items() if k != "OMP_NUM_THREADS"} == services["deploy"]["environment"]
    pg = services["postgres"]["environment"]
    assert env["ACE_LOCK_URL"] == f"postgresql://{pg['POSTGRES_USER']}@postgres:5432/{pg['POSTGRES_DB']}"
    assert env["PGPASSWORD"].startswith("${POSTGRES_PASSWORD:?")  # .env's secret, required
    assert "python -m ops.automations" in services["deploy"]["command"]  # the zombie-run automation ships
    # the same settings the native stack gives its clients and workers (ops/stack.py)
    from ops.stack import client_env

    native = client_env({"prefect": {"port": 4200}, "mlflow": {"port": 5000}, "pg": {"port": 5432}})
    assert set(native) - {"ACE_STORAGE_URL", "AWS_ENDPOINT_URL"} <= set(env)
    assert "ACE_DISPATCH" not in env and "ACE_DISPATCH" not in native  # dispatch is a sweep option now
    assert env["PREFECT_API_URL"].split(":")[-1] == native["PREFECT_API_URL"].split(":")[-1]  # port/api


def test_published_ports_are_local_secrets_come_from_env_and_the_image_is_unprivileged():
    text = (REPO / "docker-compose.yml").read_text()
    for name, svc in compose()["services"].items():
        for port in svc.get("ports", []):
            assert str(port).startswith("127.0.0.1:"), f"{name} publishes {port} on every interface"
    assert "ace:ace@" not in text and "ace-secret" not in text and "PASSWORD: ace\n" not in text
    used = set(re.findall(r"\$\{([A-Z0-9_]+)", text))
    example = (REPO / ".env.example").read_text()
    listed = set(re.findall(r"^([A-Z0-9_]+)=", example, re.M))
    assert used and used <= listed, f"not in .env.example: {used - listed}"
    # a secret has no default: compose stops with the message naming it when .env lacks it
    for var in used:
        if re.search(r"PASSWORD|SECRET|KEY|AUTH", var):
            assert re.search(rf"\$\{{{var}:\?", text) and not re.search(rf"\$\{{{var}:-", text), var
    assert ".env" in (REPO / ".gitignore").read_text().split()
    env = compose()["services"]["prefect-server"]["environment"]
    assert "PREFECT_SERVER_API_AUTH_STRING" in env and "PREFECT_SERVER_CORS_ALLOWED_ORIGINS" in env
    assert "*" not in env["PREFECT_SERVER_CORS_ALLOWED_ORIGINS"]
    dockerfile = (REPO / "Dockerfile").read_text()
    assert re.search(r"^USER ace$", dockerfile, re.M)
    assert re.search(r"^ENV ACE_HOME=(\S+)", dockerfile, re.M).group(1) == worker_env()["ACE_HOME"]


def test_the_image_copies_every_package_the_project_installs():
    """Each package pyproject.toml installs (``ace`` needs them all: ops holds the command) is
    copied into the image; none missing, as ``ops`` once was."""
    import tomllib

    include = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    packages = {p.removesuffix("*") for p in include}
    from tests.test_image import dockerfile_copies

    copied = set(dockerfile_copies())
    assert packages <= copied, f"the Dockerfile does not copy {sorted(packages - copied)}"
    assert {"pyproject.toml", "README.md", "prefect.yaml"} <= copied  # the install and the deployments
    assert all((REPO / p / "__init__.py").exists() for p in packages)


# --- Kubernetes: a work pool's base job template and values for the Prefect Helm charts --------


def k8s(name: str):
    path = REPO / "k8s" / name
    return json.loads(path.read_text()) if name.endswith(".json") else list(yaml.safe_load_all(path.read_text()))


def test_the_kubernetes_job_template_fills_every_placeholder_and_matches_compose():
    template = k8s("base-job-template.json")
    props = template["variables"]["properties"]
    used = set(re.findall(r"\{\{\s*(\w+)\s*\}\}", json.dumps(template["job_configuration"])))
    assert used <= set(props), f"placeholders without a variable: {used - set(props)}"
    assert props["backoff_limit"]["default"] == 0  # the sweep resubmits a crashed cell, not Kubernetes
    job = template["job_configuration"]["job_manifest"]
    assert job["kind"] == "Job" and job["spec"]["parallelism"] == job["spec"]["completions"] == 1
    assert set(job["spec"]["template"]["spec"]) <= {"restartPolicy", "serviceAccountName", "securityContext",
                                                    "terminationGracePeriodSeconds", "containers", "volumes"}
    env = props["env"]["default"]
    compose_env = worker_env()
    # the same settings as a compose worker, the services by the same names and ports
    for key in ("MLFLOW_TRACKING_URI", "MLFLOW_TRACKING_USERNAME", "ACE_STORAGE_URL", "AWS_ENDPOINT_URL",
                "ACE_LOCK_URL", "ACE_HOME", "PREFECT_FLOWS_HEARTBEAT_FREQUENCY"):
        assert env[key] == compose_env[key], key
    # every secret a compose worker gets from .env, a cell's Job gets from the Secret it names
    container = template["job_configuration"]["job_manifest"]["spec"]["template"]["spec"]["containers"][0]
    secret_name = container["envFrom"][0]["secretRef"]["name"]
    secrets = {d["metadata"]["name"]: d["stringData"] for d in k8s("secrets.example.yaml")}
    secret_vars = {k for k, v in compose_env.items()
                   if str(v).startswith("${") and re.search(r"PASS|SECRET|KEY|AUTH", k)}
    assert secret_vars <= set(secrets[secret_name]), secret_vars - set(secrets[secret_name])
    assert not set(env) & set(secrets[secret_name])  # a secret never in the template's plain values
    assert props["image"]["default"] == compose()["services"]["worker"]["image"]
    assert container["volumeMounts"][0]["mountPath"] == env["ACE_HOME"]


def test_the_helm_values_name_the_pool_the_secrets_and_the_pinned_prefect():
    import prefect

    (server,), (worker,) = k8s("values-prefect-server.yaml"), k8s("values-prefect-worker.yaml")
    secrets = {d["metadata"]["name"]: d["stringData"] for d in k8s("secrets.example.yaml")}
    assert server["global"]["prefect"]["image"]["prefectTag"] == f"{prefect.__version__}-python3.11"
    assert worker["worker"]["image"]["prefectTag"] == f"{prefect.__version__}-python3.11-kubernetes"
    auth = server["server"]["basicAuth"]
    assert auth["enabled"] and "auth-string" in secrets[auth["existingSecret"]]
    assert "connection-string" in secrets[server["secret"]["name"]] and server["postgresql"]["enabled"] is False
    assert "PREFECT_API_AUTH_STRING" in secrets[worker["worker"]["extraEnvVarsSecret"]]
    pool = worker["worker"]["config"]["workPool"]
    text = (REPO / "k8s" / "values-prefect-worker.yaml").read_text()
    assert f"prefect work-pool create {pool} --type kubernetes --base-job-template k8s/base-job-template.json" in text
    assert f"--name cell --pool {pool}" in text
    assert worker["worker"]["config"]["type"] == "kubernetes"
    assert worker["worker"]["serverApiConfig"]["apiUrl"].endswith(":4200/api")
    deployments = {d["name"] for d in yaml.safe_load((REPO / "prefect.yaml").read_text())["deployments"]}
    assert "cell" in deployments
