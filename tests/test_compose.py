"""The compose file and the Dockerfile agree with the project (no docker engine here: parsed, not run)."""

import re
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]


def compose() -> dict:
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


def test_services_volumes_and_health_checks():
    doc = compose()
    services = doc["services"]
    assert {"postgres", "prefect-server", "mlflow", "deploy", "worker"} <= set(services)
    for name, svc in services.items():
        if name != "deploy":  # a one-shot job
            assert "healthcheck" in svc, f"{name} has no health check"
        image = svc["image"]
        assert ":" in image and not image.endswith(":latest"), f"{name}: image {image} is not pinned"
    for name, svc in services.items():
        for vol in svc.get("volumes", []):
            src = vol.split(":")[0]
            assert src.startswith("./") or src in doc["volumes"], f"{name}: volume {src} is not declared"
    assert services["worker"]["depends_on"]["deploy"]["condition"] == "service_completed_successfully"


def test_pinned_versions_match_the_installed_packages():
    import mlflow
    import prefect

    services = compose()["services"]
    assert services["prefect-server"]["image"] == f"prefecthq/prefect:{prefect.__version__}-python3.11"
    assert services["mlflow"]["image"] == f"ghcr.io/mlflow/mlflow:v{mlflow.__version__}-full"
    dockerfile = (REPO / "Dockerfile").read_text()
    assert f"FROM prefecthq/prefect:{prefect.__version__}-python3.11" in dockerfile
    assert '"torch==2.13.0"' in dockerfile


def test_mlflow_server_allows_its_service_name_and_serves_artifacts():
    cmd = compose()["services"]["mlflow"]["command"]
    hosts = re.search(r'--allowed-hosts "([^"]+)"', cmd).group(1).split(",")
    assert "mlflow:5000" in hosts and "localhost:5000" in hosts
    assert "--serve-artifacts" in cmd and "--artifacts-destination /mlartifacts" in cmd
    assert "postgresql+psycopg2://" in cmd


def test_databases_exist_and_the_workers_get_the_documented_settings():
    services = compose()["services"]
    init = (REPO / "docker" / "postgres-init.sql").read_text()
    prefect_db = services["prefect-server"]["environment"]["PREFECT_SERVER_DATABASE_CONNECTION_URL"].rsplit("/", 1)[1]
    mlflow_db = re.search(r"postgresql\+psycopg2://\S+/(\w+)", services["mlflow"]["command"]).group(1)
    for db in (prefect_db, mlflow_db):
        assert f"CREATE DATABASE {db};" in init
    env = services["worker"]["environment"]
    # the variables flows/settings.py reads, pointing at the services of this file
    assert env["PREFECT_API_URL"] == "http://prefect-server:4200/api"
    assert env["MLFLOW_TRACKING_URI"] == "http://mlflow:5000"
    assert env["PREFECT_RESULTS_LOCAL_STORAGE_PATH"].startswith(env["ACE_HOME"])
    mounts = [v.split(":")[1] for v in services["worker"]["volumes"]]
    assert any(env["ACE_HOME"].startswith(m) for m in mounts)  # the shared store is on a volume
    settings_src = (REPO / "flows" / "settings.py").read_text()
    for var in ("ACE_HOME", "MLFLOW_TRACKING_URI", "PREFECT_API_URL", "PREFECT_RESULTS_LOCAL_STORAGE_PATH"):
        assert var in settings_src
    assert services["deploy"]["environment"] == env
    pg = services["postgres"]["environment"]
    assert env["ACE_LOCK_URL"] == f"postgresql://{pg['POSTGRES_USER']}@postgres:5432/{pg['POSTGRES_DB']}"
    assert env["PGPASSWORD"].startswith("${POSTGRES_PASSWORD:?")  # .env's secret, required
    assert "python -m ops.automations" in services["deploy"]["command"]  # the zombie-run automation ships
    # the same settings the native stack gives its clients and workers (ops/stack.py)
    from ops.stack import client_env

    native = client_env({"prefect": {"port": 4200}, "mlflow": {"port": 5000}, "pg": {"port": 5432}})
    assert set(native) <= set(env)
    assert "ACE_DISPATCH" not in env and "ACE_DISPATCH" not in native  # dispatch is a sweep option now
    assert env["PREFECT_API_URL"].split(":")[-1] == native["PREFECT_API_URL"].split(":")[-1]  # port/api


def test_published_ports_are_local_secrets_come_from_env_and_the_image_is_unprivileged():
    text = (REPO / "docker-compose.yml").read_text()
    for name, svc in compose()["services"].items():
        for port in svc.get("ports", []):
            assert str(port).startswith("127.0.0.1:"), f"{name} publishes {port} on every interface"
    assert "ace:ace@" not in text and "ace-secret" not in text and "PASSWORD: ace\n" not in text
    used = set(re.findall(r"\$\{([A-Z_]+)", text))
    example = (REPO / ".env.example").read_text()
    listed = set(re.findall(r"^([A-Z_]+)=", example, re.M))
    assert used and used <= listed, f"not in .env.example: {used - listed}"
    assert ".env" in (REPO / ".gitignore").read_text().split()
    env = compose()["services"]["prefect-server"]["environment"]
    assert "PREFECT_SERVER_API_AUTH_STRING" in env and "PREFECT_SERVER_CORS_ALLOWED_ORIGINS" in env
    assert "*" not in env["PREFECT_SERVER_CORS_ALLOWED_ORIGINS"]
    dockerfile = (REPO / "Dockerfile").read_text()
    assert re.search(r"^USER ace$", dockerfile, re.M)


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
