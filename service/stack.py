"""Start and stop the local servers (Redis, SeaweedFS, API, worker) as subprocesses.

Shared by ``geola serve`` and the test fixtures so that what the tests run is
what a user runs.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_open(host: str, port: int, *, timeout: float = 0.5) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def wait_until(
    predicate, *, timeout: float, what: str, proc: subprocess.Popen | None = None
) -> None:
    """Poll ``predicate`` until true; fail early if ``proc`` died."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"{what} exited with code {proc.returncode} before it was ready")
        time.sleep(0.1)
    raise TimeoutError(f"{what} not ready after {timeout:.0f} s")


def stop(proc: subprocess.Popen | None, *, grace: float = 10.0, group: bool = True) -> None:
    """SIGTERM (the process group when ``group``), wait ``grace`` s, then SIGKILL."""
    if proc is None or proc.poll() is not None:
        return
    send = (lambda s: os.killpg(proc.pid, s)) if group else proc.send_signal
    try:
        send(signal.SIGTERM)
        proc.wait(grace)
    except subprocess.TimeoutExpired:
        send(signal.SIGKILL)
        proc.wait(5)
    except ProcessLookupError:
        pass


def bin_path(name: str) -> str:
    """An executable next to this interpreter (the venv), else on PATH."""
    here = Path(sys.executable).parent / name
    if here.exists():
        return str(here)
    found = shutil.which(name)
    if not found:
        raise FileNotFoundError(f"{name} not found next to {sys.executable} nor on PATH")
    return found


def redis_ping(url: str) -> bool:
    import redis

    try:
        return bool(redis.Redis.from_url(url, socket_timeout=1).ping())
    except Exception:
        return False


def ensure_redis(url: str, *, log: Path | None = None) -> subprocess.Popen | None:
    """Start redis-server for ``url`` unless one answers; returns the process it started."""
    if redis_ping(url):
        return None
    u = urlparse(url)
    exe = shutil.which("redis-server")
    if exe is None:
        raise FileNotFoundError(f"no Redis answers at {url} and redis-server is not installed")
    cmd = [exe, "--bind", u.hostname or "127.0.0.1", "--port", str(u.port or 6379)]
    cmd += ["--save", "", "--appendonly", "no"]
    out = open(log, "ab") if log else subprocess.DEVNULL  # noqa: SIM115
    proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    wait_until(lambda: redis_ping(url), timeout=15, what="redis-server", proc=proc)
    return proc


@dataclass
class SeaweedS3:
    """A running ``weed mini`` with its S3 endpoint and credentials."""

    proc: subprocess.Popen
    endpoint: str
    access_key: str
    secret_key: str
    data_dir: Path

    def stop(self) -> None:
        stop(self.proc, grace=12.0)


def start_seaweed(
    data_dir: Path,
    *,
    access_key: str,
    secret_key: str,
    s3_port: int | None = None,
    log: Path | None = None,
    timeout: float = 60.0,
    attempts: int = 3,
) -> SeaweedS3:
    """``weed mini`` on free loopback ports; retried on fresh ports if it exits at start
    (another process may take a "free" port between our probe and its bind)."""
    for attempt in range(attempts):
        try:
            return _start_seaweed_once(
                data_dir, access_key=access_key, secret_key=secret_key, s3_port=s3_port,
                log=log, timeout=timeout,
            )  # fmt: skip
        except RuntimeError:
            if attempt == attempts - 1 or s3_port is not None:
                raise
    raise AssertionError("unreachable")


def _start_seaweed_once(
    data_dir: Path,
    *,
    access_key: str,
    secret_key: str,
    s3_port: int | None,
    log: Path | None,
    timeout: float,
) -> SeaweedS3:
    """``weed mini`` bound to 127.0.0.1 on free ports, with one S3 identity.

    Every port is given explicitly (and -ip/-ip.bind) so that two instances,
    e.g. two test sessions, never collide and nothing listens beyond loopback.
    """
    data_dir = Path(data_dir)
    (data_dir / "data").mkdir(parents=True, exist_ok=True)
    conf = data_dir / "s3.json"
    identity = {
        "name": "geola",
        "credentials": [{"accessKey": access_key, "secretKey": secret_key}],
        "actions": ["Admin", "Read", "Write", "List", "Tagging"],
    }
    conf.write_text(json.dumps({"identities": [identity]}))
    s3_port = s3_port or free_port()
    ports = {
        k: free_port()
        for k in (
            "master.port",
            "master.port.grpc",
            "volume.port",
            "volume.port.grpc",
            "filer.port",
            "filer.port.grpc",
            "s3.port.grpc",
            "admin.port",
            "admin.port.grpc",
        )
    }
    ports["s3.port"] = s3_port
    cmd = [
        bin_path("weed"),
        "mini",
        f"-dir={data_dir / 'data'}",
        "-ip=127.0.0.1",
        "-ip.bind=127.0.0.1",
        f"-s3.config={conf}",
        "-admin.ui=false",
        "-webdav=false",
        "-s3.port.iceberg=0",
        "-s3.port.lance=0",
        "-master.telemetry=false",
        *(f"-{k}={v}" for k, v in ports.items()),
    ]
    out = open(log or data_dir / "weed.log", "ab")  # noqa: SIM115
    proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    endpoint = f"http://127.0.0.1:{s3_port}"
    try:
        wait_until(lambda: _s3_ready(endpoint), timeout=timeout, what="weed mini (S3)", proc=proc)
    except BaseException:
        stop(proc, grace=2)
        raise
    return SeaweedS3(proc, endpoint, access_key, secret_key, data_dir)


def _s3_ready(endpoint: str) -> bool:
    import urllib.error
    import urllib.request

    u = urlparse(endpoint)
    if not port_open(u.hostname, u.port):
        return False
    try:
        urllib.request.urlopen(endpoint, timeout=1)
    except urllib.error.HTTPError:
        return True  # 403 for an unsigned request: the S3 gateway answers
    except OSError:
        return False
    return True


def start_api(
    env: Mapping[str, str], *, host: str = "127.0.0.1", port: int, log: Path | None = None
) -> subprocess.Popen:
    """Uvicorn serving ``service.api.main:app`` with ``env`` (GEOLA_* settings)."""
    cmd = [
        sys.executable,
        "-m",
        "uvicorn",
        "service.api.main:app",
        "--host",
        host,
        "--port",
        str(port),
    ]
    cmd += ["--log-level", "warning"]
    out = open(log, "ab") if log else None  # noqa: SIM115
    proc = subprocess.Popen(
        cmd,
        env={**os.environ, **env},
        stdout=out,
        stderr=subprocess.STDOUT if out else None,
        start_new_session=True,
    )
    wait_until(lambda: port_open(host, port), timeout=60, what="API (uvicorn)", proc=proc)
    return proc


def start_worker(
    env: Mapping[str, str],
    *,
    queues: list[str],
    name: str,
    concurrency: int = 1,
    pool: str = "prefork",
    log: Path | None = None,
    extra_env: Mapping[str, str] | None = None,
) -> subprocess.Popen:
    """A Celery worker on ``queues`` (its own process group, so it can be SIGKILLed whole)."""
    cmd = [
        sys.executable, "-m", "celery", "-A", "worker.app", "worker",
        "-Q", ",".join(queues), "-n", name, "-c", str(concurrency), "-P", pool,
        "--without-gossip", "--without-mingle", "-l", "INFO",
    ]  # fmt: skip
    out = open(log, "ab") if log else None  # noqa: SIM115
    return subprocess.Popen(
        cmd,
        env={**os.environ, **env, **(extra_env or {})},
        stdout=out,
        stderr=subprocess.STDOUT if out else None,
        start_new_session=True,
    )
