"""Content-addressed artifact store: large step outputs live here, tasks pass references.

A step writes its output (a dataset, weights, a graph) through :class:`ArtifactStore`,
which hashes the bytes (SHA-256) and moves the file to ``objects/<h[:2]>/<h><suffix>``.
The step returns an :class:`ArtifactRef` (hash, name, size): small, JSON-hashable, and
stable across processes, so it can be a Prefect task input and part of a cache key.
Writes are atomic and durable (temp file, fsync, then rename), so a crash never leaves a
half-written object.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ace_tasks.datasets import save_npz
from flows import settings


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
_lock = threading.Lock()


class ArtifactStore:
    """A folder of immutable, content-addressed files (default: ``$ACE_HOME/artifacts``)."""

    def __init__(self, root: Path | None = None):
        self.root = Path(root) if root is not None else settings.artifacts_dir()

    def path(self, ref: ArtifactRef) -> Path:
        suffix = "".join(Path(ref.name).suffixes)
        return self.root / "objects" / ref.sha256[:2] / f"{ref.sha256}{suffix}"

    def write(self, name: str, writer: Callable[[Path], Any]) -> ArtifactRef:
        """Call ``writer(tmp_path)`` to produce the file, then store it under its hash."""
        tmp_dir = self.root / "tmp"
        tmp_dir.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=tmp_dir, suffix="".join(Path(name).suffixes))
        os.close(fd)
        tmp_path = Path(tmp)
        try:
            writer(tmp_path)
            with open(tmp_path, "rb+") as f:  # durable before any record names it (flows/caching.py)
                os.fsync(f.fileno())
            ref = ArtifactRef(sha256=sha256_file(tmp_path), name=name, size=tmp_path.stat().st_size)
            dest = self.path(ref)
            dest.parent.mkdir(parents=True, exist_ok=True)
            os.replace(tmp_path, dest)
        finally:
            tmp_path.unlink(missing_ok=True)
        self._remember(dest, ref.sha256)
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
        """Whether the artifact exists and its bytes still match its hash."""
        path = self.path(ref)
        try:
            st = path.stat()
        except FileNotFoundError:
            return False
        if st.st_size != ref.size:
            return False
        key = (str(path), st.st_size, st.st_mtime_ns)
        with _lock:
            known = _verified.get(key)
        if known is None:
            known = sha256_file(path)
            with _lock:
                _verified[key] = known
        return known == ref.sha256

    def open(self, ref: ArtifactRef) -> Path:
        """The path of a verified artifact; raises :class:`ArtifactError` otherwise."""
        if not self.is_valid(ref):
            raise ArtifactError(
                f"artifact {ref} is missing or corrupt at {self.path(ref)}; "
                "re-running the flow recomputes it"
            )
        return self.path(ref)

    def load_json(self, ref: ArtifactRef) -> Any:
        return json.loads(self.open(ref).read_text())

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
