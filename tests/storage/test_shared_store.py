"""Step state on S3 (moto's real S3 HTTP server): artifacts through a host's read-through copy,
step records committed once for every host, ledgers, manifests and MM checkpoints as objects
(an MM interrupted in one home resumes in another). Whole runs across hosts: tests/multihost/."""

import boto3
import numpy as np
import pytest

from flows.artifacts import ArtifactError, ArtifactStore
from flows.caching import step


def _bucket_key(url: str, key: str) -> tuple[str, str]:
    bucket, _, prefix = url.removeprefix("s3://").partition("/")
    return bucket, f"{prefix}/{key}"


def _gets(log_path, key_part: str, method: str = "GET") -> int:
    """``method`` requests for objects whose key contains ``key_part``, in moto's request log."""
    return sum(1 for line in log_path.read_text().splitlines() if f'"{method} /' in line and key_part in line)


def test_artifacts_are_downloaded_once_per_host_and_a_truncated_object_is_healed(ace_home, s3_storage, s3_server,
                                                                                tmp_path, monkeypatch):
    s3 = boto3.client("s3")
    store = ArtifactStore()
    ref = store.save_npz("x.npz", {"a": np.arange(1000)})
    bucket, key = _bucket_key(s3_storage, f"artifacts/{ArtifactStore.key(ref)}")
    assert s3.head_object(Bucket=bucket, Key=key)["ContentLength"] == ref.size  # the whole object is in the bucket
    assert store.is_valid(ref) and store.cache.downloads == 0  # the writer kept its copy: nothing to download

    monkeypatch.setenv("ACE_HOME", str(tmp_path / "host-b"))  # another host: a cold local copy
    other = ArtifactStore()
    assert other.path(ref).is_relative_to(tmp_path / "host-b" / "storage-cache")
    before = _gets(s3_server["log"], ref.sha256)
    assert np.array_equal(np.load(other.open(ref))["a"], np.arange(1000))
    assert other.is_valid(ref) and other.open(ref)
    assert other.cache.downloads == 1 and _gets(s3_server["log"], ref.sha256) == before + 1  # one GET, then held

    monkeypatch.setenv("ACE_HOME", str(tmp_path / "host-c"))  # a third host, cold, after the object was cut short
    body = s3.get_object(Bucket=bucket, Key=key)["Body"].read()
    s3.put_object(Bucket=bucket, Key=key, Body=body[: len(body) // 2])
    third = ArtifactStore()
    assert not third.is_valid(ref)
    with pytest.raises(ArtifactError, match="missing or corrupt at s3://"):
        third.open(ref)
    assert not third.path(ref).exists()  # the damaged copy is not kept
    healed = third.save_npz("x.npz", {"a": np.arange(1000)})  # what the step that made it does when it reruns
    assert healed == ref and s3.head_object(Bucket=bucket, Key=key)["ContentLength"] == ref.size
    monkeypatch.setenv("ACE_HOME", str(tmp_path / "host-d"))
    assert ArtifactStore().is_valid(ref)

    # bytes changed in place (same size): a cold host finds out when it downloads them, and the
    # damaged object leaves the bucket, so the step that made it recomputes it
    s3.put_object(Bucket=bucket, Key=key, Body=bytes(b ^ 0xFF for b in body))
    monkeypatch.setenv("ACE_HOME", str(tmp_path / "host-e"))
    fifth = ArtifactStore()
    assert fifth.is_valid(ref)  # by its size alone (a HEAD): nothing downloaded yet
    with pytest.raises(ArtifactError, match="missing or corrupt"):
        fifth.open(ref)
    assert not fifth.is_valid(ref) and fifth.backend.size(ArtifactStore.key(ref)) is None
    assert fifth.save_npz("x.npz", {"a": np.arange(1000)}) == ref and fifth.open(ref)


_calls: list[int] = []


@step(version="1")
def _shared_step(n: int) -> dict:
    _calls.append(n)
    return {"n": n, "ref": ArtifactStore().save_text("t.txt", f"value {n}")}


def test_a_step_record_is_committed_once_and_the_first_commit_is_every_host_s_result(ace_home, s3_storage, tmp_path,
                                                                                    monkeypatch):
    from flows.ledger import read_ledger
    from storage import settings

    _calls.clear()
    first = _shared_step._run(3)
    base = _shared_step.base_key({"n": 3})
    record = settings.backend("records").read(f"_shared_step-{base}.json")
    assert b'"computed_by"' in record and b'"host"' in record and b'"cpu"' in record and b'"torch"' in record
    # Another host computed the same key at the same time and commits second: it gets the first result.
    late = {"n": 3, "ref": ArtifactStore().save_text("t.txt", "another host's bytes")}
    assert _shared_step._commit(base, late, 1.0) == first

    monkeypatch.setenv("ACE_HOME", str(tmp_path / "host-b"))  # a fresh home on the same bucket: a hit
    assert _shared_step._run(3) == first and _calls == [3]
    assert [e["step"] for e in read_ledger()] == ["_shared_step"]  # the shared ledger, read from the bucket
    assert not (tmp_path / "host-b" / "ledger.jsonl").exists()

    # a damaged record in the bucket is a miss, recomputed, and replaced
    settings.backend("records").write(f"_shared_step-{base}.json", record[:30])
    assert _shared_step.lookup(base)[0] is False
    assert _shared_step._run(3) == first and _calls == [3, 3]
    assert _shared_step.lookup(base)[0] is True


def test_an_mm_interrupted_on_one_host_resumes_on_another_from_the_bucket(ace_home, s3_storage, tmp_path,
                                                                         monkeypatch):
    """Host A trains 2 of 4 epochs (its checkpoint sent to the bucket after each); host B, with a
    home of its own, fetches it and finishes: the numbers of an uninterrupted training. The
    checkpoint is discarded from the bucket once the result is committed."""
    import torch

    from ace_tasks import vae_training
    from flows.checkpoints import Checkpoint
    from tests.ace_tasks.test_vae import TINY, tiny_pairs

    data = vae_training.PairTensors.from_arrays(*tiny_pairs(n=16))
    cfg = TINY.model_copy(update={"max_epochs": 4, "min_epochs": 4})
    whole = vae_training.train_vae(data, 16, cfg, seed=3)

    on_a = Checkpoint("train_mm", seed=3, cfg=cfg)
    two = cfg.model_copy(update={"max_epochs": 2, "min_epochs": 2})
    vae_training.train_vae(data, 16, two, seed=3, checkpoint=on_a.path, on_checkpoint=on_a.saved)
    monkeypatch.setenv("ACE_HOME", str(tmp_path / "host-b"))
    on_b = Checkpoint("train_mm", seed=3, cfg=cfg)
    assert on_b.path != on_a.path and on_b.path.read_bytes() == on_a.path.read_bytes()
    resumed = vae_training.train_vae(data, 16, cfg, seed=3, checkpoint=on_b.path, on_checkpoint=on_b.saved)
    assert resumed.history == whole.history
    sw, sr = whole.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(sw[k], sr[k]) for k in sw)

    on_b.discard()
    monkeypatch.setenv("ACE_HOME", str(tmp_path / "host-c"))
    assert not Checkpoint("train_mm", seed=3, cfg=cfg).path.exists()  # nothing left to resume from


def test_a_cell_s_manifest_lives_in_the_bucket(ace_home, s3_storage, tmp_path, monkeypatch):
    from flows import ledger
    from storage import settings

    ledger.manifest_update("cell-1", "train_mm", {"key": "k1", "code": "c1", "inputs": "i1"})
    monkeypatch.setenv("ACE_HOME", str(tmp_path / "host-b"))  # another host says why a step recomputes
    assert ledger.why_new("cell-1", "train_mm", "k2", "c2", "i1") == "changed code"
    assert ledger.why_new("cell-1", "train_mm", "k1", "c1", "i1").startswith("did not finish")
    assert settings.backend("state").keys("manifests") and not (tmp_path / "host-b" / "manifests").exists()
