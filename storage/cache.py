"""A host's local copy of a remote store's objects: read through, capped, least recently used out.

:meth:`ReadThroughCache.fetch` returns the local file of an object, downloading it the first
time (to a temporary name, then renamed: a reader never sees half of one). Each use stamps the
file's access time; when the cache outgrows its cap, the files used longest ago are deleted
until it is back under 90 % of it. Objects are immutable (content-addressed), so a copy never
goes stale; one found damaged is dropped (:meth:`drop`) and fetched again. The cap holds per
process: processes sharing a cache may overshoot it by what they download at once.

:class:`JsonMemo`: small JSON dicts a host keeps by name (the code hashes of a version of the
sources, flows/keys.py), the newest few kept.
"""

from __future__ import annotations

import json
import os
import tempfile
import threading
import time
from pathlib import Path

from storage.backends import Backend


class ReadThroughCache:
    def __init__(self, root: Path, cap_bytes: int):
        self.root = Path(root)
        self.cap = cap_bytes
        self._total: int | None = None  # bytes held, counted once, then kept up to date
        self._lock = threading.Lock()
        self.downloads = 0  # objects this process downloaded (benchmarks, tests)

    def path(self, key: str) -> Path:
        return self.root / key

    def fetch(self, backend: Backend, key: str) -> Path:
        """The local copy of ``key``: at once when held, else downloaded now."""
        path = self.path(key)
        try:
            st = path.stat()
            os.utime(path, ns=(time.time_ns(), st.st_mtime_ns))  # used now; the mtime (and what knows it) kept
            return path
        except FileNotFoundError:
            pass
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
        os.close(fd)
        try:
            backend.download(key, Path(tmp))
            os.replace(tmp, path)
        finally:
            Path(tmp).unlink(missing_ok=True)
        self.downloads += 1
        self._added(path)
        return path

    def adopt(self, key: str, src: Path) -> Path:
        """Keep a file this host just wrote (and uploaded) as the copy of ``key``, without a download."""
        path = self.path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        os.replace(src, path)
        self._added(path)
        return path

    def drop(self, key: str) -> None:
        path = self.path(key)
        try:
            size = path.stat().st_size
            path.unlink()
        except FileNotFoundError:
            return
        with self._lock:
            if self._total is not None:
                self._total -= size

    def held_bytes(self) -> int:
        with self._lock:
            if self._total is None:
                self._total = sum(st.st_size for _, st in self._files())
            return self._total

    def _files(self) -> list[tuple[Path, os.stat_result]]:
        out = []
        if self.root.is_dir():
            for p in self.root.rglob("*"):
                if p.is_file() and not p.name.startswith("."):
                    try:
                        out.append((p, p.stat()))
                    except FileNotFoundError:  # evicted by another process meanwhile
                        continue
        return out

    def _added(self, path: Path) -> None:
        """Count a file just placed in the cache and evict down to 90 % of the cap if it is over,
        never the file just added (an object larger than the cap stays until the next one)."""
        size = path.stat().st_size
        with self._lock:
            if self._total is None:
                self._total = sum(st.st_size for _, st in self._files())  # the new file included
            else:
                self._total += size
            if self._total <= self.cap:
                return
            files = sorted(self._files(), key=lambda f: f[1].st_atime_ns)  # used longest ago first
            total = sum(st.st_size for _, st in files)
            for p, st in files:
                if total <= 0.9 * self.cap:
                    break
                if p == path:
                    continue
                p.unlink(missing_ok=True)
                total -= st.st_size
            self._total = total


class JsonMemo:
    """JSON dicts in ``folder``, one file per name, each written whole (best effort: one that is
    lost or unreadable reads as empty, and what it held is computed again); the ``kept`` newest."""

    def __init__(self, folder: Path, kept: int = 20):
        self.folder, self.kept = Path(folder), kept

    def load(self, name: str) -> dict:
        try:
            return dict(json.loads((self.folder / f"{name}.json").read_text()))
        except (OSError, ValueError):
            return {}

    def save(self, name: str, data: dict) -> None:
        path = self.folder / f"{name}.json"
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}")
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            new = not path.exists()
            tmp.write_text(json.dumps(dict(data), sort_keys=True))  # a copy: cells' threads add to it
            os.replace(tmp, path)
            if new:  # only a new name can take the folder past ``kept``
                for old in sorted(self.folder.glob("*.json"), key=lambda p: p.stat().st_mtime)[:-self.kept]:
                    old.unlink(missing_ok=True)
        except OSError:
            tmp.unlink(missing_ok=True)
