"""A private PostgreSQL cluster for the native stack (ops/stack.py): Debian's server programs,
password (SCRAM) authentication for every connection, databases ``prefect`` and ``mlflow``.

As root the server runs as the ``postgres`` user (it refuses root), with its data in a folder
that user can reach. The superuser's password is passed in the environment (``PGPASSWORD``) or
a 0600 file that initdb reads and that is then removed, never on a command line.
"""

from __future__ import annotations

import glob
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path


class PostgresError(RuntimeError):
    """The cluster could not be made or started; the message says why and where its log is."""


def pg_bin() -> Path:
    """The folder of the server programs (initdb, pg_ctl, psql)."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if not found and (initdb := shutil.which("initdb")):
        return Path(initdb).parent
    if not found:
        raise PostgresError("PostgreSQL server programs not found (Debian: apt-get install postgresql)")
    return Path(found[-1]).parent


def _as_root() -> bool:
    return os.geteuid() == 0


def cluster_dir(stack_dir: Path) -> Path:
    """The cluster's folder. As root, one the ``postgres`` user can reach (not under /root or a 0700 tmp)."""
    if not _as_root():
        return stack_dir / "pg"
    key = hashlib.sha256(str(stack_dir.resolve()).encode()).hexdigest()[:12]
    return Path(tempfile.gettempdir()) / f"ace-stack-pg-{key}"


def _pg(cmd: list[str], password: str, **kw) -> subprocess.CompletedProcess:
    if _as_root():
        cmd = ["runuser", "-u", "postgres", "--", *cmd]
    env = {**os.environ, "PGPASSWORD": password}  # never on a command line
    return subprocess.run(cmd, capture_output=True, text=True, env=env, **kw)


def start(pgdir: Path, port: int, password: str, bind: str = "127.0.0.1") -> dict:
    """Make the cluster in ``pgdir`` (once) and start it on ``port``, listening on loopback and
    ``bind``; returns ``{"port", "dir", "bin"}``."""
    bindir = pg_bin()
    data, sock, log = pgdir / "data", pgdir / "sock", pgdir / "postgres.log"
    if not (data / "PG_VERSION").exists():
        pgdir.mkdir(parents=True, exist_ok=True)
        sock.mkdir(exist_ok=True)
        if _as_root():
            shutil.chown(pgdir, "postgres", "postgres")
            shutil.chown(sock, "postgres", "postgres")
        pwfile = pgdir / "pwfile"  # read by initdb, then removed
        fd = os.open(pwfile, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(password + "\n")
        if _as_root():
            shutil.chown(pwfile, "postgres", "postgres")
        try:  # password (SCRAM) authentication for every connection, local ones too
            out = _pg([str(bindir / "initdb"), "-D", str(data), "-U", "postgres", "--auth=scram-sha-256",
                       f"--pwfile={pwfile}", "-E", "UTF8"], password)
        finally:
            pwfile.unlink(missing_ok=True)
        if out.returncode:
            raise PostgresError(f"initdb failed: {out.stderr.strip()}")
    listen = "127.0.0.1" if bind == "127.0.0.1" else ("*" if bind == "0.0.0.0" else f"127.0.0.1,{bind}")
    if listen != "127.0.0.1":  # other hosts: password (SCRAM) authentication, as for local connections
        hba = data / "pg_hba.conf"
        remote = "host all all 0.0.0.0/0 scram-sha-256\nhost all all ::/0 scram-sha-256\n"
        if remote not in hba.read_text():
            hba.write_text(hba.read_text() + remote)
    opts = f"-p {port} -k {sock} -c listen_addresses={listen}"
    out = _pg([str(bindir / "pg_ctl"), "-D", str(data), "-l", str(log), "-o", opts, "-w", "-t", "60", "start"],
              password)
    if out.returncode:
        raise PostgresError(f"PostgreSQL did not start: {out.stderr.strip() or out.stdout.strip()}; see {log}")
    for db in ("prefect", "mlflow"):
        exists = _pg([str(bindir / "psql"), "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", "-tAc",
                      f"SELECT 1 FROM pg_database WHERE datname = '{db}'"], password)
        if exists.stdout.strip() != "1":
            made = _pg([str(bindir / "createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", db], password)
            if made.returncode:
                raise PostgresError(f"createdb {db} failed: {made.stderr.strip()}")
    return {"port": port, "dir": str(pgdir), "bin": str(bindir)}


def stop(pg: dict, password: str) -> None:
    """Stop the cluster :func:`start` returned (a fast shutdown: sessions are ended)."""
    _pg([str(Path(pg["bin"]) / "pg_ctl"), "-D", str(Path(pg["dir"]) / "data"), "-m", "fast", "-w", "stop"], password)
