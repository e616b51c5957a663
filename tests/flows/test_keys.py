"""A step's code key follows the code by itself (flows/keys.py): what it reaches, and nothing else.

On a throw-away package: the step module uses a helper of its own, which imports one module,
which imports another; a second step uses nothing. Edits anywhere in the reached modules
change the first key, not the second; a comment or docstring changes no key."""

import hashlib
import importlib
import json
import sys
import textwrap
from pathlib import Path

import pytest

from flows import keys

FILES = {
    "__init__.py": "",
    "deep.py": "SCALE = 2\n",
    "algo.py": "from tkeys.deep import SCALE\n\n\ndef double(x):\n    return SCALE * x\n",
    "other.py": "def unused():\n    return 0\n",
    "conf.py": textwrap.dedent('''\
        class Grid:
            start: float = 0.0
            step: float = 0.5

            @property
            def values(self):
                return (self.start, self.start + self.step)
    '''),
    "steps.py": textwrap.dedent('''\
        """The steps."""
        from tkeys import algo
        from tkeys.other import unused

        LIMIT = 3


        def _helper(x):
            return algo.double(x) + LIMIT


        def uses_helper(x: int) -> int:
            """A step that reaches algo (and deep) through a helper."""
            return _helper(x)


        def plain(x: int) -> int:
            return x + 1


        def lazy(x: int) -> int:
            from tkeys import other

            return other.unused() + x


        def configured(grid) -> int:
            from tkeys.conf import Grid

            return len(Grid().values)
    '''),
}
PROJECT = ("tkeys",)


@pytest.fixture
def pkg(tmp_path, monkeypatch):
    root = tmp_path / "tkeys"
    root.mkdir()
    for name, text in FILES.items():
        (root / name).write_text(text)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield root
    for name in [m for m in sys.modules if m.split(".")[0] == "tkeys"]:
        del sys.modules[name]


def _fresh_process() -> None:
    """Forget what this process computed and imported of the project (keys are computed once per process)."""
    for cache in (keys._parsed, keys._module_imports, keys.module_closure, keys._module_hash, keys._reach,
                  keys.code_hash, keys.source_digest, keys._memo):
        cache.cache_clear()
    for name in [m for m in sys.modules if m.split(".")[0] == "tkeys"]:
        del sys.modules[name]
    importlib.invalidate_caches()


def hashes(root) -> dict[str, str]:
    """The code hashes as a fresh process computes them."""
    _fresh_process()
    steps = importlib.import_module("tkeys.steps")
    return {name: keys.code_hash(getattr(steps, name), PROJECT)
            for name in ("uses_helper", "plain", "lazy", "configured")}


def edit(path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))


def test_the_key_covers_what_the_step_reaches_through_helpers_imports_and_lazy_imports(pkg):
    importlib.invalidate_caches()
    steps = importlib.import_module("tkeys.steps")
    assert keys.reached_modules(steps.uses_helper, PROJECT) == ["tkeys", "tkeys.algo", "tkeys.deep"]
    assert keys.reached_modules(steps.plain, PROJECT) == []
    assert keys.reached_modules(steps.lazy, PROJECT) == ["tkeys", "tkeys.other"]

    before = hashes(pkg)
    edit(pkg / "deep.py", "SCALE = 2", "SCALE = 3")  # two imports away
    after = hashes(pkg)
    assert after["uses_helper"] != before["uses_helper"]
    assert after["plain"] == before["plain"] and after["lazy"] == before["lazy"]

    edit(pkg / "steps.py", "LIMIT = 3", "LIMIT = 4")  # a constant of the step's module the helper uses
    again = hashes(pkg)
    assert again["uses_helper"] != after["uses_helper"] and again["plain"] == after["plain"]

    edit(pkg / "other.py", "return 0", "return 1")  # reached only through an import inside a body
    lazy = hashes(pkg)
    assert lazy["lazy"] != again["lazy"] and lazy["uses_helper"] == again["uses_helper"]


def test_comments_docstrings_and_formatting_change_no_key(pkg):
    before = hashes(pkg)
    edit(pkg / "steps.py", '"""A step that reaches algo (and deep) through a helper."""',
         '"""Reworded."""  # and a comment')
    edit(pkg / "algo.py", "def double(x):\n    return SCALE * x",
         'def double(x):\n    """Twice x."""\n    # scale it\n    return (SCALE *\n            x)')
    edit(pkg / "steps.py", "def plain(x: int) -> int:\n    return x + 1",
         "def plain(x: int) -> int:\n\n    return x + 1  # one more")
    assert hashes(pkg) == before


def test_the_project_steps_reach_the_modules_they_call():
    """The gap of hand-written lists: evaluate_roadmaps decodes with the MM (through Connect's glue)."""
    from flows import tasks

    assert "ace_tasks.vae" in keys.reached_modules(tasks.evaluate_roadmaps.fn)
    assert "ace_tasks.suggestion" in keys.reached_modules(tasks.augment_data.fn)
    data = keys.reached_modules(tasks.generate_dataset.fn)
    assert "sim.box.render" in data and "ace_tasks.vae" not in data
    assert "sim.folding" in data and "sim.folding.cloth" in data  # the dataset step renders either task


def test_the_mm_steps_reach_no_simulator():
    """An edit of a simulator (box or folding) re-renders data, but never retrains an MM by itself:
    the MM steps read data through ace_tasks.datasets, which knows no simulator."""
    from flows import tasks

    for step in (tasks.train_mm, tasks.update_mm, tasks.encode_latents):
        assert not [m for m in keys.reached_modules(step.fn) if m.split(".")[0] == "sim"], step.name


PARTS = ("sim", "ace_tasks", "storage", "configs", "flows", "ops")  # the project, as a copy of it needs it


def _start_plan(proj, env):
    """``ace plan`` of ``proj``'s sweep in a process of its own (keys are computed once per process), started
    now; :func:`_plan` waits for it. Plans create nothing, so several can read one home at once."""
    import subprocess

    out, err = (open(proj / f"plan.{name}", "w") for name in ("out", "err"))  # files: no pipe to fill meanwhile
    with out, err:
        return subprocess.Popen([sys.executable, "-m", "ops.cli", "plan", str(proj / "keys.yaml")], cwd=proj,
                                env={**env, "PYTHONPATH": str(proj)}, stdout=out, stderr=err, text=True)


def _plan(proj, started) -> list[dict]:
    started.wait(timeout=300)
    assert started.returncode == 0, (proj / "plan.err").read_text()[-3000:]
    stdout = (proj / "plan.out").read_text()
    rows = [line.split("|")[1:-1] for line in stdout.splitlines() if line.startswith("| ") and "---" not in line]
    return [dict(zip(("cell", "step", "status", "reason", "estimate"), map(str.strip, r))) for r in rows[1:]]


@pytest.mark.flow
@pytest.mark.slow
def test_a_code_edit_in_a_copy_of_the_project_recomputes_exactly_the_steps_that_reach_it(prefect_api, tmp_path):
    """One run in a copy of the project, then three plans on its home, each from a copy of that copy: as it
    is, with ace_tasks/vae.py edited, and with only a docstring, a comment and a blank line of it changed.
    The plans run at once (each reads its own copy's code; each writes only its own code-hash memo to the home)."""
    import os
    import shutil
    import subprocess
    from pathlib import Path

    from flows import execution, tasks

    repo = Path(__file__).resolve().parents[2]
    proj = tmp_path / "proj"
    for part in PARTS:
        shutil.copytree(repo / part, proj / part, ignore=shutil.ignore_patterns("__pycache__"))
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "MLFLOW_"))}
    env.update(ACE_HOME=str(tmp_path / "home"), PREFECT_API_URL=prefect_api, PYTHONPATH=str(proj))
    (proj / "keys.yaml").write_text("sweep:\n  name: keys\n  profile: smoke\n  frameworks: [eps-lsr]\n"
                                    "  ratios: [0.5]\n  seeds: [0]\n")
    run = subprocess.run([sys.executable, "-m", "ops.cli", "run", str(proj / "keys.yaml")], cwd=proj, env=env,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]

    edited, reworded = tmp_path / "edited", tmp_path / "reworded"
    for copy in (edited, reworded):
        for part in PARTS:
            shutil.copytree(proj / part, copy / part)
        shutil.copy2(proj / "keys.yaml", copy / "keys.yaml")
    original = (proj / "ace_tasks" / "vae.py").read_text()
    (edited / "ace_tasks" / "vae.py").write_text(original + "\n_EDITED = 1\n")
    # a comment, a docstring and a blank line: nothing recomputes
    vae = reworded / "ace_tasks" / "vae.py"
    vae.write_text(original.replace('"""Write the weights;', '"""Write the weights (reworded);', 1)
                   .replace("def load_vae(path: Path) -> VAE:", "def load_vae(path: Path) -> VAE:  # a comment\n", 1))
    assert vae.read_text() != original
    plans = {copy: _start_plan(copy, env) for copy in (proj, edited, reworded)}
    try:
        assert {r["status"] for r in _plan(proj, plans[proj])} == {"cached"}

        rows = _plan(edited, plans[edited])
        steps = {**vars(execution), **vars(tasks)}  # the steps' modules
        reaches = {r["step"]: "ace_tasks.vae" in keys.reached_modules(steps[r["step"]].fn) for r in rows}
        assert reaches["evaluate_roadmaps"] and reaches["train_mm"] and not reaches["generate_dataset"]
        for r in rows:
            if reaches[r["step"]]:
                assert "changed code" in r["reason"], r
            else:
                assert r["status"] == "cached" or r["reason"] == "upstream recomputes", r
        assert any(r["status"] == "cached" for r in rows)

        assert {r["status"] for r in _plan(reworded, plans[reworded])} == {"cached"}
    finally:
        for started in plans.values():
            if started.poll() is None:
                started.kill()
                started.wait()


def test_a_config_class_s_fields_are_data_and_its_methods_code(pkg, monkeypatch):
    """A field's value reaches the key as the step's input; a new field or default changes no code
    hash, while a method that derives values (a grid's points) does."""
    monkeypatch.setattr(keys, "CONFIG_MODULES", frozenset({"tkeys.conf"}))
    before = hashes(pkg)
    edit(pkg / "conf.py", "    step: float = 0.5\n", "    step: float = 0.25\n    method: str = 'v2'\n")
    assert hashes(pkg) == before
    edit(pkg / "conf.py", "return (self.start, self.start + self.step)", "return (self.start,)")
    after = hashes(pkg)
    assert after["configured"] != before["configured"]
    others = [k for k in after if k != "configured"]
    assert [after[k] for k in others] == [before[k] for k in others]


OTHER_PYTHONS = [p for p in (Path.home() / ".pyenv" / "versions").glob("3.1[1-3]*/bin/python3.1[1-3]")] \
    if (Path.home() / ".pyenv" / "versions").is_dir() else []


def test_code_hashes_are_the_same_on_every_python_version():
    """The dump keys hash (flows/keys.py's ``dump`` and ``_strip_docstrings``, run alone) gives one
    value for the project's modules under each Python 3.11-3.13 on this machine, as this process's
    ``normalised`` does; ``ast.dump`` itself does not (3.12 and 3.13 each print trees their own way)."""
    import ast
    import subprocess

    repo = Path(__file__).resolve().parents[2]
    source = (repo / "flows" / "keys.py").read_text()
    tree = ast.parse(source)
    helpers = "\n\n".join(ast.get_source_segment(source, n) for n in tree.body
                          if isinstance(n, ast.FunctionDef) and n.name in ("dump", "_strip_docstrings"))
    files = ["ace_tasks/vae.py", "flows/tasks.py", "configs/schema/run.py", "sim/box/world.py"]
    probe = ("import ast, hashlib, sys\n" + helpers + "\nfor f in sys.argv[1:]:\n"
             "    t = _strip_docstrings(ast.parse(ast.unparse(ast.parse(open(f).read()))))\n"
             "    sha = lambda text: hashlib.sha256(text.encode()).hexdigest()\n"
             "    print(sha(dump(t)), sha(ast.dump(t)))\n")
    mine = [hashlib.sha256(keys.normalised(ast.parse((repo / f).read_text())).encode()).hexdigest() for f in files]
    pythons = sorted({str(p) for p in OTHER_PYTHONS} | {sys.executable})
    results = {}
    for py in pythons:
        out = subprocess.run([py, "-c", probe, *files], cwd=repo, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr[-2000:]
        version = subprocess.run([py, "-c", "import sys; print(sys.version_info[:2])"], capture_output=True,
                                 text=True).stdout.strip()
        results[version] = [line.split() for line in out.stdout.splitlines()]
    for version, rows in results.items():
        assert [ours for ours, _ in rows] == mine, version
    if len(results) < 2:
        pytest.skip(f"one Python version here ({list(results)}): the hashes agree with this process's only")
    assert len({tuple(plain for _, plain in rows) for rows in results.values()}) > 1  # ast.dump alone differs


def test_the_project_fingerprint_follows_the_code_not_its_comments(tmp_path):
    """What a worker compares with its sweep's client (flows.ace_flow.runtime): another copy of the
    project has the same fingerprint, an edit changes it, a docstring or comment does not."""
    import shutil
    import subprocess

    repo = Path(__file__).resolve().parents[2]
    copies = {}
    for name in ("same", "edited", "reworded"):
        copies[name] = tmp_path / name
        for part in PARTS:
            shutil.copytree(repo / part, copies[name] / part, ignore=shutil.ignore_patterns("__pycache__"))
    vae = (repo / "ace_tasks" / "vae.py").read_text()
    (copies["edited"] / "ace_tasks" / "vae.py").write_text(vae + "\n_EDITED = 1\n")
    (copies["reworded"] / "ace_tasks" / "vae.py").write_text(vae.replace("def load_vae(path: Path) -> VAE:",
                                                                          "def load_vae(path: Path) -> VAE:  # hi", 1))
    probe = "from flows.keys import project_fingerprint; import flows; print(flows.__file__, project_fingerprint())"
    got = {}
    for name, copy in copies.items():
        out = subprocess.run([sys.executable, "-c", probe], cwd=copy, capture_output=True, text=True, timeout=120,
                             env={**__import__("os").environ, "PYTHONPATH": str(copy)})
        assert out.returncode == 0, out.stderr[-2000:]
        where, got[name] = out.stdout.split()
        assert where == str(copy / "flows" / "__init__.py")  # each copy imports its own code
    assert got["same"] == keys.project_fingerprint() == got["reworded"] != got["edited"]


def test_hashing_a_step_imports_no_package_outside_the_project(pkg, tmp_path):
    """Whether ``from pkg import name`` names a submodule is asked only of project packages:
    asking another package (``from torch import nn``) would import it, for a name no key uses."""
    (tmp_path / "tkeys_outside").mkdir()
    marker = tmp_path / "tkeys_outside" / "imported"
    (tmp_path / "tkeys_outside" / "__init__.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    (tmp_path / "tkeys_outside" / "sub.py").write_text("")
    edit(pkg / "algo.py", "from tkeys.deep import SCALE\n",
         "from tkeys.deep import SCALE\n\n\ndef _later():\n    from tkeys_outside import sub\n\n    return sub\n")
    hashes(pkg)  # the algo module is reached: its imports are read, the outside package's never imported
    assert not marker.exists()
    sys.modules.pop("tkeys_outside", None)


def test_code_hashes_are_kept_on_disk_by_the_bytes_of_the_sources(pkg, ace_home):
    """A process with unchanged sources reads the hashes another process computed; any edit of a
    source file (a comment too) makes them computed again, and they come out as before."""
    before = hashes(pkg)
    memo = next((ace_home / "cache" / "code-hashes").glob("*.json"))
    known = json.loads(memo.read_text())
    assert known["tkeys.steps:plain"] == before["plain"]
    memo.write_text(json.dumps({**known, "tkeys.steps:plain": "read from the memo"}))
    assert hashes(pkg)["plain"] == "read from the memo"  # a fresh process reads it, parses nothing
    edit(pkg / "other.py", "return 0", "return 0  # a comment")
    assert hashes(pkg) == before  # another digest: computed afresh, the same hashes


def test_no_hash_is_kept_for_sources_edited_after_the_process_took_their_digest(pkg, ace_home):
    """A long-lived process (a worker) parses a module when it first needs it: after an edit its
    hash may come from newer files than its digest names, so it is not written down."""
    _fresh_process()
    steps = importlib.import_module("tkeys.steps")
    keys.source_digest(PROJECT)  # the digest of the sources as this process started
    edit(pkg / "deep.py", "SCALE = 2", "SCALE = 5")  # a `git pull` while it runs
    keys.code_hash(steps.uses_helper, PROJECT)
    assert not list((ace_home / "cache" / "code-hashes").glob("*.json"))


def test_a_step_outside_the_project_is_hashed_but_never_kept(pkg, ace_home, tmp_path):
    (tmp_path / "tkeys_script.py").write_text("def step(x):\n    return x\n")
    _fresh_process()
    script = importlib.import_module("tkeys_script")
    try:
        assert len(keys.code_hash(script.step, PROJECT)) == 64
        assert not list((ace_home / "cache" / "code-hashes").glob("*.json"))  # its file is not in the digest
    finally:
        sys.modules.pop("tkeys_script", None)
