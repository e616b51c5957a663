"""No import cycles among the project's modules, counting every import statement in them: at module
level, inside functions (lazy imports) and under ``if TYPE_CHECKING:``. A lazy or typing-only import
still ties two modules together (neither can be read, tested or moved without the other), so a cycle
closed by one is a cycle all the same.

``from X import Y`` is an import of the module ``X.Y`` when that is a module (a file or a package),
else of ``X``; a package's ``__init__`` is the module of the package's name; imports of anything
outside the packages are ignored."""

from __future__ import annotations

import ast
import functools
from pathlib import Path
from typing import NamedTuple

import pytest

from tests.test_layers import LAYERS, REPO


class Import(NamedTuple):
    source: str  # the importing module
    target: str  # the project module it imports
    where: str  # file:line
    kind: str  # "module level", "lazy" (in a function) or "TYPE_CHECKING"
    text: str  # the statement


def module_files(root: Path, packages) -> dict[str, Path]:
    """Module name -> file, for every ``.py`` file under the packages."""
    files = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return files


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _statements(tree: ast.Module):
    """Every import statement of a module, with how it runs: (node, kind)."""
    def walk(node: ast.AST, kind: str):
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node, kind
            return
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.body:
                yield from walk(child, "TYPE_CHECKING")
            for child in node.orelse:
                yield from walk(child, kind)
            return
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and kind == "module level":
            kind = "lazy"
        for child in ast.iter_child_nodes(node):
            yield from walk(child, kind)

    yield from walk(tree, "module level")


def imports_of(module: str, path: Path, files: dict[str, Path], root: Path) -> list[Import]:
    """The project modules that ``module`` (in ``path``) imports, one entry per statement and target."""
    lines = path.read_text().splitlines()
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]

    def known(name: str) -> str | None:  # the module itself, else its nearest enclosing project module
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    found = []
    for node, kind in _statements(ast.parse("\n".join(lines), str(path))):
        if isinstance(node, ast.Import):
            targets = [known(a.name) for a in node.names]
        else:
            base = node.module or ""
            if node.level:  # relative: from the module's package, one level up per extra dot
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else known(base) for a in node.names]
        where = f"{path.relative_to(root)}:{node.lineno}"
        text = " ".join(line.strip() for line in lines[node.lineno - 1: node.end_lineno])
        found += [Import(module, t, where, kind, text) for t in dict.fromkeys(targets) if t is not None]
    return found


def import_graph(root: Path, packages) -> dict[str, list[Import]]:
    files = module_files(root, packages)
    return {m: imports_of(m, p, files, root) for m, p in files.items()}


def cycles(graph: dict[str, list[Import]]) -> list[list[Import]]:
    """The import statements forming each strongly connected component of more than one module,
    and each self-import: one list per component."""
    edges = {m: {i.target for i in imports} for m, imports in graph.items()}

    @functools.cache
    def reachable(start: str) -> frozenset[str]:
        seen: set[str] = set()
        todo = list(edges.get(start, ()))
        while todo:
            m = todo.pop()
            if m not in seen:
                seen.add(m)
                todo.extend(edges.get(m, ()))
        return frozenset(seen)

    components = {frozenset({m} | {n for n in reachable(m) if m in reachable(n)}) for m in graph if m in reachable(m)}
    return sorted(([i for m in sorted(c) for i in graph[m] if i.target in c] for c in components),
                  key=lambda c: c[0].source)


def describe(found: list[list[Import]]) -> str:
    out = []
    for component in found:
        modules = sorted({i.source for i in component})
        out.append(f"import cycle among {', '.join(modules)}:" if len(modules) > 1 else
                   f"{modules[0]} imports itself:")
        out += [f"  {i.where}  {i.text}   [{i.kind}, -> {i.target}]" for i in component]
    return "\n".join(out)


@functools.cache
def project_cycles() -> list[list[Import]]:
    return cycles(import_graph(REPO, LAYERS))


@pytest.mark.parametrize("package", LAYERS)
def test_no_import_cycles(package):
    """Every cycle through a module of ``package``, with the statements that close it."""
    mine = [c for c in project_cycles() if any(i.source.split(".")[0] == package for i in c)]
    assert not mine, "\n" + describe(mine)


def test_the_cycle_finder_sees_lazy_type_checking_and_self_imports(tmp_path):
    files = {
        "pkg/__init__.py": "",
        "pkg/a.py": "import os\nfrom pkg import b\n",
        "pkg/b.py": "def f():\n    from . import a\n    return a\n",  # lazy and relative
        "pkg/c.py": "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from pkg.d import Thing\n",
        "pkg/d.py": "import pkg.c\n\n\nclass Thing:\n    pass\n",
        "pkg/s.py": "import numpy\nfrom pkg.s import x  # itself\nx = 1\n",
        "pkg/sub/__init__.py": "from ..a import b\n",  # -> pkg.a: no cycle
        "clean/__init__.py": "from clean.core import run\n",
        "clean/core.py": "import numpy\n\nfrom clean import util\n\n\ndef run():\n    from clean.util import helper\n",
        "clean/util.py": "import os\nfrom typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import numpy\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)

    assert cycles(import_graph(tmp_path, ["clean"])) == []
    found = cycles(import_graph(tmp_path, ["pkg", "clean"]))
    assert [sorted({i.source for i in c}) for c in found] == [["pkg.a", "pkg.b"], ["pkg.c", "pkg.d"], ["pkg.s"]]
    assert [(i.where, i.kind, i.target) for c in found for i in c] == [
        ("pkg/a.py:2", "module level", "pkg.b"), ("pkg/b.py:2", "lazy", "pkg.a"),
        ("pkg/c.py:4", "TYPE_CHECKING", "pkg.d"), ("pkg/d.py:1", "module level", "pkg.c"),
        ("pkg/s.py:2", "module level", "pkg.s")]
    message = describe(found)
    assert "import cycle among pkg.a, pkg.b:" in message and "pkg.s imports itself:" in message
    assert "pkg/b.py:2  from . import a   [lazy, -> pkg.a]" in message
    assert [i.target for i in import_graph(tmp_path, ["pkg"])["pkg.sub"]] == ["pkg.a"]
