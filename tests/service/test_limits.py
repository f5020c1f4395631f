"""Quotas, rate limits, retention and request ids against a real API (its own uvicorn
subprocess, bucket, Redis prefix and queues that no worker consumes, so jobs stay queued),
and the worker's logs of a job carrying the request id (the session's worker)."""

from __future__ import annotations

import hashlib
import json
import secrets
import time

import httpx
import pytest

from core import quotas
from tests.paths import SCANS

from .api.helpers import submit

SCAN = SCANS / "pcl_lamppost.pcd"
TENANTS = {
    "rl": {"rate_limit_rps": 2, "rate_limit_burst": 3},
    "cc": {"max_concurrent_jobs": 2},
    "bq": {"max_daily_upload_bytes": int(SCAN.stat().st_size * 1.5) + 4096},
    "rt": {"retention_s": 2},
}


@pytest.fixture(scope="module")
def limited(service_env, tmp_path_factory):
    """(url, {tenant: httpx client}, env, api log path)."""
    from service.stack import free_port, start_api, stop, wait_until

    tag = secrets.token_hex(3)
    keys = {t: f"gk_lim_{t}_{secrets.token_hex(6)}" for t in TENANTS}
    env = {
        **service_env,
        "GEOLA_S3_BUCKET": f"geola-lim-{tag}",
        "GEOLA_REDIS_PREFIX": service_env["GEOLA_REDIS_PREFIX"] + f"lim{tag}:",
        "GEOLA_QUEUE_GPU": f"nobody-gpu-{tag}",
        "GEOLA_QUEUE_CPU": f"nobody-cpu-{tag}",
        "GEOLA_API_KEYS": json.dumps({hashlib.sha256(k.encode()).hexdigest(): t for t, k in keys.items()}),
        "GEOLA_TENANT_LIMITS": json.dumps(TENANTS),
        "GEOLA_RATE_LIMIT_RPS": "1000",
        "GEOLA_RATE_LIMIT_BURST": "1000",
    }  # fmt: skip
    port = free_port()
    log = tmp_path_factory.mktemp("api-limits") / "api.log"
    proc = start_api(env, port=port, log=log)
    url = f"http://127.0.0.1:{port}"
    wait_until(lambda: _healthy(url), timeout=30, what="API (limits)", proc=proc)
    clients = {
        t: httpx.Client(base_url=url, headers={"X-API-Key": k}, timeout=60) for t, k in keys.items()
    }
    yield url, clients, env, log
    for c in clients.values():
        c.close()
    stop(proc, grace=10)


def _healthy(url: str) -> bool:
    try:
        return httpx.get(url + "/healthz", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def _too_many(r: httpx.Response, code: str) -> int:
    assert r.status_code == 429, r.text
    assert r.json()["error"] == code and r.json()["detail"]
    return int(r.headers["Retry-After"])


def test_rate_limit_token_bucket(limited):
    _, clients, _, _ = limited
    c = clients["rl"]
    codes = [c.get("/v1/jobs", params={"limit": 1}).status_code for _ in range(6)]
    assert codes[:3] == [200, 200, 200] and 429 in codes[3:], codes
    r = c.get("/v1/jobs")
    if r.status_code == 200:
        r = c.get("/v1/jobs")
    assert 1 <= _too_many(r, "rate_limited") <= 1
    time.sleep(1.1)  # 2 tokens/s back
    assert c.get("/v1/jobs").status_code == 200
    assert clients["cc"].get("/v1/jobs").status_code == 200  # other tenants unaffected


def test_concurrent_jobs_quota(limited):
    _, clients, _, _ = limited
    c = clients["cc"]
    ids = []
    for _ in range(2):
        r = submit(c, SCAN, resolution=64)
        assert r.status_code == 202, r.text
        ids.append(r.json()["id"])
    r = submit(c, SCAN, resolution=64)
    assert _too_many(r, "quota_exceeded") == 10
    assert "2 unfinished jobs" in r.json()["detail"]
    assert c.post(f"/v1/jobs/{ids[0]}/cancel").json()["state"] == "cancelled"
    r = submit(c, SCAN, resolution=64)  # a slot is free again
    assert r.status_code == 202, r.text
    assert c.post(f"/v1/jobs/{ids[0]}/retry").status_code == 429  # retry needs a slot too


def test_daily_bytes_quota(limited):
    _, clients, _, _ = limited
    c = clients["bq"]
    assert submit(c, SCAN, resolution=64).status_code == 202
    r = submit(c, SCAN, resolution=64)
    wait = _too_many(r, "quota_exceeded")
    assert 0 < wait <= 86401 and "daily quota" in r.json()["detail"]
    assert c.get("/v1/jobs").status_code == 200  # reads are not counted


def test_retention_sweeps_expired_jobs(limited):
    from core.config import Settings
    from core.jobs import JobStore, parse_time
    from core.live import Live
    from core.storage import make_storage
    from worker.retention import Sweeper

    _, clients, env, _ = limited
    c = clients["rt"]
    r = submit(c, SCAN, resolution=64)
    assert r.status_code == 202, r.text
    job = r.json()
    assert parse_time(job["expires_at"]) - parse_time(job["created_at"]) == pytest.approx(
        2, abs=0.01
    )
    keep = submit(c, SCAN, resolution=64).json()  # stays queued: never swept
    assert c.post(f"/v1/jobs/{job['id']}/cancel").json()["state"] == "cancelled"
    settings = Settings(**{k[6:].lower(): v for k, v in env.items() if k.startswith("GEOLA_")})
    settings = settings.model_copy(update={"retention_sweep_interval_s": 0.2})
    storage = make_storage(settings)
    live = Live.from_settings(settings)
    store, sweeper = JobStore(storage, live), Sweeper(settings)
    assert list(storage.list(f"jobs/rt/{job['id']}/"))
    deadline = time.monotonic() + 10
    gone: list[str] = []
    while job["id"] not in gone and time.monotonic() < deadline:
        gone += sweeper.maybe_run(store, live) or []
        time.sleep(0.25)
    assert job["id"] in gone and keep["id"] not in gone
    assert c.get(f"/v1/jobs/{job['id']}").status_code == 404
    assert not list(storage.list(f"jobs/rt/{job['id']}/"))
    assert job["id"] not in quotas.active_ids(live, "rt")
    assert c.get(f"/v1/jobs/{keep['id']}").json()["state"] == "queued"


def test_request_id_in_api_logs(limited):
    url, clients, _, log = limited
    r = clients["cc"].get("/v1/jobs", headers={"X-Request-ID": "req-api-123"})
    assert r.headers["X-Request-ID"] == "req-api-123"
    generated = httpx.get(url + "/healthz").headers["X-Request-ID"]
    assert len(generated) == 32
    bad = httpx.get(url + "/healthz", headers={"X-Request-ID": "a b;c"}).headers["X-Request-ID"]
    assert bad != "a b;c" and len(bad) == 32
    time.sleep(0.3)
    lines = [json.loads(x) for x in log.read_text().splitlines() if x.startswith("{")]
    access = [
        x for x in lines if x["logger"] == "uvicorn.access" and x["request_id"] == "req-api-123"
    ]
    assert access and "/v1/jobs" in access[0]["message"] and access[0]["tenant"] == "cc"
    assert set(access[0]) >= {
        "time",
        "level",
        "logger",
        "message",
        "request_id",
        "job_id",
        "tenant",
    }


def test_request_id_reaches_the_worker_logs(client, worker):
    from .api.helpers import wait_for

    rid = "req-" + secrets.token_hex(6)
    files = {"file": (SCAN.name, SCAN.read_bytes())}
    r = client.post(
        "/v1/jobs", files=files, data={"resolution": "64"}, headers={"X-Request-ID": rid}
    )
    assert r.status_code == 202 and r.headers["X-Request-ID"] == rid
    job_id = r.json()["id"]
    wait_for(client, job_id, timeout=120)
    time.sleep(0.5)
    lines = []
    for x in worker.log.read_text(errors="replace").splitlines():
        try:
            lines.append(json.loads(x))
        except ValueError:
            continue
    mine = [x for x in lines if x.get("job_id") == job_id]
    assert mine, f"no JSON log line of job {job_id} in {worker.log}"
    assert all(x["request_id"] == rid and x["tenant"] == "alpha" for x in mine), mine
    assert any(job_id in x["message"] for x in mine)
