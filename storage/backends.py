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

import contextlib
import os
import socket
import time
import uuid
from pathlib import Path
from typing import Protocol


class StorageError(RuntimeError):
    """The store cannot be reached or refuses this process (one line, naming the store)."""


class NotFound(FileNotFoundError):
    """No object under that key."""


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


def _error_code(err: BaseException) -> str:
    """The S3 error code (``PreconditionFailed``, ``409``, ...) behind an s3fs or botocore error, if any."""
    seen: BaseException | None = err
    while seen is not None:
        response = getattr(seen, "response", None)
        if isinstance(response, dict):
            error = response.get("Error", {})
            return str(error.get("Code") or response.get("ResponseMetadata", {}).get("HTTPStatusCode", ""))
        seen = seen.__cause__ or seen.__context__
    return ""


class S3Backend:
    """An S3 bucket (any S3-compatible server) through s3fs; the endpoint and credentials come
    from the standard AWS variables or profile (``AWS_ENDPOINT_URL`` or ``AWS_ENDPOINT_URL_S3``
    for a server other than AWS's)."""

    is_local = False

    def __init__(self, url: str, log_cache: Path | None = None):
        rest = url.removeprefix("s3://").strip("/")
        if not rest:
            raise StorageError(f"storage URL {url!r} names no bucket (s3://bucket/prefix)")
        self.bucket, _, prefix = rest.partition("/")
        self.prefix = prefix.strip("/")
        self.url = f"s3://{rest}"
        self.endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
        self._fs = None
        self._pid = None
        self.log_cache = log_cache

    @property
    def fs(self):
        if self._fs is None or self._pid != os.getpid():  # a forked process opens its own connections
            try:
                import s3fs
            except ImportError as err:
                raise StorageError(f"storage {self.url} needs s3fs: pip install 'ace-lsr[s3]'") from err
            kwargs = {"endpoint_url": self.endpoint} if self.endpoint else {}
            self._fs = s3fs.S3FileSystem(use_listings_cache=False, skip_instance_cache=True,
                                         client_kwargs=kwargs)
            self._pid = os.getpid()
        return self._fs

    def _path(self, key: str) -> str:
        return "/".join(p for p in (self.bucket, self.prefix, key) if p)

    def _where(self) -> str:
        return f"{self.url} (endpoint {self.endpoint or 'AWS'})"

    def _call(self, what: str, fn, *args, **kwargs):
        """Run one s3fs call; a missing key is :class:`NotFound`, an unreachable or refusing
        store a :class:`StorageError` naming it."""
        try:
            return fn(*args, **kwargs)
        except FileNotFoundError as err:
            raise NotFound(what) from err
        except FileExistsError:
            raise
        except PermissionError as err:
            raise StorageError(f"S3 storage {self._where()} refused the credentials ({what}): {err}") from err
        except OSError as err:
            raise StorageError(f"S3 storage {self._where()} failed ({what}): {type(err).__name__}: {err}") from err
        except Exception as err:  # botocore's connection errors are not OSErrors
            if type(err).__name__ in ("EndpointConnectionError", "ConnectTimeoutError", "ReadTimeoutError",
                                      "ClientConnectorError", "NoCredentialsError", "ServerTimeoutError"):
                raise StorageError(f"S3 storage {self._where()} is unreachable ({what}): {err}") from err
            raise

    def read(self, key: str) -> bytes:
        # max_concurrency=1: one GET (s3fs's default first HEADs the object for a ranged download)
        return self._call(key, self.fs.cat_file, self._path(key), max_concurrency=1)

    def _read_many(self, what: str, keys: list[str]) -> list[bytes]:
        """Concurrent GETs of ``keys`` (at most 32 at a time), one request each (``fs.cat`` of a
        list first HEADs every path); the first failure is raised once all of them have ended."""
        import asyncio

        from fsspec.asyn import sync

        async def every() -> list[bytes]:
            gate = asyncio.Semaphore(32)

            async def one(key: str) -> bytes:
                async with gate:
                    return await self.fs._cat_file(self._path(key), max_concurrency=1)

            got = await asyncio.gather(*(one(k) for k in keys), return_exceptions=True)
            if failed := next((g for g in got if isinstance(g, BaseException)), None):
                raise failed
            return list(got)  # type: ignore[arg-type]  # no exception among them

        return self._call(f"{what} ({len(keys)} entries)", sync, self.fs.loop, every)

    def write(self, key: str, data: bytes) -> None:
        self._call(key, self.fs.pipe_file, self._path(key), data)  # one PUT: the whole object or none

    def create(self, key: str, data: bytes) -> bool:
        """A put with ``If-None-Match: *``: 412 (the key exists) is False; 409 (AWS: another
        conditional write of the key is in flight) is tried again until one of them is decided."""
        for attempt in range(8):
            try:
                self._call(key, self.fs.pipe_file, self._path(key), data, mode="create")
                return True
            except FileExistsError:
                return False
            except StorageError as err:
                code = _error_code(err)
                if code in ("PreconditionFailed", "412"):
                    return False
                if code not in ("ConditionalRequestConflict", "409") or attempt == 7:
                    raise
                time.sleep(0.1 * 2**attempt)
        return False  # not reached

    def upload(self, key: str, src: Path) -> None:
        try:
            self._call(key, self.fs.put_file, str(src), self._path(key))
        finally:
            Path(src).unlink(missing_ok=True)

    def download(self, key: str, dest: Path) -> None:
        self._call(key, self.fs.get_file, self._path(key), str(dest))

    def size(self, key: str) -> int | None:
        try:
            return int(self._call(key, self.fs.info, self._path(key))["size"])
        except NotFound:
            return None

    def delete(self, key: str) -> None:
        with contextlib.suppress(NotFound):
            self._call(key, self.fs.rm_file, self._path(key))

    def keys(self, prefix: str) -> list[str]:
        base = self._path("")
        try:
            found = self._call(prefix, self.fs.find, self._path(prefix))
        except NotFound:
            return []
        return sorted(p.removeprefix(base).lstrip("/") for p in found)

    def append(self, log: str, entry: bytes) -> None:
        name = f"{time.time_ns():020d}-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.create(f"{log}.d/{name}", entry.rstrip(b"\n"))

    def read_log(self, log: str) -> list[bytes]:
        """Every entry, oldest first: one listing, then a GET for each entry not read before (an
        entry is written once and never changes, so :attr:`log_cache` keeps what was read)."""
        keys = self.keys(f"{log}.d")
        if not keys:
            return []
        held: dict[str, bytes] = {}
        if self.log_cache is not None:
            for k in keys:
                with contextlib.suppress(FileNotFoundError):
                    held[k] = (self.log_cache / k).read_bytes()
        missing = [k for k in keys if k not in held]
        if missing:
            for k, entry in zip(missing, self._read_many(log, missing)):
                held[k] = entry
                if self.log_cache is not None:
                    self._keep(k, held[k])
        return [held[k] for k in keys]  # oldest first: the names start with the time

    def _keep(self, key: str, entry: bytes) -> None:
        """Keep a log entry read (best effort: a copy that cannot be written is read again later)."""
        assert self.log_cache is not None
        path = self.log_cache / key
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}")  # own name per thread and process
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_bytes(entry)
            os.replace(tmp, path)
        except OSError:
            tmp.unlink(missing_ok=True)

    def local_path(self, key: str) -> None:
        return None

    def create_bucket(self) -> bool:
        """Make the bucket unless it exists (True: made now). The store unreachable or the
        credentials refused: a :class:`StorageError`."""
        try:
            self.check()
            return False
        except StorageError as err:
            if not isinstance(err.__cause__, NotFound) and "no bucket" not in str(err):
                raise
        try:
            self._call(self.bucket, self.fs.call_s3, "create_bucket", Bucket=self.bucket)
        except FileExistsError:  # s3fs's BucketAlreadyOwnedByYou / BucketAlreadyExists: made meanwhile
            return False
        except Exception as err:  # noqa: BLE001
            code = getattr(err, "response", {}).get("Error", {}).get("Code", "")
            if code not in ("BucketAlreadyOwnedByYou", "BucketAlreadyExists"):
                raise StorageError(f"S3 storage {self._where()}: could not create bucket {self.bucket!r}: "
                                   f"{code or type(err).__name__}: {err}") from err
        return True

    def honours_conditional_create(self) -> bool:
        """Whether the store refuses a second ``If-None-Match: *`` put of one key (some
        S3-compatible servers ignore the header and overwrite): a probe of three requests."""
        key = f".ace-probe/{uuid.uuid4().hex}"
        try:
            return self.create(key, b"1") and not self.create(key, b"2")
        finally:
            self.delete(key)

    def check(self) -> None:
        """Reach the bucket with these credentials (a HEAD of it) before any work starts."""
        try:
            self._call(self.bucket, self.fs.call_s3, "head_bucket", Bucket=self.bucket)
        except NotFound as err:
            raise StorageError(f"S3 storage {self._where()}: no bucket {self.bucket!r}") from err
        except StorageError:
            raise
        except Exception as err:  # noqa: BLE001 - a ClientError (403, 404) from head_bucket
            code = getattr(err, "response", {}).get("Error", {}).get("Code", type(err).__name__)
            if str(code) in ("403", "AccessDenied", "InvalidAccessKeyId", "SignatureDoesNotMatch"):
                raise StorageError(f"S3 storage {self._where()} refused the credentials: {code}") from err
            if str(code) in ("404", "NoSuchBucket"):
                raise StorageError(f"S3 storage {self._where()}: no bucket {self.bucket!r}") from err
            raise StorageError(f"S3 storage {self._where()} failed: {code}: {err}") from err
