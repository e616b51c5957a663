"""The type checker over the packages' signatures and bodies (configured in pyproject.toml).

What mypy checks is what ``mypy`` checks: the same command, files and configuration. Its
incremental cache is mypy's own (``.mypy_cache``, kept between runs like a developer's ``mypy``),
so a warm run takes seconds; a cold one (a fresh checkout, CI) is the suite's longest single step.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
COMMAND = [sys.executable, "-m", "mypy", "--no-error-summary"]
TIMEOUT_S = 600


def _skipped_modules() -> list[str]:
    """The modules pyproject's mypy overrides do not follow (``follow_imports = "skip"``)."""
    mypy = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["mypy"]
    skipped = []
    for override in mypy.get("overrides", []):
        if override.get("follow_imports") == "skip":
            mods = override["module"]
            skipped += [mods] if isinstance(mods, str) else mods
    return [m.removesuffix(".*") for m in skipped]


def _project_imports() -> set[tuple[str, str]]:
    """(file, module) for every absolute import in the checked packages."""
    files = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["mypy"]["files"]
    found = set()
    for top in files:
        for path in sorted((REPO / top).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    found |= {(str(path.relative_to(REPO)), a.name) for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    found.add((str(path.relative_to(REPO)), node.module))
    return found


def test_mypy_finds_no_type_errors():
    # The packages pyproject.toml has mypy skip are ones the project never imports (reached only
    # through the imports of Prefect, MLflow, torch, ...): skipping them left every inferred type in
    # the checked packages as it was. An import of one here would make its types Any unnoticed.
    skipped = _skipped_modules()
    imported = sorted((f, m) for f, m in _project_imports() if any(m == s or m.startswith(s + ".") for s in skipped))
    assert not imported, f"these imports are of modules mypy skips (pyproject.toml, [[tool.mypy.overrides]]); " \
        f"take them out of that list: {imported}"
    out = subprocess.run(COMMAND, cwd=REPO, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
