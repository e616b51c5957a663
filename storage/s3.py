"""An S3 bucket as a store of step state (any S3-compatible server, through fsspec/s3fs):
:class:`S3Backend`, the :class:`storage.backends.Backend` every host pointed at the bucket shares."""

from __future__ import annotations

import contextlib
import os
import socket
import time
import uuid
from pathlib import Path

from storage.errors import NotFound, StorageError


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
