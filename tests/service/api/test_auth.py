"""API keys: missing or wrong -> 401; another tenant's job -> 404 everywhere."""

from __future__ import annotations

import httpx

from tests.paths import SCANS

from .helpers import submit


def test_missing_and_wrong_key(api_url):
    r = httpx.get(api_url + "/v1/jobs")
    assert r.status_code == 401 and "missing" in r.json()["detail"]
    r = httpx.get(api_url + "/v1/jobs", headers={"X-API-Key": "gk_not_a_key"})
    assert r.status_code == 401 and "invalid" in r.json()["detail"]
    r = httpx.post(api_url + "/v1/jobs", files={"file": ("a.xyz", b"1 2 3\n")})
    assert r.status_code == 401


def test_other_tenant_sees_nothing(client, other_client):
    r = submit(client, SCANS / "laspy_simple.las", tags=["isolation"])
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    for method, path in [
        ("GET", f"/v1/jobs/{job_id}"),
        ("GET", f"/v1/jobs/{job_id}/mesh"),
        ("GET", f"/v1/jobs/{job_id}/report"),
        ("POST", f"/v1/jobs/{job_id}/cancel"),
        ("POST", f"/v1/jobs/{job_id}/retry"),
        ("DELETE", f"/v1/jobs/{job_id}"),
    ]:
        assert other_client.request(method, path).status_code == 404, (method, path)
    assert other_client.post("/v1/downloads", json={"ids": [job_id]}).status_code == 404
    listed = other_client.get("/v1/jobs", params={"tag": "isolation"}).json()["items"]
    assert job_id not in {j["id"] for j in listed}
    # the owner still has it
    assert client.get(f"/v1/jobs/{job_id}").status_code == 200
