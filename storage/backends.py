"""Objects by key in a folder or an S3 bucket: the few operations step state needs.

Keys are ``/``-separated relative names (``artifacts/objects/ab/ab12….npz``). Every backend
offers the same guarantees, which the store tests run against both:

- :meth:`Backend.write` and :meth:`Backend.upload` replace an object whole or not at all (a
  reader never sees half of one);
- :meth:`Backend.create` writes an object only if none exists, atomically across processes and
  hosts, and says whether it did: a commit point that happens once (a hard link of a finished
  temporary file in a folder; a put with ``If-None-Match: *`` on S3);
- :meth:`Backend.append` adds an entry to a log that concurrent writers cannot corrupt (lines
  of one file in a folder; an object per entry on S3, where nothing appends).
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import Protocol

from storage.errors import NotFound, StorageError


class Backend(Protocol):
    url: str
    is_local: bool

    def read(self, key: str) -> bytes: ...
    def write(self, key: str, data: bytes) -> None: ...
    def create(self, key: str, data: bytes) -> bool: ...
    def upload(self, key: str, src: Path) -> None: ...
    def download(self, key: str, dest: Path) -> None: ...
    def size(self, key: str) -> int | None: ...
    def delete(self, key: str) -> None: ...
    def keys(self, prefix: str) -> list[str]: ...
    def append(self, log: str, entry: bytes) -> None: ...
    def read_log(self, log: str) -> list[bytes]: ...
    def local_path(self, key: str) -> Path | None: ...
    def check(self) -> None: ...
    def honours_conditional_create(self) -> bool: ...


def open_backend(url: str, log_cache: Path | None = None) -> Backend:
    """The backend a storage URL names: ``s3://bucket[/prefix]``, else a folder (a path or
    ``file://``). ``log_cache``: a folder where a remote store keeps the log entries it has read
    (they never change), so each is fetched once."""
    if url.startswith("s3://"):
        from storage.s3 import S3Backend

        return S3Backend(url, log_cache)
    if "://" in url and not url.startswith("file://"):
        raise StorageError(f"storage URL {url!r}: only a folder or s3://bucket/prefix is supported")
    return LocalBackend(Path(url.removeprefix("file://")))


def _fsync_write(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _fsync_folder(path: Path) -> None:
    """Make a rename or link in ``path`` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class LocalBackend:
    """A folder; the layout ``$ACE_HOME`` has always had (the default store)."""

    is_local = True

    def __init__(self, root: Path):
        self.root = Path(root)
        self.url = str(self.root)

    def _path(self, key: str) -> Path:
        return self.root / key

    def _tmp(self, path: Path) -> Path:
        """A new, empty temporary file beside ``path``: an ordinary file (the umask's mode, not
        mkstemp's 0600), so others sharing the folder read what it becomes."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        return tmp

    def read(self, key: str) -> bytes:
        try:
            return self._path(key).read_bytes()
        except FileNotFoundError as err:
            raise NotFound(key) from err

    def write(self, key: str, data: bytes) -> None:
        path = self._path(key)
        tmp = self._tmp(path)
        try:
            _fsync_write(tmp, data)
            os.replace(tmp, path)
            _fsync_folder(path.parent)
        finally:
            tmp.unlink(missing_ok=True)

    def create(self, key: str, data: bytes) -> bool:
        path = self._path(key)
        tmp = self._tmp(path)
        try:
            _fsync_write(tmp, data)
            try:
                os.link(tmp, path)  # atomic, and fails if the name exists: the one commit
            except FileExistsError:
                return False
            _fsync_folder(path.parent)
            return True
        finally:
            tmp.unlink(missing_ok=True)

    def upload(self, key: str, src: Path) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(src, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(src, path)  # the caller's temporary file becomes the object (same file system)

    def download(self, key: str, dest: Path) -> None:
        import shutil

        try:
            shutil.copyfile(self._path(key), dest)
        except FileNotFoundError as err:
            raise NotFound(key) from err

    def size(self, key: str) -> int | None:
        try:
            return self._path(key).stat().st_size
        except FileNotFoundError:
            return None

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)

    def keys(self, prefix: str) -> list[str]:
        base = self._path(prefix)
        if not base.is_dir():
            return []
        return sorted(str(p.relative_to(self.root)) for p in base.rglob("*") if p.is_file()
                      and not p.name.startswith("."))

    def append(self, log: str, entry: bytes) -> None:
        path = self._path(log)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "ab") as f:  # one short write: whole lines even with several processes
            f.write(entry.rstrip(b"\n") + b"\n")

    def read_log(self, log: str) -> list[bytes]:
        try:
            return self._path(log).read_bytes().splitlines()
        except FileNotFoundError:
            return []

    def local_path(self, key: str) -> Path:
        return self._path(key)

    def check(self) -> None:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise StorageError(f"storage folder {self.root} cannot be created: {err}") from err

    def honours_conditional_create(self) -> bool:
        """A hard link never replaces an existing file: always."""
        return True
