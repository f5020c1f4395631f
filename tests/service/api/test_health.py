"""Health and readiness over HTTP; OpenAPI lists the API key scheme and the routes."""

from __future__ import annotations

import time

import httpx


def test_healthz_and_readyz(api_url, worker):
    assert httpx.get(api_url + "/healthz").json() == {"status": "ok"}
    deadline = time.monotonic() + 60
    while True:
        r = httpx.get(api_url + "/readyz", timeout=10)
        body = r.json()
        if body["workers"]["count"] >= 1 or time.monotonic() > deadline:
            break
        time.sleep(1)
    assert r.status_code == 200 and body["status"] == "ready"
    assert body["broker"]["ok"] and body["storage"]["ok"] and body["storage"]["backend"] == "s3"
    assert body["workers"]["count"] >= 1, body


def test_openapi(api_url):
    spec = httpx.get(api_url + "/openapi.json").json()
    assert "APIKeyHeader" in spec["components"]["securitySchemes"]
    for path in (
        "/v1/jobs",
        "/v1/jobs/{job_id}",
        "/v1/jobs/{job_id}/mesh",
        "/v1/uploads",
        "/v1/downloads",
    ):
        assert path in spec["paths"], path
    form = spec["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]["multipart/form-data"]
    assert "file" in form["schema"]["properties"]
    assert httpx.get(api_url + "/docs").status_code == 200


def test_broker_down(tmp_path, service_env, api_keys):
    """Redis unreachable: /readyz says so (503, within 2 s) and an upload is refused with
    503 + Retry-After before anything is stored (no record, no input)."""
    from service.stack import free_port, start_api, stop
    from tests.paths import SCANS

    env = service_env | {
        "GEOLA_STORAGE_BACKEND": "local",
        "GEOLA_STORAGE_DIR": str(tmp_path / "store"),
        "GEOLA_REDIS_URL": f"redis://127.0.0.1:{free_port()}/0",
    }
    port = free_port()
    proc = start_api(env, port=port)
    try:
        url = f"http://127.0.0.1:{port}"
        t0 = time.monotonic()
        r = httpx.get(url + "/readyz", timeout=30)
        assert time.monotonic() - t0 < 2.0
        assert r.status_code == 503 and not r.json()["broker"]["ok"] and r.json()["storage"]["ok"]
        scan = SCANS / "laspy_simple.las"
        r = httpx.post(
            url + "/v1/jobs",
            headers={"X-API-Key": api_keys["alpha"]},
            files={"file": (scan.name, scan.read_bytes())},
            timeout=60,
        )
        assert r.status_code == 503 and "queue" in r.json()["detail"], r.text
        assert r.json()["error"] == "unavailable" and int(r.headers["retry-after"]) > 0
        assert not list((tmp_path / "store").glob("jobs/alpha/*"))
    finally:
        stop(proc)
