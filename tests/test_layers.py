"""The house's shape: imports run one way (configs <- sim <- ace_tasks <- flows <- ops), and no
source file grows past 400 lines."""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LAYERS = ("configs", "sim", "ace_tasks", "storage", "flows", "ops")  # each may import only those before it (and itself)


def project_imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.add(node.module.split(".")[0])
    return found & set(LAYERS)


@pytest.mark.parametrize("layer", LAYERS)
def test_imports_run_one_way(layer):
    allowed = set(LAYERS[: LAYERS.index(layer) + 1])
    wrong = {str(p.relative_to(REPO)): sorted(project_imports(p) - allowed) for p in (REPO / layer).rglob("*.py")}
    assert {k: v for k, v in wrong.items() if v} == {}


def test_no_source_file_over_400_lines():
    sizes = {str(p.relative_to(REPO)): len(p.read_text().splitlines()) for layer in LAYERS
             for p in (REPO / layer).rglob("*.py")}
    assert {k: n for k, n in sizes.items() if n > 400} == {}


def test_the_glue_is_smaller_than_the_algorithms():
    def lines(layer: str) -> int:
        return sum(len(p.read_text().splitlines()) for p in (REPO / layer).rglob("*.py"))

    assert lines("flows") < lines("ace_tasks")
