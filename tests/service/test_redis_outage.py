"""Redis killed mid-job and restarted empty, with a real worker, API and SeaweedFS.

The stack here has its own redis-server on a free port (killing it disturbs no
one else). While Redis is down: reads answer from storage, every route that
needs Redis answers 503 with Retry-After and creates nothing. After it comes
back empty: the running job and the queued one (their messages and leases are
gone) are recovered from storage by the worker's reaper and finish.
"""

from __future__ import annotations

import os
import signal
import time

import httpx
import pytest

from tests.paths import SCANS

from .api.helpers import submit, wait_for

DONE = {"succeeded", "degraded", "failed", "cancelled"}


@pytest.fixture
def stack(service_env, tmp_path, api_keys):
    from service.stack import ensure_redis, free_port, start_api, start_worker, stop

    port = free_port()
    url = f"redis://127.0.0.1:{port}/0"
    env = dict(service_env, GEOLA_REDIS_URL=url)
    env["GEOLA_QUEUE_GPU"] += "-outage"
    env["GEOLA_QUEUE_CPU"] += "-outage"
    procs = {"redis": ensure_redis(url)}
    procs["worker"] = start_worker(
        env,
        queues=[env["GEOLA_QUEUE_GPU"], env["GEOLA_QUEUE_CPU"]],
        name="outage@%h",
        log=tmp_path / "worker.log",
    )
    api_port = free_port()
    procs["api"] = start_api(env, port=api_port, log=tmp_path / "api.log")
    client = httpx.Client(
        base_url=f"http://127.0.0.1:{api_port}",
        headers={"X-API-Key": api_keys["alpha"]},
        timeout=30,
    )
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            if client.get("/healthz").status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.2)

    def restart_redis():
        procs["redis"] = ensure_redis(url)

    yield client, procs, restart_redis
    client.close()
    for name in ("api", "worker", "redis"):
        stop(procs[name], grace=10)


def test_redis_killed_mid_job_then_back_empty(stack):
    client, procs, restart_redis = stack
    r = submit(client, SCANS / "laspy_autzen_trim.laz", resolution=128)
    assert r.status_code == 202, r.text
    running = r.json()["id"]
    queued = submit(client, SCANS / "laspy_simple.las", resolution=64).json()["id"]
    wait_for(client, running, {"running"} | DONE, poll=0.1, timeout=60)
    before = len(client.get("/v1/jobs", params={"limit": 200}).json()["items"])

    os.killpg(procs["redis"].pid, signal.SIGKILL)
    procs["redis"].wait(5)
    assert client.get(f"/v1/jobs/{running}").status_code == 200  # reads come from storage
    t0 = time.monotonic()
    r = submit(client, SCANS / "laspy_simple.las", resolution=64)
    assert r.status_code == 503 and int(r.headers["retry-after"]) > 0, r.text
    assert r.json()["error"] == "unavailable"
    assert time.monotonic() - t0 < 10
    for method, path in [
        ("POST", f"/v1/jobs/{running}/cancel"),
        ("POST", f"/v1/jobs/{queued}/retry"),
        ("DELETE", f"/v1/jobs/{queued}"),
    ]:
        r = client.request(method, path)
        assert r.status_code == 503 and "retry-after" in r.headers, (method, path, r.text)
        assert set(r.json()) == {"error", "detail"}
    assert len(client.get("/v1/jobs", params={"limit": 200}).json()["items"]) == before
    r = client.get("/readyz")
    assert r.status_code == 503 and not r.json()["broker"]["ok"]

    time.sleep(1.0)
    restart_redis()  # empty: no queues, no leases, no reaper list
    back = time.monotonic()
    for job_id in (running, queued):
        job = wait_for(client, job_id, DONE, timeout=180)
        assert job["state"] in ("succeeded", "degraded"), job
    assert time.monotonic() - back < 180
    assert client.get(f"/v1/jobs/{running}").json()["attempts"] >= 1
