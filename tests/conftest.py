"""Session fixtures for the service tests: real Redis, SeaweedFS (S3), Celery worker, API.

Everything is started lazily (only a test that asks for it pays for it), bound
to 127.0.0.1 on free ports, and isolated from anything else on the machine:
Redis DB 13 with a per-session key prefix and per-session queue names, a
temp directory for SeaweedFS and the local backend.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

TEST_REDIS_DB = 13
TENANTS = ("alpha", "beta")


@pytest.fixture(scope="session")
def redis_url() -> Iterator[str]:
    """Redis on 127.0.0.1:6379 (started if absent), DB 13; our keys removed afterwards."""
    from service.stack import ensure_redis, stop

    proc = ensure_redis("redis://127.0.0.1:6379/0")
    url = f"redis://127.0.0.1:6379/{TEST_REDIS_DB}"
    yield url
    stop(proc, grace=5)


@pytest.fixture(scope="session")
def redis_prefix(redis_url: str) -> Iterator[str]:
    import redis

    prefix = f"geola-test-{secrets.token_hex(4)}:"
    yield prefix
    r = redis.Redis.from_url(redis_url)
    keys = list(r.scan_iter(match=prefix + "*", count=1000))
    if keys:
        r.delete(*keys)


@pytest.fixture(scope="session")
def seaweed(tmp_path_factory):
    """A ``weed mini`` S3 server on free loopback ports (SIGTERM, then SIGKILL at the end)."""
    from service.stack import start_seaweed

    server = start_seaweed(
        tmp_path_factory.mktemp("seaweed"),
        access_key="test" + secrets.token_hex(4),
        secret_key=secrets.token_hex(16),
    )
    yield server
    server.stop()


@pytest.fixture(scope="session")
def api_keys() -> dict[str, str]:
    """One plain key per tenant (only their sha256 digests reach the service)."""
    return {t: f"gk_test_{t}_{secrets.token_hex(8)}" for t in TENANTS}


@pytest.fixture(scope="session")
def service_env(tmp_path_factory, redis_url, redis_prefix, seaweed, api_keys) -> dict[str, str]:
    """GEOLA_* settings shared by the API and worker subprocesses (S3 backend)."""
    import json

    tag = redis_prefix.split("-")[-1].rstrip(":")
    digests = {hashlib.sha256(k.encode()).hexdigest(): t for t, k in api_keys.items()}
    spool = tmp_path_factory.mktemp("spool")
    return {
        "GEOLA_STORAGE_BACKEND": "s3",
        "GEOLA_S3_ENDPOINT_URL": seaweed.endpoint,
        "GEOLA_S3_BUCKET": f"geola-test-{tag}",
        "GEOLA_S3_ACCESS_KEY": seaweed.access_key,
        "GEOLA_S3_SECRET_KEY": seaweed.secret_key,
        "GEOLA_REDIS_URL": redis_url,
        "GEOLA_REDIS_PREFIX": redis_prefix,
        "GEOLA_QUEUE_GPU": f"gpu-{tag}",
        "GEOLA_QUEUE_CPU": f"cpu-{tag}",
        "GEOLA_API_KEYS": json.dumps(digests),
        "GEOLA_MAX_UPLOAD_BYTES": str(4 * 1024**2),
        "GEOLA_UPLOAD_PART_BYTES": str(5 * 1024**2),
        "GEOLA_DEFAULT_RESOLUTION": "64",
        "GEOLA_DEVICE": "cpu",
        "GEOLA_HEARTBEAT_TTL_S": "3",
        "GEOLA_RECOVERY_INTERVAL_S": "1",
        "GEOLA_RATE_LIMIT_RPS": "500",  # limits are tested by tests/service/test_limits.py
        "GEOLA_RATE_LIMIT_BURST": "1000",
        "GEOLA_PROGRESS_WRITE_INTERVAL_S": "0.5",
        "GEOLA_VISIBILITY_TIMEOUT_S": "7200",
        "GEOLA_JOB_TIME_LIMIT_S": "900",
        "GEOLA_METRICS_MAX_POINTS": "20000",
        "GEOLA_GT_METRIC_SAMPLES": "20000",
        "GEOLA_TEMP_DIR": str(spool),
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "PYTHONUNBUFFERED": "1",
    }


class WorkerProcess:
    """A real Celery worker subprocess that tests may SIGKILL and restart."""

    def __init__(self, env: dict[str, str], log: Path) -> None:
        self.env, self.log = env, log
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self) -> None:
        from service.stack import start_worker

        self.starts += 1
        queues = [self.env["GEOLA_QUEUE_GPU"], self.env["GEOLA_QUEUE_CPU"]]
        self.proc = start_worker(
            self.env, queues=queues, name=f"test{self.starts}@%h", log=self.log
        )

    def kill(self) -> None:
        """SIGKILL the whole process group (main process and pool children)."""
        assert self.proc is not None
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        from service.stack import stop

        stop(self.proc, grace=15)


@pytest.fixture(scope="session")
def worker(service_env, tmp_path_factory) -> Iterator[WorkerProcess]:
    w = WorkerProcess(service_env, tmp_path_factory.mktemp("worker") / "worker.log")
    w.start()
    yield w
    w.stop()


@pytest.fixture(scope="session")
def api_url(service_env, tmp_path_factory) -> Iterator[str]:
    """The API over HTTP: uvicorn in a subprocess on a free port."""
    import httpx

    from service.stack import free_port, start_api, stop

    port = free_port()
    log = tmp_path_factory.mktemp("api") / "api.log"
    proc = start_api(service_env, port=port, log=log)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/healthz", timeout=2).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.2)
    yield url
    stop(proc, grace=10)


@pytest.fixture(scope="session")
def client(api_url, api_keys):
    """httpx client of tenant alpha."""
    import httpx

    with httpx.Client(base_url=api_url, headers={"X-API-Key": api_keys["alpha"]}, timeout=60) as c:
        yield c


@pytest.fixture(scope="session")
def other_client(api_url, api_keys):
    """httpx client of tenant beta."""
    import httpx

    with httpx.Client(base_url=api_url, headers={"X-API-Key": api_keys["beta"]}, timeout=60) as c:
        yield c


@pytest.fixture(scope="session")
def service_storage(service_env):
    """The S3 bucket the API and worker use, for tests that inspect objects directly."""
    from core.storage import S3Storage

    return S3Storage(
        bucket=service_env["GEOLA_S3_BUCKET"],
        endpoint_url=service_env["GEOLA_S3_ENDPOINT_URL"],
        access_key=service_env["GEOLA_S3_ACCESS_KEY"],
        secret_key=service_env["GEOLA_S3_SECRET_KEY"],
        create_bucket=True,
    )
