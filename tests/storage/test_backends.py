"""The store's guarantees, the same for a folder and for S3 (moto's real S3 HTTP server)."""

import json
import os
import threading
from pathlib import Path

import pytest

from storage import LocalBackend, NotFound, S3Backend, StorageError, open_backend
from storage.cache import ReadThroughCache


@pytest.fixture(params=["local", "s3"])
def backend(request, tmp_path):
    if request.param == "local":
        return LocalBackend(tmp_path / "store")
    url = request.getfixturevalue("s3_storage")
    return open_backend(url + "/unit")


def test_objects_are_written_whole_replaced_listed_and_deleted(backend):
    with pytest.raises(NotFound):
        backend.read("a/b.json")
    assert backend.size("a/b.json") is None
    backend.write("a/b.json", b"one")
    backend.write("a/b.json", b"two!")
    backend.write("a/c/d.bin", b"\x00" * 10)
    assert backend.read("a/b.json") == b"two!" and backend.size("a/b.json") == 4
    assert backend.keys("a") == ["a/b.json", "a/c/d.bin"] and backend.keys("nothing") == []
    backend.delete("a/b.json")
    backend.delete("a/b.json")  # gone already: no error
    assert backend.keys("a") == ["a/c/d.bin"]


def test_create_commits_exactly_once_among_racing_writers(backend):
    won, barrier = [], threading.Barrier(8)

    def racer(i: int) -> None:
        barrier.wait()
        if backend.create("records/k.json", f"writer {i}".encode()):
            won.append(i)

    threads = [threading.Thread(target=racer, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(won) == 1 and backend.read("records/k.json") == f"writer {won[0]}".encode()
    assert not backend.create("records/k.json", b"late")
    assert [k for k in backend.keys("records")] == ["records/k.json"]  # no temporary files left behind


def test_concurrent_appends_to_a_log_keep_every_entry_whole(backend):
    def writer(w: int) -> None:
        for i in range(15):
            backend.append("ledger.jsonl", json.dumps({"w": w, "i": i, "pad": "x" * 200}).encode())

    threads = [threading.Thread(target=writer, args=(w,)) for w in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    entries = [json.loads(line) for line in backend.read_log("ledger.jsonl")]
    assert sorted((e["w"], e["i"]) for e in entries) == [(w, i) for w in range(4) for i in range(15)]
    assert backend.read_log("other.jsonl") == []



def test_a_remote_log_s_entries_are_fetched_once_per_host(s3_storage, s3_server, tmp_path):
    """Entries never change, so a host keeps what it read: a second read lists the log and GETs
    only the entries added since."""
    from tests.storage.test_shared_store import _gets

    writer = open_backend(s3_storage + "/logs")
    reader = open_backend(s3_storage + "/logs", log_cache=tmp_path / "log-cache")
    for i in range(5):
        writer.append("calls.jsonl", json.dumps({"i": i}).encode())
    before = _gets(s3_server["log"], "calls.jsonl.d/")
    assert [json.loads(e)["i"] for e in reader.read_log("calls.jsonl")] == list(range(5))
    first = _gets(s3_server["log"], "calls.jsonl.d/")
    writer.append("calls.jsonl", json.dumps({"i": 5}).encode())
    assert [json.loads(e)["i"] for e in reader.read_log("calls.jsonl")] == list(range(6))
    # the first read: one listing and five GETs; the second: one listing and one GET; no HEAD
    assert _gets(s3_server["log"], "calls.jsonl.d/") - first == 2 and first - before == 6
    assert _gets(s3_server["log"], "calls.jsonl.d/", "HEAD") == 0


def test_reading_an_object_is_one_get_and_no_head(s3_storage, s3_server):
    """A cache record is read with one request (s3fs's default HEADs it first for its size)."""
    from tests.storage.test_shared_store import _gets

    store = open_backend(s3_storage + "/records")
    store.write("step-abc.json", b"{}")
    heads, gets = _gets(s3_server["log"], "step-abc", "HEAD"), _gets(s3_server["log"], "step-abc")
    assert store.read("step-abc.json") == b"{}"
    assert (_gets(s3_server["log"], "step-abc", "HEAD") - heads, _gets(s3_server["log"], "step-abc") - gets) == (0, 1)


def test_threads_reading_one_remote_log_at_once_each_get_every_entry(s3_storage, tmp_path):
    """Cells that finish together read the ledgers from several threads into one log cache."""
    writer = open_backend(s3_storage + "/logs")
    for i in range(20):
        writer.append("ledger.jsonl", json.dumps({"i": i}).encode())
    reader = open_backend(s3_storage + "/logs", log_cache=tmp_path / "log-cache")
    got: list[list[int]] = []
    barrier = threading.Barrier(4)

    def read() -> None:
        barrier.wait()
        got.append([json.loads(e)["i"] for e in reader.read_log("ledger.jsonl")])

    threads = [threading.Thread(target=read) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert got == [list(range(20))] * 4
    assert not [p for p in (tmp_path / "log-cache").rglob(".*")]  # no temporary file left


def test_a_store_that_ignores_conditional_puts_needs_the_shared_locks(s3_storage, ace_home, monkeypatch):
    """moto honours ``If-None-Match``; a store that does not (some S3-compatible servers overwrite)
    would let two hosts both commit one step, so ``ace run`` then wants ACE_LOCK_URL."""
    from ops import session
    from storage import settings

    records = settings.backend("records")
    assert records.honours_conditional_create() and records.keys(".ace-probe") == []  # the probe cleans up
    monkeypatch.setattr(S3Backend, "honours_conditional_create", lambda self: False)
    for var in ("ACE_LOCK_URL", "PREFECT_API_URL", "MLFLOW_TRACKING_URI"):
        monkeypatch.delenv(var, raising=False)
    with pytest.raises(session.SessionError, match="ignores conditional puts .* set ACE_LOCK_URL"):
        session.check_servers()
    monkeypatch.setenv("ACE_LOCK_URL", "postgresql://nobody@127.0.0.1:1/x")  # (its check comes next)
    with pytest.raises(session.SessionError, match="lock service"):
        session.check_servers()


def test_a_bucket_made_meanwhile_by_another_host_is_found_not_an_error(s3_storage, monkeypatch):
    backend = open_backend(s3_storage)
    assert backend.create_bucket() is False  # it exists

    def missing(self):
        raise StorageError(f"S3 storage {self.url}: no bucket {self.bucket!r}")

    with monkeypatch.context() as m:
        m.setattr(S3Backend, "check", missing)  # as if another host made it after this one looked
        backend.create_bucket()  # no error (us-east-1 answers 200 for a bucket of one's own, other regions 409)
    backend.check()

def test_upload_and_download_move_whole_files(backend, tmp_path):
    src = tmp_path / "weights.pt"
    src.write_bytes(b"w" * 5000)
    backend.upload("objects/ab/w.pt", src)
    assert not src.exists()  # the temporary file became the object
    backend.download("objects/ab/w.pt", tmp_path / "copy.pt")
    assert (tmp_path / "copy.pt").read_bytes() == b"w" * 5000
    with pytest.raises(NotFound):
        backend.download("objects/none.pt", tmp_path / "none.pt")


def test_a_storage_url_names_its_backend(tmp_path):
    assert isinstance(open_backend(str(tmp_path)), LocalBackend)
    assert open_backend(f"file://{tmp_path}").root == tmp_path
    s3 = open_backend("s3://bucket/some/prefix/")
    assert isinstance(s3, S3Backend) and (s3.bucket, s3.prefix) == ("bucket", "some/prefix")
    with pytest.raises(StorageError, match="no bucket"):
        open_backend("s3://")
    with pytest.raises(StorageError, match="only a folder or s3://"):
        open_backend("gs://bucket")


def test_an_unreachable_or_missing_bucket_is_one_clear_error(s3_server, monkeypatch):
    from tests.conftest import _free_port

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_server["endpoint"])
    with pytest.raises(StorageError, match=r"s3://no-such-bucket-here/x .*no bucket 'no-such-bucket-here'"):
        open_backend("s3://no-such-bucket-here/x").check()
    dead = f"http://127.0.0.1:{_free_port()}"
    monkeypatch.setenv("AWS_ENDPOINT_URL", dead)
    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")
    with pytest.raises(StorageError, match=f"endpoint {dead}"):
        open_backend("s3://some-bucket/x").check()



def test_ace_storage_init_makes_the_bucket_once_and_check_reaches_it(s3_server, ace_home, monkeypatch, capsys):
    """What compose's bucket job runs as the object store starts."""
    from ops.cli import main
    from tests.conftest import _free_port

    for name, value in (("AWS_ACCESS_KEY_ID", "testing"), ("AWS_SECRET_ACCESS_KEY", "testing"),
                        ("AWS_ENDPOINT_URL", s3_server["endpoint"]), ("AWS_DEFAULT_REGION", "us-east-1")):
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("ACE_STORAGE_URL", f"s3://made-by-init-{os.getpid()}/steps")
    assert main(["storage", "init"]) == 0 and "made the bucket" in capsys.readouterr().out
    assert main(["storage", "init"]) == 0 and "found the bucket" in capsys.readouterr().out
    assert main(["storage", "check"]) == 0 and "reachable" in capsys.readouterr().out
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{_free_port()}")
    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")
    monkeypatch.setenv("ACE_STORAGE_URL", f"s3://on-a-dead-endpoint-{os.getpid()}/steps")
    assert main(["storage", "init", "--wait", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: S3 storage") and "unreachable" in err[0]

def test_the_read_through_cache_downloads_once_and_evicts_the_least_recently_used(tmp_path):
    store = LocalBackend(tmp_path / "remote")
    for name in "abcd":
        store.write(f"objects/{name}", name.encode() * 400)
    cache = ReadThroughCache(tmp_path / "cache", cap_bytes=1000)
    first = cache.fetch(store, "objects/a")
    assert first.read_bytes() == b"a" * 400 and cache.downloads == 1
    assert cache.fetch(store, "objects/a") == first and cache.downloads == 1  # held: no second download
    cache.fetch(store, "objects/b")
    cache.fetch(store, "objects/a")  # a used after b: b is now the least recently used
    cache.fetch(store, "objects/c")  # 1200 bytes > 1000: evict down to 900
    held = sorted(p.name for p in (tmp_path / "cache" / "objects").iterdir())
    assert held == ["a", "c"] and cache.held_bytes() == 800
    cache.drop("objects/a")
    assert cache.held_bytes() == 400 and not (tmp_path / "cache" / "objects" / "a").exists()
    with pytest.raises(NotFound):
        cache.fetch(store, "objects/none")
    assert not [p for p in (tmp_path / "cache").rglob("*") if p.name.startswith(".")]  # no partial downloads left


def test_a_folder_store_keeps_the_layout_of_ace_home(ace_home, monkeypatch):
    from storage import settings

    monkeypatch.delenv("ACE_STORAGE_URL", raising=False)
    assert settings.backend("artifacts").root == ace_home / "artifacts"
    assert settings.backend("records").root == ace_home / "prefect-results" / "ace-index"
    assert settings.backend("logs").root == ace_home
    monkeypatch.setenv("ACE_STORAGE_URL", "s3://shared/sweeps")
    assert settings.backend("records").url == "s3://shared/sweeps/records"
    assert Path(settings.storage_cache().root).parent == ace_home / "storage-cache"


def test_a_json_memo_keeps_the_newest_names_and_reads_a_lost_one_as_empty(tmp_path):
    import os

    from storage.cache import JsonMemo

    memo = JsonMemo(tmp_path / "memo", kept=2)
    for i, name in enumerate(("a", "b", "c")):
        memo.save(name, {"i": i})
        os.utime(tmp_path / "memo" / f"{name}.json", (i, i))  # distinct ages, oldest first
    assert sorted(p.stem for p in (tmp_path / "memo").glob("*.json")) == ["b", "c"]
    memo.save("c", {"i": 3})  # rewriting a kept name removes nothing
    assert memo.load("b") == {"i": 1} and memo.load("c") == {"i": 3} and memo.load("a") == {}
    (tmp_path / "memo" / "b.json").write_text("{not json")
    assert memo.load("b") == {}
