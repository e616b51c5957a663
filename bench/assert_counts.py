"""Assertions per test, before and after a change: a check that speeding up (or moving) tests
dropped no assertion.

Counts, per test function, the ``assert`` statements of its body plus those of the module-level
helpers it calls by name (``pytest.raises`` blocks count as one each), in the tests of a git
revision and of the working tree, and prints every test whose count fell, every test that
disappeared, and the totals.

    python bench/assert_counts.py 63a0073          # the working tree against that commit
"""

from __future__ import annotations

import argparse
import ast
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _is_pytest_raises(n: ast.AST) -> bool:
    return (isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr in ("raises", "warns")
            and isinstance(n.func.value, ast.Name) and n.func.value.id == "pytest")


def _checks(node: ast.AST) -> int:
    return sum(isinstance(n, ast.Assert) or _is_pytest_raises(n) for n in ast.walk(node))


def counts(source: str) -> dict[str, int]:
    """{test name: assertions in it and in the module's helpers it calls}."""
    tree = ast.parse(source)
    funcs = {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)}
    for cls in (n for n in tree.body if isinstance(n, ast.ClassDef)):
        funcs.update({f"{cls.name}.{m.name}": m for m in cls.body if isinstance(m, ast.FunctionDef)})

    def total(name: str, seen: set[str]) -> int:
        node = funcs[name]
        called = {c.func.id for c in ast.walk(node) if isinstance(c, ast.Call) and isinstance(c.func, ast.Name)}
        return _checks(node) + sum(total(h, seen | {h}) for h in called if h in funcs and h not in seen
                                   and not h.startswith("test_"))

    return {n: total(n, {n}) for n in funcs if n.split(".")[-1].startswith("test_")}


def tree_counts(files: dict[str, str]) -> dict[str, int]:
    return {f"{path}::{name}": n for path, src in files.items() for name, n in counts(src).items()}


def at_revision(rev: str) -> dict[str, str]:
    names = subprocess.run(["git", "ls-tree", "-r", "--name-only", rev, "tests"], cwd=REPO, check=True,
                           capture_output=True, text=True).stdout.split()
    return {n: subprocess.run(["git", "show", f"{rev}:{n}"], cwd=REPO, check=True, capture_output=True,
                              text=True).stdout for n in names if n.endswith(".py") and "/test_" in "/" + n}


def working_tree() -> dict[str, str]:
    return {str(p.relative_to(REPO)): p.read_text() for p in sorted((REPO / "tests").rglob("test_*.py"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("rev", help="the git revision to compare the working tree with")
    args = ap.parse_args()
    before, after = tree_counts(at_revision(args.rev)), tree_counts(working_tree())
    by_name = {k.split("::", 1)[1]: v for k, v in after.items()}  # a test moved to another file keeps its name
    fell = {k: (v, after.get(k, by_name.get(k.split("::", 1)[1]))) for k, v in before.items()}
    gone = sorted(k for k, (_, now) in fell.items() if now is None)
    lower = {k: (v, now) for k, (v, now) in fell.items() if now is not None and now < v}
    for k in gone:
        print(f"gone:  {k} ({before[k]} assertions)")
    for k, (v, now) in sorted(lower.items()):
        print(f"fewer: {k}: {v} -> {now}")
    print(f"{len(before)} tests with {sum(before.values())} assertions at {args.rev}; {len(after)} tests with "
          f"{sum(after.values())} now; {len(lower)} with fewer, {len(gone)} gone")


if __name__ == "__main__":
    main()
