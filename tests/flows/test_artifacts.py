import logging

import numpy as np
import pytest

from configs.schema import DatasetConfig, SimConfig
from flows.artifacts import ArtifactError, ArtifactRef, ArtifactStore, collect_refs
from flows.caching import step
from flows.keys import canonical


def test_store_is_content_addressed_and_detects_corruption(ace_home):
    store = ArtifactStore()
    a = store.save_npz("x.npz", {"a": np.arange(5)})
    b = store.save_npz("y.npz", {"a": np.arange(5)})
    assert a.sha256 == b.sha256 and store.path(a) == store.path(b)  # same bytes, one object
    assert store.path(a).is_relative_to(ace_home / "artifacts")
    assert store.is_valid(a)
    data = bytearray(store.path(a).read_bytes())
    data[-1] ^= 0xFF
    store.path(a).write_bytes(bytes(data))
    assert not store.is_valid(a)
    with pytest.raises(ArtifactError, match="missing or corrupt"):
        store.open(a)
    store.path(a).unlink()
    assert not store.is_valid(a)
    assert not list((ace_home / "artifacts" / "tmp").iterdir())  # no temp files left behind


def test_collect_refs_walks_results(ace_home):
    ref = ArtifactStore().save_text("t.txt", "hi")
    assert collect_refs({"a": [ref, 3], "b": (ref,)}) == [ref, ref]


@step(version="1", ignore=["verbose"])
def _toy(cfg: SimConfig, data: ArtifactRef, n: int, verbose: bool = False) -> int:
    return n


def test_cache_key_covers_inputs_by_value_and_artifacts_by_hash(ace_home, tmp_path, monkeypatch):
    store = ArtifactStore()
    ref = store.save_text("d.txt", "data")
    k1 = _toy.base_key(_toy.bind(SimConfig(), ref, 3))
    assert k1 == _toy.base_key(_toy.bind(SimConfig(), ref, 3, verbose=True))  # ignored argument
    assert k1 == _toy.base_key({"cfg": SimConfig(), "data": ref, "n": 3})  # defaults left out
    assert k1 != _toy.base_key(_toy.bind(SimConfig(image_size=32), ref, 3))
    assert k1 != _toy.base_key(_toy.bind(SimConfig(), ref, 4))
    other = store.save_text("d.txt", "other data")
    assert k1 != _toy.base_key(_toy.bind(SimConfig(), other, 3))
    # the same content in another store (another ACE_HOME) gives the same key
    monkeypatch.setenv("ACE_HOME", str(tmp_path / "elsewhere"))
    moved = ArtifactStore().save_text("renamed.txt", "data")
    assert k1 == _toy.base_key(_toy.bind(SimConfig(), moved, 3))


def test_cache_key_rejects_unhashable_inputs():
    with pytest.raises(TypeError, match="cannot be part of a cache key"):
        canonical({"weights": np.zeros(3)}, "step x")
    assert canonical(DatasetConfig()) == canonical(DatasetConfig())


def test_the_version_salt_is_in_the_key():
    a = step(version="1", name="a")(_toy.fn)
    a2 = step(version="2", name="a")(_toy.fn)
    args = {"cfg": SimConfig(), "data": ArtifactRef.model_construct(sha256="0" * 64, name="x", size=0), "n": 1}
    assert a.code_hash == a2.code_hash and a.base_key(args) != a2.base_key(args)


@step(version="1")
def _refs_step(text: str) -> dict:
    return {"ref": ArtifactStore().save_text("t.txt", text), "n": len(text)}


def test_one_record_per_key_a_damaged_one_recomputes_and_the_plan_checks_it(prefect_api, ace_home):
    """The step's record is its only cache: Prefect keeps none; a truncated record (a kill in
    the middle of a write, or a damaged disk) is a miss with a warning naming the file."""
    from prefect import flow

    from flows.ledger import read_ledger
    from flows.plan import planning
    from storage import settings

    @flow
    def once() -> dict:
        return _refs_step("hello")

    first = once()
    base = _refs_step.base_key({"text": "hello"})
    record = settings.results_dir() / "ace-index" / f"_refs_step-{base}.json"
    assert record.exists()
    assert not [p for p in settings.results_dir().iterdir() if p.is_file()]  # no Prefect result files
    assert once() == first and len(read_ledger()) == 1  # a hit: not executed again
    with planning() as plan:
        assert _refs_step("hello") == first
    assert [(p.step, p.status) for p in plan.steps] == [("_refs_step", "cached")]

    record.write_bytes(record.read_bytes()[:40])  # cut short
    warnings: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda r: warnings.append(r.getMessage())  # Prefect owns the root handlers' streams
    logging.getLogger("flows.caching").addHandler(handler)
    try:
        with planning() as plan:
            _refs_step("hello")
    finally:
        logging.getLogger("flows.caching").removeHandler(handler)
    assert plan.steps[0].status == "compute" and "damaged" in plan.steps[0].reason
    assert any(str(record) in w for w in warnings)
    assert once() == first and len(read_ledger()) == 2  # recomputed, same result, record whole again
    hit, value, _ = _refs_step.lookup(base)
    assert hit and value == first
    with planning() as plan:
        _refs_step("other")
    assert plan.steps[0].status == "compute" and plan.steps[0].reason == "new input"


def test_a_deferring_cell_waits_for_a_cached_step_and_defers_only_at_one_to_compute(prefect_api, ace_home):
    """A work pool's cell (storage/slots.py's ``deferring``) gives up at a step whose lock another
    holds only when the step is still to compute; another reading a cached step holds the lock a
    moment, and the cell waits for it."""
    import threading
    import time

    from prefect import flow

    from flows.ledger import key_lock
    from storage import slots

    @flow
    def call(text: str) -> dict:
        with slots.deferring():
            return _refs_step(text)

    assert call("cached")["n"] == len("cached")  # computed now: nobody held its lock

    def hold(text: str, seconds: float, held: threading.Event) -> None:
        with key_lock(f"_refs_step-{_refs_step.base_key({'text': text})}"):
            held.set()
            time.sleep(seconds)

    for text, defers in (("cached", False), ("to compute", True)):
        held = threading.Event()
        other = threading.Thread(target=hold, args=(text, 1.0, held))
        other.start()
        assert held.wait(10)
        if defers:
            with pytest.raises(slots.StepBusy, match="_refs_step-"):
                call(text)
        else:
            assert call(text)["n"] == len(text)  # waited for the reader, then read the cache
        other.join(10)


_direct_calls: list[int] = []


@step(version="1")
def _counted(n: int) -> int:
    _direct_calls.append(n)
    return n * 2


@step(version="1")
def _logs(run_id: str, value: int) -> int:
    raise AssertionError("a step that only logs to MLflow must not run in direct mode")


def test_direct_mode_calls_steps_once_per_input_and_skips_logging(ace_home):
    from flows.plan import direct
    from storage import settings

    _direct_calls.clear()
    with direct() as memo:
        assert _counted(3) == 6 and _counted(3) == 6 and _counted(n=4) == 8
        assert _logs("some-run", 1) is None
    assert _direct_calls == [3, 4]  # the second call with the same input came from the memo
    assert len(memo) == 2
    assert not settings.ledger_path().exists() and not settings.calls_ledger_path().exists()
    assert not (settings.results_dir() / "ace-index").exists()  # nothing cached on disk


@step(version="1")
def _measured(text: str) -> int:
    return len(text)


def test_a_computed_step_hands_its_freed_memory_back_and_a_cached_one_has_none(prefect_api, ace_home, monkeypatch):
    from prefect import flow

    from flows import caching

    trims: list[int] = []
    monkeypatch.setattr(caching, "return_freed_memory", lambda: trims.append(1))

    @flow
    def once(text: str) -> int:
        return _measured(text)

    assert once("abc") == 3 and len(trims) == 1  # computed: trimmed after it
    assert once("abc") == 3 and len(trims) == 1  # a hit computes nothing, frees nothing
    monkeypatch.setenv("ACE_FAIL_STEP", "_measured")
    with pytest.raises(caching.InjectedFailure):
        once("abcd")
    assert len(trims) == 2  # a failed step's memory too


def test_return_freed_memory_gives_a_thread_arena_s_free_pages_back_to_the_system():
    """The mechanism the step relies on (glibc): blocks freed in a thread's arena stay resident
    while a block above them is in use, until ``malloc_trim``. In a process of its own."""
    import subprocess
    import sys

    from flows.caching import _LIBC

    if _LIBC is None:
        pytest.skip("not glibc: return_freed_memory does nothing here")
    code = """
import ctypes, threading
from flows.caching import return_freed_memory
libc = ctypes.CDLL("libc.so.6"); libc.malloc.restype = ctypes.c_void_p; libc.free.argtypes = [ctypes.c_void_p]
def rss(): return int(open("/proc/self/statm").read().split()[1]) * 4096 / 2**20
def work():
    blocks = [libc.malloc(64 * 1024) for _ in range(3000)]  # 188 MiB below the mmap threshold
    for b in blocks: ctypes.memset(b, 1, 64 * 1024)
    for b in blocks[:-1]: libc.free(b)  # the last one stays: the arena cannot shrink from its top
    global kept; kept = blocks[-1]
t = threading.Thread(target=work); t.start(); t.join()
before = rss(); return_freed_memory(); print(before, rss())
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    before, after = map(float, out.stdout.split())
    assert before - after > 150, (before, after)  # of the 188 MiB freed, nearly all back
