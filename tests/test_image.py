"""What the image holds is enough for ``ace``: the files the Dockerfile copies, installed as it
installs them into a clean environment (no docker engine here), run ``ace --help`` and a tiny run."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def dockerfile_copies() -> list[str]:
    """The paths the Dockerfile's ``COPY`` lines take from the build context."""
    found = []
    for line in (REPO / "Dockerfile").read_text().splitlines():
        if m := re.match(r"^COPY (?!--)(.+) \S+$", line):
            found += m[1].split()
    return found


@pytest.mark.slow
def test_the_image_s_files_installed_in_a_clean_environment_run_ace(tmp_path):
    app = tmp_path / "app"
    app.mkdir()
    for src in dockerfile_copies():
        path = REPO / src
        if path.is_dir():
            shutil.copytree(path, app / src, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            (app / src).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, app / src)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)  # no site-packages of ours
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet"]
    for args in (["torch==2.13.0"], ["-e", str(app)]):  # as the Dockerfile installs them
        out = subprocess.run([*pip, *args], capture_output=True, text=True, timeout=900)
        assert out.returncode == 0, out.stderr[-3000:]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "MLFLOW_", "ACE_", "PYTHON"))}
    env["ACE_HOME"] = str(tmp_path / "home")
    ace = str(venv / "bin" / "ace")
    out = subprocess.run([ace, "--help"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "usage: ace" in out.stdout, out.stderr[-2000:]
    out = subprocess.run([ace, "run", "toy", "--json"], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    assert '"eval/pct_any"' in out.stdout
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import flows; print(flows.__file__)"], cwd=tmp_path,
                           env=env, capture_output=True, text=True).stdout.strip()
    assert where == str(app / "flows" / "__init__.py")  # the image's copy, not this checkout
