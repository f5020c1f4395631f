"""SeaweedFS frozen with SIGSTOP: /readyz says so within 2 s, polls still answer, all recovers.

Its own ``weed mini`` (freezing the session's would stall other tests), a real
API subprocess and Redis; no worker, so the job stays queued (and its record
copy in Redis serves the poll).
"""

from __future__ import annotations

import os
import secrets
import signal
import time

import httpx

from tests.paths import SCANS

from .api.helpers import submit


def test_seaweed_sigstop_then_sigcont(service_env, api_keys, tmp_path):
    from service.stack import free_port, start_api, start_seaweed, stop

    sw = start_seaweed(tmp_path / "sw", access_key="f" + secrets.token_hex(4),
                       secret_key=secrets.token_hex(16))  # fmt: skip
    env = dict(service_env, GEOLA_S3_ENDPOINT_URL=sw.endpoint, GEOLA_S3_ACCESS_KEY=sw.access_key,
               GEOLA_S3_SECRET_KEY=sw.secret_key, GEOLA_TEMP_DIR=str(tmp_path / "t"))  # fmt: skip
    env["GEOLA_QUEUE_GPU"] += "-frozen"  # nobody consumes these: the job stays queued
    env["GEOLA_QUEUE_CPU"] += "-frozen"
    port = free_port()
    api = start_api(env, port=port, log=tmp_path / "api.log")
    frozen = False
    try:
        c = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30,
                         headers={"X-API-Key": api_keys["alpha"]})  # fmt: skip
        r = submit(c, SCANS / "laspy_simple.las", resolution=64)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        assert c.get(f"/v1/jobs/{job_id}").json()["state"] == "queued"

        os.killpg(sw.proc.pid, signal.SIGSTOP)
        frozen = True
        t0 = time.monotonic()
        r = c.get("/readyz")
        assert time.monotonic() - t0 < 2.0 and r.status_code == 503
        assert not r.json()["storage"]["ok"]
        t0 = time.monotonic()
        r = c.get(f"/v1/jobs/{job_id}")  # from the record's copy in Redis
        assert time.monotonic() - t0 < 3.0, "poll hung on frozen storage"
        assert r.status_code == 200 and r.json()["state"] == "queued", r.text
        # a job without a copy must read storage: 503 with Retry-After after the API's
        # short S3 timeouts (2 attempts, 3 s reads: about 9 s measured), never a hang
        from core.live import Live

        live = Live.from_settings(type("S", (), {"redis_url": env["GEOLA_REDIS_URL"],
                                                 "redis_prefix": env["GEOLA_REDIS_PREFIX"]}))  # fmt: skip
        live.drop_record("alpha", job_id)
        t0 = time.monotonic()
        r = c.get(f"/v1/jobs/{job_id}")
        assert time.monotonic() - t0 < 12.0, "poll of an uncopied job hung on frozen storage"
        assert r.status_code == 503 and "Retry-After" in r.headers, r.text

        os.killpg(sw.proc.pid, signal.SIGCONT)
        frozen = False
        deadline = time.monotonic() + 20
        while c.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, "readyz did not recover"
            time.sleep(0.3)
        assert c.get("/v1/jobs/fe5d0000000000000000").status_code == 404
        r = submit(c, SCANS / "laspy_simple.las", resolution=64)
        assert r.status_code == 202, r.text
        c.close()
    finally:
        if frozen:
            os.killpg(sw.proc.pid, signal.SIGCONT)
        stop(api, grace=5)
        sw.stop()
