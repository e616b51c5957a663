"""Hosts of their own on this machine, for the multihost tests: network namespaces on a bridge.

The services (PostgreSQL, the Prefect server, the MLflow server with its artifacts in the
bucket, an S3 server that checks credentials) run in this machine's own namespace and listen
on the bridge's address, which the hosts know as ``ace-services``. Each host is a network
namespace with an address of its own on the bridge, its own host name (``unshare --uts``), its
own ``ACE_HOME`` and its own copy of the checkout at another path (its processes import that
copy: ``PYTHONPATH``). Nothing a host does goes over loopback to the services: it reaches them
by name, with the credentials it is given, as a worker on another machine would.

Real servers, each asking for credentials: an S3 server (moto's server mode in its IAM mode:
a request signed with a key it does not know, or with a wrong secret, is refused), PostgreSQL
(the lock service and both databases), the Prefect server (basic auth) and the MLflow server
(basic auth, its artifacts in the bucket), all but S3 from ``ace stack up --workers 0 --bind
<bridge> --host ace-services``. Used by tests/multihost/ and bench/multihost.py.

Needs root (``ip netns``, ``unshare``), which these machines and CI have.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SERVICES = "ace-services"
BUCKET = "ace-steps"
POOL = "ace-local"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def copy_checkout(dest: Path) -> Path:
    """The project's files as git sees them (tracked, and untracked but not ignored) under ``dest``."""
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                         capture_output=True, check=True).stdout
    for name in filter(None, out.decode().split("\0")):
        src = REPO / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    return dest


@dataclass
class Host:
    """One host: its namespace, address, name, home and checkout, and the environment its
    processes get (the services' URLs by name, the credentials)."""

    name: str
    ns: str
    address: str
    root: Path
    env: dict[str, str] = field(default_factory=dict)

    @property
    def home(self) -> Path:
        return self.root / "home"

    @property
    def checkout(self) -> Path:
        return self.root / "ace-lsr"

    def command(self, args: list[str]) -> list[str]:
        """``args`` run inside this host (its namespace, its host name)."""
        return ["ip", "netns", "exec", self.ns, "unshare", "--uts", "--", "sh", "-c",
                f'hostname {self.name} && exec "$@"', "sh", *args]

    def environment(self, **extra: str) -> dict[str, str]:
        keep = {k: v for k, v in os.environ.items()
                if not k.startswith(("PREFECT_", "MLFLOW_", "AWS_", "ACE_", "PG", "PYTEST_", "COV_"))}
        return {**keep, **self.env, "ACE_HOME": str(self.home), "PYTHONPATH": str(self.checkout),
                "PREFECT_HOME": str(self.home / "prefect"), "PYTHONUNBUFFERED": "1", **extra}

    def run(self, args: list[str], timeout: float = 300, **extra: str) -> subprocess.CompletedProcess:
        return subprocess.run(self.command(args), env=self.environment(**extra), cwd=self.checkout,
                              capture_output=True, text=True, timeout=timeout)

    def ace(self, *args: str, timeout: float = 300, **extra: str) -> subprocess.CompletedProcess:
        return self.run([sys.executable, "-m", "ops.cli", *args], timeout=timeout, **extra)

    def python(self, code: str, timeout: float = 120, **extra: str) -> subprocess.CompletedProcess:
        return self.run([sys.executable, "-c", code], timeout=timeout, **extra)

    def start(self, args: list[str], log: Path, **extra: str) -> subprocess.Popen:
        """``args`` in the background inside this host, its stdout to ``log`` and its stderr to
        ``log`` + ``.err``."""
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "w") as out, open(f"{log}.err", "w") as err:
            return subprocess.Popen(self.command(args), env=self.environment(**extra), cwd=self.checkout,
                                    stdout=out, stderr=err, start_new_session=True)

    def pids(self) -> list[int]:
        out = _ip("netns", "pids", self.ns, check=False).stdout.split()
        return [int(p) for p in out]

    def kill_all(self) -> None:
        """SIGKILL every process in this host (as when its machine is gone)."""
        for pid in self.pids():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def cut(self) -> None:
        """Cut this host's network: its cable pulled, its processes left running."""
        _ip("link", "set", self.veth, "down")

    @property
    def veth(self) -> str:
        return f"{self.ns}v"


class Network:
    """A bridge with this machine's services on ``.1`` and a namespace per host (``.2``, ...)."""

    def __init__(self, root: Path, names: list[str]):
        n = 20 + os.getpid() % 200  # two suites on one machine get two subnets: the first one free from here
        while _ip("link", "show", f"acebr{n}", check=False).returncode == 0:
            n = 20 + (n - 19) % 200
        self.subnet = f"10.{88 + n // 250}.{n % 250}"
        self.bridge = f"acebr{n}"
        self.address = f"{self.subnet}.1"
        self.hosts = [Host(name, f"ace{n}{chr(97 + i)}", f"{self.subnet}.{i + 2}", root / name)
                      for i, name in enumerate(names)]

    def __enter__(self) -> Network:
        _ip("link", "add", self.bridge, "type", "bridge")
        _ip("addr", "add", f"{self.address}/24", "dev", self.bridge)
        _ip("link", "set", self.bridge, "up")
        names = "\n".join(f"{h.address} {h.name}" for h in self.hosts)
        for h in self.hosts:
            _ip("netns", "add", h.ns)
            _ip("link", "add", h.veth, "type", "veth", "peer", "name", f"{h.veth}p")
            _ip("link", "set", f"{h.veth}p", "netns", h.ns)
            _ip("link", "set", h.veth, "master", self.bridge, "up")
            for args in (("addr", "add", f"{h.address}/24", "dev", f"{h.veth}p"), ("link", "set", f"{h.veth}p", "up"),
                         ("link", "set", "lo", "up")):
                _ip("netns", "exec", h.ns, "ip", *args)
            etc = Path("/etc/netns") / h.ns  # `ip netns exec` puts these over /etc/hosts there
            etc.mkdir(parents=True, exist_ok=True)
            (etc / "hosts").write_text(f"127.0.0.1 localhost\n{self.address} {SERVICES}\n{names}\n")
            h.root.mkdir(parents=True, exist_ok=True)
            copy_checkout(h.checkout)
        return self

    def __exit__(self, *exc) -> None:
        self.down()

    def down(self) -> None:
        for h in self.hosts:
            h.kill_all()
            _ip("netns", "del", h.ns, check=False)
            _ip("link", "del", h.veth, check=False)
            shutil.rmtree(Path("/etc/netns") / h.ns, ignore_errors=True)
        _ip("link", "del", self.bridge, check=False)


def wait_for(what: str, predicate, timeout: float, interval: float = 0.5):
    """Poll ``predicate`` until it returns something true; that value. Fails naming ``what``."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if value := predicate():
            return value
        time.sleep(interval)
    raise AssertionError(f"{what}: not within {timeout:.0f} s")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _s3_server(address: str, logs: Path) -> tuple[subprocess.Popen, str, dict[str, str]]:
    """moto's S3 server enforcing IAM: its first three requests (unsigned checks off) make the
    user ``ace`` with a key and an S3 policy; every later request must be signed by that key."""
    import boto3

    from ops.processes import wait_healthy

    port = _free_port()
    endpoint = f"http://{address}:{port}"
    log = logs / "moto.log"
    with open(log, "w") as out:  # the server keeps its own copy of the file
        proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", address, "-p", str(port)],
                                env={**os.environ, "INITIAL_NO_AUTH_ACTION_COUNT": "3"}, stdout=out,
                                stderr=subprocess.STDOUT)
    wait_healthy(f"{endpoint}/moto-api/", "the test S3 server (moto)", proc, log, timeout=60)
    boot = {"endpoint_url": endpoint, "region_name": "us-east-1", "aws_access_key_id": "bootstrap",
            "aws_secret_access_key": "bootstrap"}
    iam = boto3.client("iam", **boot)
    iam.create_user(UserName="ace")
    key = iam.create_access_key(UserName="ace")["AccessKey"]
    iam.put_user_policy(UserName="ace", PolicyName="s3", PolicyDocument=json.dumps(
        {"Version": "2012-10-17", "Statement": [{"Effect": "Allow", "Action": "s3:*", "Resource": "*"}]}))
    creds = {"AWS_ACCESS_KEY_ID": key["AccessKeyId"], "AWS_SECRET_ACCESS_KEY": key["SecretAccessKey"],
             "AWS_DEFAULT_REGION": "us-east-1"}
    boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1", aws_access_key_id=creds["AWS_ACCESS_KEY_ID"],
                 aws_secret_access_key=creds["AWS_SECRET_ACCESS_KEY"]).create_bucket(Bucket=BUCKET)
    return proc, endpoint, creds


def start_worker(host: Host, logs: Path) -> subprocess.Popen:
    """A process worker of the pool on ``host`` (one flow run at a time), named after it."""
    name = f"worker-{host.name[-1]}"
    cmd = [sys.executable, "-m", "prefect", "worker", "start", "--pool", POOL, "--type", "process", "--name", name,
           "--limit", "1"]
    n = len(list(logs.glob(f"{host.name}-worker*.log")))
    return host.start(cmd, logs / f"{host.name}-worker{f'-{n + 1}' if n else ''}.log", ACE_WORKER_NAME=name)


@contextlib.contextmanager
def cluster(root: Path, names: list[str], workers_on: list[str]) -> Iterator[dict]:
    """The services, the hosts ``names`` and a worker on each of ``workers_on``, for the block;
    everything stopped and removed after it, this process's environment restored."""
    from ops import stack
    from ops.processes import stop_process

    logs = root / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    saved = dict(os.environ)
    sigint = signal.getsignal(signal.SIGINT)  # (tests/ops/test_stack.py says why)
    if sigint == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    s3 = None
    with Network(root, names) as net:
        try:
            s3, endpoint, creds = _s3_server(net.address, logs)
            storage = f"s3://{BUCKET}/ace"
            os.environ.update(ACE_HOME=str(root / "services"), ACE_STORAGE_URL=storage, AWS_ENDPOINT_URL=endpoint,
                              **creds)
            state = stack.up(n_workers=0, bind=net.address, host=SERVICES)
            env = {**stack.client_env(state), **creds, "AWS_ENDPOINT_URL": endpoint.replace(net.address, SERVICES),
                   "PREFECT_FLOWS_HEARTBEAT_FREQUENCY": "30", "OMP_NUM_THREADS": "1",
                   "PREFECT_WORKER_QUERY_SECONDS": "2", "PREFECT_WORKER_PREFETCH_SECONDS": "2",
                   "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "MLFLOW_DISABLE_TELEMETRY": "true"}
            for h in net.hosts:
                h.env = {**env, "PREFECT_RESULTS_LOCAL_STORAGE_PATH": str(h.home / "prefect-results")}
            # this process reads the bucket and the MLflow server too (the tests' assertions)
            os.environ.update(MLFLOW_TRACKING_USERNAME=env["MLFLOW_TRACKING_USERNAME"],
                              MLFLOW_TRACKING_PASSWORD=env["MLFLOW_TRACKING_PASSWORD"])
            hosts = {h.name: h for h in net.hosts}
            workers = {name: start_worker(hosts[name], logs) for name in workers_on}
            api = f"http://{net.address}:{state['prefect']['port']}/api"
            auth = tuple(env["PREFECT_API_AUTH_STRING"].split(":", 1))
            expected = {f"worker-{name[-1]}" for name in workers_on}
            wait_for("the workers online", lambda: online_workers(api, auth) >= expected, 120, 1)
            yield {"net": net, "hosts": hosts, "state": state, "workers": workers, "api": api, "auth": auth,
                   "logs": logs, "s3": {"endpoint": endpoint, "log": logs / "moto.log", "bucket": BUCKET, **creds},
                   "storage": storage, "pg": state["pg"], "pg_password": stack.secrets_()["postgres"],
                   "mlflow": f"http://{net.address}:{state['mlflow']['port']}"}
        finally:
            net.down()  # every host process first: they hold connections to the services
            try:
                stack.down()
            finally:
                if s3 is not None:
                    stop_process(s3)
                os.environ.clear()
                os.environ.update(saved)
                signal.signal(signal.SIGINT, sigint)


def online_workers(api: str, auth) -> set[str]:
    import httpx

    resp = httpx.post(f"{api}/work_pools/ace-local/workers/filter", json={}, auth=auth, timeout=10)
    if resp.status_code != 200:
        return set()
    return {w["name"] for w in resp.json() if w.get("status") == "ONLINE"}
