"""No code outside sim/ asks which task it has: the Task protocol answers (sim/task.py).

Checked on the AST of every module of configs, ace_tasks, flows and ops: no comparison, ``match``
case or dict key with a task's name; no comparison of anything's ``task.name``; no ``isinstance``
with a task class; and nothing imported from sim but the protocol's own module ``sim.task``."""

import ast
from pathlib import Path

import pytest

from sim.task import TASKS

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("configs", "ace_tasks", "storage", "flows", "ops")
TASK_CLASSES = {"BoxStackingTask", "FoldingTask", "ToyTask", "BoxStackEnv", "FoldingEnv", "ToyEnv"}


def _is_task_name(node: ast.AST) -> bool:
    return isinstance(node, ast.Constant) and node.value in TASKS


def _is_task_name_attribute(node: ast.AST) -> bool:
    """``task.name``, ``cfg.task.name``, ``self.task.name``, ``data.task.name`` ..."""
    if not (isinstance(node, ast.Attribute) and node.attr == "name"):
        return False
    inner = node.value
    return ((isinstance(inner, ast.Name) and "task" in inner.id)
            or (isinstance(inner, ast.Attribute) and "task" in inner.attr))


def task_checks(source: str) -> list[tuple[int, str]]:
    """(line, what) for every place the source asks which task it has."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Compare):
            sides = [node.left, *node.comparators]
            for side in sides:
                elements = side.elts if isinstance(side, (ast.Tuple, ast.List, ast.Set)) else [side]
                if any(_is_task_name(e) for e in elements):
                    found.append((node.lineno, "compares with a task's name"))
                if _is_task_name_attribute(side):
                    found.append((node.lineno, "compares a task's name"))
        elif isinstance(node, ast.MatchValue) and _is_task_name(node.value):
            found.append((node.lineno, "matches a task's name"))
        elif isinstance(node, ast.Dict) and any(k is not None and _is_task_name(k) for k in node.keys):
            found.append((node.lineno, "a dict keyed by task names"))
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
              and node.func.id in ("isinstance", "issubclass") and len(node.args) == 2):
            names = {n.id for n in ast.walk(node.args[1]) if isinstance(n, ast.Name)}
            names |= {n.attr for n in ast.walk(node.args[1]) if isinstance(n, ast.Attribute)}
            if names & TASK_CLASSES:
                found.append((node.lineno, "checks a task's type"))
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sim") and not node.level:
            if node.module != "sim.task":
                found.append((node.lineno, f"imports {node.module} (only sim.task is the tasks' interface)"))
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("sim") and alias.name != "sim.task":
                    found.append((node.lineno, f"imports {alias.name} (only sim.task is the tasks' interface)"))
    return found


@pytest.mark.parametrize("package", PACKAGES)
def test_no_code_outside_sim_asks_which_task_it_has(package):
    found = {f"{p.relative_to(REPO)}:{line}": what for p in sorted((REPO / package).rglob("*.py"))
             for line, what in task_checks(p.read_text())}
    assert found == {}


def test_the_check_sees_every_way_of_asking():
    planted = '''
from sim.folding.task import GOAL_FOLDS
import sim.box.state
from sim.task import get_task
if task.name == "folding": pass
if cfg.task.name != other: pass
if name in ("box_stacking", "toy"): pass
legend = {"box_stacking": "a", "folding": "b"}[name]
ok = isinstance(t, FoldingTask)
match name:
    case "toy": pass
fine = task.n_states == 3 and name == "other" and {"w": 1}
'''
    found = task_checks(planted)
    assert sorted({line for line, _ in found}) == [2, 3, 5, 6, 7, 8, 9, 11]  # not 4 (sim.task) nor 12
    assert {what for line, what in found if line == 5} == {"compares with a task's name", "compares a task's name"}
