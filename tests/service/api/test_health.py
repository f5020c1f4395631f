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
