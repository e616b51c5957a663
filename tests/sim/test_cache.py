"""The simulators' disk cache (sim/cache.py)."""

import pickle

import pytest

from sim import cache


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.setenv("ACE_SIM_CACHE", str(tmp_path / "sim"))
    return tmp_path / "sim"


def test_an_entry_is_computed_once_then_read(folder):
    calls = []

    def compute():
        calls.append(1)
        return {"value": len(calls)}

    assert cache.stored("thing", "k1", compute) == {"value": 1}
    assert cache.stored("thing", "k1", compute) == {"value": 1} and len(calls) == 1
    assert cache.stored("thing", "k2", compute) == {"value": 2}  # another key: computed
    assert sorted(p.name for p in folder.iterdir()) == ["thing-k1.pkl", "thing-k2.pkl"]  # no temporary left


def test_a_broken_entry_is_computed_again_and_off_stores_nothing(folder, monkeypatch):
    folder.mkdir(parents=True)
    (folder / "thing-k.pkl").write_bytes(b"not a pickle")
    assert cache.stored("thing", "k", lambda: 7) == 7
    assert pickle.loads((folder / "thing-k.pkl").read_bytes()) == 7
    monkeypatch.setenv("ACE_SIM_CACHE", "off")
    assert cache.cache_dir() is None and cache.stored("thing", "k", lambda: 8) == 8


def test_the_default_folder_follows_xdg_and_keys_follow_code_and_arguments(monkeypatch, tmp_path):
    monkeypatch.delenv("ACE_SIM_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache.cache_dir() == tmp_path / "ace-lsr" / "sim"
    a = cache.source_key(("sim.cache",), 3, 0.95)
    assert a == cache.source_key(("sim.cache",), 3, 0.95) != cache.source_key(("sim.cache",), 4, 0.95)
    assert a != cache.source_key(("sim.cache", "sim.collection"), 3, 0.95)
