"""What a step's cache key is made of: its inputs, canonicalised, and its code, followed by itself.

Inputs (:func:`canonical`): configs by value, :class:`ArtifactRef` by content hash (never
by path), numbers and strings as they are; anything else (a tensor, a model, a path) is
refused, because it does not hash stably across processes.

Code (:func:`code_hash`): the step function plus everything of the project it reaches,
found in the source, not listed by hand:

- in the step's own module, every top-level function, class or assignment whose name the
  step uses (its body and its annotations; the decorator is not part of it), and, in turn,
  what those use;
- every project module the step or those definitions import (module-level imports of a
  name they use, and imports inside their bodies), with that module's whole import closure
  inside the project (``sim``, ``ace_tasks``, ``configs``, ``flows``), package ``__init__``
  files included.

In the config modules (:data:`CONFIG_MODULES`) a class's field declarations are data, not
code: a config reaches a step as an input whose every field value (defaults included) is in
the key, so adding a config field, or changing a default or a bound, recomputes only the steps
whose inputs change. The classes' methods (validators, derived values such as a grid's
points) stay code.

Everything is hashed as a normalised syntax tree (a dump without line numbers, with docstrings
removed, the same on every Python version: :func:`dump`), so a comment, a docstring or a
reformatting changes no key, and any other edit of a reached module changes the key of exactly
the steps that reach it. The hash
is computed once per process (a running sweep keeps the keys it started with), and kept in
``$ACE_HOME/cache/code-hashes/`` by the bytes of the sources (:func:`source_digest`), so the next
process with the same code reads it.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import inspect
import json
import textwrap
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from flows.artifacts import ArtifactRef
from storage import settings
from storage.cache import JsonMemo

PROJECT = ("sim", "ace_tasks", "configs", "flows")
# Their classes' field declarations are data (see above): the modules of the configs.schema package.
CONFIG_MODULES = frozenset(
    {"configs.schema"}
    | {f"configs.schema.{m}" for m in ("base", "sim", "data", "mapping", "roadmap", "ace", "task", "run")}
)
PENDING = "0" * 63 + "p"  # the sha256 of a placeholder ArtifactRef (a result not computed yet)

_Def = ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef


# --- inputs ------------------------------------------------------------------------------


def canonical(value: Any, where: str = "argument") -> Any:
    """A JSON-able form of a step input that is equal for equal inputs in any process."""
    if isinstance(value, ArtifactRef):
        if value.sha256 == PENDING:
            return {"artifact": value.sha256, "pending": value.name}
        return {"artifact": value.sha256}
    if isinstance(value, BaseModel):
        data = {name: getattr(value, name) for name in type(value).model_fields}
        return {"model": type(value).__name__, "fields": canonical(data, where)}
    if isinstance(value, dict):
        return {str(k): canonical(v, f"{where}[{k!r}]") for k, v in sorted(value.items())}
    if isinstance(value, (list, tuple)):
        return [canonical(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(
        f"{where}: a {type(value).__name__} cannot be part of a cache key; pass configs, "
        "numbers, strings or ArtifactRefs to steps (never tensors, models or paths)"
    )


def digest(doc: Any, n: int = 40) -> str:
    """The first ``n`` hex digits of the sha256 of a JSON-able document."""
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:n]


# --- code ----------------------------------------------------------------------------------


def normalised(node: ast.AST) -> str:
    """A dump of ``node`` without positions and without docstrings, the same on every Python
    version that parses the code to the same tree (:func:`dump`)."""
    node = _strip_docstrings(ast.parse(ast.unparse(node)))  # a copy: the caller's tree stays as it is
    return dump(node)


def dump(node: object) -> str:
    """``ast.dump`` without positions and without the fields a node leaves empty (None or []).

    ``ast.dump`` itself differs between Python versions for the same source: 3.12 adds an empty
    ``type_params`` to every function and class, 3.13 stops printing empty fields. Leaving them
    out makes a code hash one value on 3.11, 3.12 and 3.13 (tests/flows/test_keys.py runs each)."""
    if isinstance(node, ast.AST):
        fields = ((name, getattr(node, name, None)) for name in node._fields)
        return f"{type(node).__name__}({', '.join(f'{k}={dump(v)}' for k, v in fields if v is not None and v != [])})"
    if isinstance(node, list):
        return f"[{', '.join(dump(x) for x in node)}]"
    return repr(node)


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for n in ast.walk(tree):
        if isinstance(n, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            body = n.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                n.body = body[1:] or [ast.Pass()]
    return tree


@functools.cache
def _parsed(module: str) -> tuple[Path, ast.Module] | None:
    if _is_project(module, PROJECT):
        source_digest(PROJECT)  # taken before the first parse: a file parsed later is as new or newer (_save_memo)
    spec = importlib.util.find_spec(module)
    if spec is None or not spec.origin or not spec.origin.endswith(".py"):
        return None
    path = Path(spec.origin)
    return path, ast.parse(path.read_text(), str(path))


def _is_project(module: str, project: tuple[str, ...]) -> bool:
    return module.split(".")[0] in project


def _resolve_from(module: str, node: ast.ImportFrom) -> str:
    """The absolute module name of a ``from ... import`` (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    spec = importlib.util.find_spec(module)
    package = module if spec and spec.submodule_search_locations else module.rpartition(".")[0]
    for _ in range(node.level - 1):
        package = package.rpartition(".")[0]
    return f"{package}.{node.module}" if node.module else package


def _is_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def _imported(module: str, node: ast.Import | ast.ImportFrom, project: tuple[str, ...]) -> dict[str, str]:
    """{bound name: the module it comes from} for one import statement."""
    if isinstance(node, ast.Import):
        return {(a.asname or a.name.partition(".")[0]): a.name for a in node.names}
    base = _resolve_from(module, node)
    out = {}
    for a in node.names:
        sub = f"{base}.{a.name}"
        # only a project name can be part of a code hash: finding another package's submodule
        # (``from torch import nn``) would import that package for nothing
        out[a.asname or a.name] = sub if _is_project(base, project) and _is_module(sub) else base
    return out


@functools.cache
def _module_imports(module: str, project: tuple[str, ...]) -> frozenset[str]:
    """The project modules one module imports anywhere in its file (and their packages)."""
    parsed = _parsed(module)
    if parsed is None:
        return frozenset()
    found: set[str] = set()
    for node in ast.walk(parsed[1]):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.update(m for m in _imported(module, node, project).values() if _is_project(m, project))
    with_packages: set[str] = set()
    for m in found | {module}:
        parts = m.split(".")
        with_packages.update(".".join(parts[:i]) for i in range(1, len(parts) + 1))
    return frozenset(m for m in with_packages if _parsed(m) is not None)


@functools.cache
def module_closure(module: str, project: tuple[str, ...] = PROJECT) -> frozenset[str]:
    """``module`` and every project module it reaches through imports."""
    seen, todo = set(), [module]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        todo.extend(_module_imports(m, project) - seen)
    return frozenset(seen)


@functools.cache
def _module_hash(module: str) -> str:
    parsed = _parsed(module)
    if not parsed:
        return ""
    tree = _without_fields(parsed[1]) if module in CONFIG_MODULES else parsed[1]
    return hashlib.sha256(normalised(tree).encode()).hexdigest()


def _without_fields(tree: ast.Module) -> ast.Module:
    """A copy of a config module without its classes' annotated field declarations."""
    tree = ast.parse(ast.unparse(tree))
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef):
            node.body = [n for n in node.body if not isinstance(n, ast.AnnAssign)] or [ast.Pass()]
    return tree


def _bindings(module: str, project: tuple[str, ...]) -> tuple[dict[str, ast.AST], dict[str, str]]:
    """Of one module's top level: ({name: the def, class or assignment that binds it},
    {name: the module it is imported from})."""
    parsed = _parsed(module)
    defs: dict[str, ast.AST] = {}
    imports: dict[str, str] = {}
    for node in parsed[1].body if parsed else []:
        if isinstance(node, _Def):
            defs[node.name] = node
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            imports.update(_imported(module, node, project))
        elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            defs.update({n.id: node for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)})
    return defs, imports


def _function_node(fn: Callable) -> ast.AST:
    """The syntax tree of ``fn``'s definition, without its decorators."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(fn)))
    node = next(n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)))
    node.decorator_list = []
    return node


@functools.cache
def _reach(fn: Callable, project: tuple[str, ...]) -> tuple[tuple[tuple[str, str], ...], frozenset[str]]:
    """(the normalised definitions of fn's module that fn reaches, the project modules it reaches)."""
    module = fn.__module__
    defs, imports = _bindings(module, project)
    local: dict[str, str] = {}
    modules: set[str] = set()
    todo: list[tuple[str, ast.AST]] = [(f"<step {fn.__qualname__}>", _function_node(fn))]
    while todo:
        name, node = todo.pop()
        if name in local:
            continue
        local[name] = normalised(node)
        for n in ast.walk(node):
            if isinstance(n, (ast.Import, ast.ImportFrom)):  # imports inside the body
                modules.update(m for m in _imported(module, n, project).values() if _is_project(m, project))
            elif isinstance(n, ast.Name):
                if n.id in defs:
                    todo.append((n.id, defs[n.id]))
                elif n.id in imports and _is_project(imports[n.id], project):
                    modules.add(imports[n.id])
    reached: set[str] = set()
    for m in modules:
        reached |= module_closure(m, project)
    return tuple(sorted(local.items())), frozenset(reached)


@functools.cache
def code_hash(fn: Callable, project: tuple[str, ...] = PROJECT) -> str:
    """The hash of ``fn`` and of all the project code it reaches (the module docstring).

    Kept on disk too (:func:`_memo`), by the bytes of every source file it can depend on, so a
    process whose code is unchanged reads it instead of parsing the project again (0.7 s for a
    pipeline's steps here, in every command and in every cell a worker runs)."""
    kept = _is_project(fn.__module__, project)  # its own file is one of those the digest covers
    memo, name = _memo(project) if kept else {}, f"{fn.__module__}:{fn.__qualname__}"
    if (known := memo.get(name)) is not None:
        return known
    local, modules = _reach(fn, project)
    doc = {"local": local, "modules": sorted((m, _module_hash(m)) for m in modules)}
    value = hashlib.sha256(json.dumps(doc).encode()).hexdigest()
    if kept:
        memo[name] = value
        _save_memo(project, memo)
    return value


@functools.cache
def source_digest(project: tuple[str, ...] = PROJECT) -> str:
    """One hash of the bytes of every source file of ``project`` and of this module: equal
    exactly when no code hash can differ (a code hash is a function of these files and of
    :data:`CONFIG_MODULES` alone)."""
    h = hashlib.sha256(Path(__file__).read_bytes() + json.dumps(sorted(CONFIG_MODULES)).encode())
    for module, path in _source_files(project):
        h.update(f"{module}\0".encode())
        h.update(hashlib.sha256(path.read_bytes()).digest())
    return h.hexdigest()[:32]


def _source_files(project: tuple[str, ...]) -> list[tuple[str, Path]]:
    """(module, file) of every source of ``project``: its packages' modules and one-file modules."""
    found = []
    for package in project:
        spec = importlib.util.find_spec(package)
        roots = list(spec.submodule_search_locations or []) if spec else []
        if spec and spec.origin and not roots:
            found.append((package, Path(spec.origin)))
        for root in map(Path, roots):
            for path in sorted(root.rglob("*.py")):
                parts = path.relative_to(root.parent).with_suffix("").parts
                found.append((".".join(parts[:-1] if parts[-1] == "__init__" else parts), path))
    return found


def _memo_file() -> JsonMemo:  # a file per version of the sources: several checkouts may share a home
    return JsonMemo(settings.ace_home() / "cache" / "code-hashes")


@functools.cache
def _memo(project: tuple[str, ...]) -> dict[str, str]:
    """This process's code hashes of its sources (read once, as the hashes are computed once),
    as far as any process computed them."""
    return _memo_file().load(source_digest(project))


def _save_memo(project: tuple[str, ...], memo: dict[str, str]) -> None:
    """Only while the sources are still those of this process's digest: a long-lived process (a
    worker) parses a module when it first needs it, so after an edit (a ``git pull``) a hash
    may come from newer files than its digest names; it is then kept in this process only."""
    if source_digest.__wrapped__(project) == source_digest(project):
        _memo_file().save(source_digest(project), memo)


def reached_modules(fn: Callable, project: tuple[str, ...] = PROJECT) -> list[str]:
    """The project modules whose code is part of ``fn``'s code hash."""
    return sorted(_reach(fn, project)[1])


@functools.lru_cache(maxsize=1)
def project_fingerprint(project: tuple[str, ...] = PROJECT) -> str:
    """One hash of all the project code steps can reach (every module of ``project``, hashed as
    :func:`code_hash` hashes it): equal on two hosts exactly when their copies compute alike."""
    found = [(module, _module_hash(module)) for module, _ in _source_files(project)]
    return hashlib.sha256(json.dumps(found).encode()).hexdigest()[:16]
