"""Content-addressed artifact store: large step outputs live here, tasks pass references.

A step writes its output (a dataset, weights, a graph) through :class:`ArtifactStore`,
which hashes the bytes (SHA-256) and moves the file to ``objects/<h[:2]>/<h><suffix>``.
The step returns an :class:`ArtifactRef` (hash, name, size): small, JSON-hashable, and
stable across processes, so it can be a Prefect task input and part of a cache key.
Writes are atomic and durable (temp file, fsync, then rename; on S3 one PUT), so a crash
never leaves a half-written object; one found damaged is recomputed and rewritten.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ace_tasks.datasets import save_npz
from storage import Backend, LocalBackend, NotFound, settings


class ArtifactError(RuntimeError):
    """An artifact is missing or its bytes do not match its hash."""


class ArtifactRef(BaseModel):
    """A reference to a stored artifact: its content hash plus a human-readable name."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    name: str = Field(description="File name it was saved as, e.g. 'pairs.npz'; gives the suffix.")
    size: int = Field(ge=0)

    @property
    def path(self) -> Path:
        """Where the artifact lives in the current store."""
        return ArtifactStore().path(self)

    def __str__(self) -> str:
        return f"{self.name}@{self.sha256[:12]}"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


# (path, size, mtime_ns) -> sha256 for files this process has already hashed.
_verified: dict[tuple[str, int, int], str] = {}
# (store URL, key, size) -> when this process found a remote object whole by its size (a HEAD).
# Trusted for PRESENT_TTL_S (a plan and the run that follows it check the same outputs), not
# longer: another host may delete a damaged object meanwhile.
_present: dict[tuple[str, str, int], float] = {}
PRESENT_TTL_S = 60.0
_lock = threading.Lock()


class ArtifactStore:
    """Immutable, content-addressed files in the storage of step state (default: the folder
    ``$ACE_HOME/artifacts``; with ``ACE_STORAGE_URL``, an S3 bucket read through this host's
    capped local copy, storage/settings.py)."""

    def __init__(self, root: Path | None = None):
        self.backend: Backend = LocalBackend(Path(root)) if root is not None else settings.backend("artifacts")
        self.cache = None if self.backend.is_local else settings.storage_cache()

    @staticmethod
    def key(ref: ArtifactRef) -> str:
        suffix = "".join(Path(ref.name).suffixes)
        return f"objects/{ref.sha256[:2]}/{ref.sha256}{suffix}"

    def path_root(self) -> Path:
        """The folder this host keeps the artifacts' bytes in (a remote store's: its local copy)."""
        if self.cache is not None:
            return self.cache.root
        root = self.backend.local_path("")
        assert root is not None  # a local backend has paths
        return root

    def path(self, ref: ArtifactRef) -> Path:
        """Where the artifact's bytes are on this host (a remote store's: in the local copy)."""
        return self.path_root() / self.key(ref)

    def write(self, name: str, writer: Callable[[Path], Any]) -> ArtifactRef:
        """Call ``writer(tmp_path)`` to produce the file, then store it under its hash."""
        tmp_dir = self.path_root() / "tmp"
        tmp_dir.mkdir(parents=True, exist_ok=True)
        # a dot name: a remote store's copy never counts (or evicts) a file still being written
        fd, tmp = tempfile.mkstemp(dir=tmp_dir, prefix=".", suffix="".join(Path(name).suffixes))
        os.close(fd)
        tmp_path = Path(tmp)
        try:
            writer(tmp_path)
            ref = ArtifactRef(sha256=sha256_file(tmp_path), name=name, size=tmp_path.stat().st_size)
            if self.cache is None:  # fsynced and renamed into place: durable before any record names it
                self.backend.upload(self.key(ref), tmp_path)
            else:  # one PUT of the whole object (a corrupt one is replaced), and this host keeps its copy
                self.backend.write(self.key(ref), tmp_path.read_bytes())
                self.cache.adopt(self.key(ref), tmp_path)
        finally:
            tmp_path.unlink(missing_ok=True)
        self._remember(self.path(ref), ref.sha256)
        return ref

    def save_npz(self, name: str, arrays: dict[str, np.ndarray]) -> ArtifactRef:
        return self.write(name, lambda p: save_npz(p, arrays))

    def save_json(self, name: str, obj: Any) -> ArtifactRef:
        text = json.dumps(obj, indent=1, sort_keys=True)
        return self.write(name, lambda p: p.write_text(text))

    def save_text(self, name: str, text: str) -> ArtifactRef:
        return self.write(name, lambda p: p.write_text(text))

    def save_bytes(self, name: str, data: bytes) -> ArtifactRef:
        return self.write(name, lambda p: p.write_bytes(data))

    def is_valid(self, ref: ArtifactRef) -> bool:
        """Whether the artifact exists and its bytes still match its hash. A remote one this host
        holds no copy of is checked by its size (one HEAD, no download: a cached step's outputs
        are often never read here); its bytes are checked when :meth:`open` downloads them."""
        held = self._held(ref)
        if held is None and self.cache is not None and not self.path(ref).exists():
            seen = (self.backend.url, self.key(ref), ref.size)
            with _lock:
                seen_at = _present.get(seen)
                if seen_at is not None and time.monotonic() - seen_at < PRESENT_TTL_S:
                    return True  # a plan and the run check a step's outputs each: one HEAD
            ok = self.backend.size(self.key(ref)) == ref.size
            if ok:
                with _lock:
                    _present[seen] = time.monotonic()
            return ok
        return held is not None

    def open(self, ref: ArtifactRef) -> Path:
        """The path of a verified artifact (a remote one downloaded once into this host's copy);
        raises :class:`ArtifactError` otherwise. A remote object whose bytes do not match its hash
        is deleted from the store, so the step that made it recomputes it when the flow reruns."""
        if self.cache is not None:
            with contextlib.suppress(NotFound):
                self.cache.fetch(self.backend, self.key(ref))
        if (path := self._held(ref)) is not None:
            return path
        if self.cache is not None:
            self.backend.delete(self.key(ref))  # content-addressed: a damaged object is never right
            with _lock:
                _present.pop((self.backend.url, self.key(ref), ref.size), None)
        where = self.path(ref) if self.cache is None else f"{self.backend.url}/{self.key(ref)}"
        raise ArtifactError(f"artifact {ref} is missing or corrupt at {where}; re-running the flow recomputes it")

    def _held(self, ref: ArtifactRef) -> Path | None:
        """This host's file of the artifact when it is there and its bytes match (a damaged copy
        of a remote object is dropped from the local copy)."""
        path = self.path(ref)
        try:
            st = path.stat()
        except FileNotFoundError:
            return None
        if st.st_size == ref.size and self._hash(path, st) == ref.sha256:
            return path
        if self.cache is not None:
            self.cache.drop(self.key(ref))
        return None

    def load_json(self, ref: ArtifactRef) -> Any:
        return json.loads(self.open(ref).read_text())

    @staticmethod
    def _hash(path: Path, st: os.stat_result) -> str:
        key = (str(path), st.st_size, st.st_mtime_ns)
        with _lock:
            known = _verified.get(key)
        if known is None:
            known = sha256_file(path)
            with _lock:
                _verified[key] = known
        return known

    def _remember(self, path: Path, sha: str) -> None:
        st = path.stat()
        with _lock:
            _verified[(str(path), st.st_size, st.st_mtime_ns)] = sha


def collect_refs(value: Any) -> list[ArtifactRef]:
    """Every :class:`ArtifactRef` inside a step result (models, dicts, lists)."""
    if isinstance(value, ArtifactRef):
        return [value]
    if isinstance(value, BaseModel):
        return [r for name in type(value).model_fields for r in collect_refs(getattr(value, name))]
    if isinstance(value, dict):
        return [r for v in value.values() for r in collect_refs(v)]
    if isinstance(value, (list, tuple)):
        return [r for v in value for r in collect_refs(v)]
    return []
