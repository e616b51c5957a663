import os

from storage import settings


def test_ace_home_relocates_everything(ace_home):
    assert settings.artifacts_dir() == ace_home / "artifacts"
    assert settings.results_dir() == ace_home / "prefect-results"
    assert settings.ledger_path() == ace_home / "ledger.jsonl"
    assert settings.tracking_uri() == f"sqlite:///{ace_home / 'mlflow.db'}"
    assert settings.mlflow_artifacts_dir() == ace_home / "mlartifacts"


def test_standard_variables_take_precedence(ace_home, monkeypatch, tmp_path):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://mlflow.example:5000")
    monkeypatch.setenv("PREFECT_RESULTS_LOCAL_STORAGE_PATH", str(tmp_path / "results"))
    assert settings.tracking_uri() == "http://mlflow.example:5000"
    assert settings.results_dir() == tmp_path / "results"


def test_configure_environment_sets_defaults_without_overriding(ace_home, monkeypatch):
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.delenv("PREFECT_HOME", raising=False)
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "77")
    monkeypatch.delenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", raising=False)  # set when flows was first imported
    settings.configure_environment()
    assert os.environ["MLFLOW_HTTP_REQUEST_TIMEOUT"] == "77"  # the user's value is kept
    assert os.environ["MLFLOW_HTTP_REQUEST_MAX_RETRIES"] == "3"  # a dead server fails fast
    assert os.environ["PREFECT_HOME"] == str(ace_home / "prefect")
    assert not ace_home.exists()  # creates nothing: ops/session.py does, after validating
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:4200/api")
    monkeypatch.delenv("PREFECT_HOME")
    settings.configure_environment()
    assert "PREFECT_HOME" not in os.environ  # a server is configured: leave Prefect's home alone
