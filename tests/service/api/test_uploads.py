"""Presigned multipart upload: parts PUT straight to S3, complete validates and queues (idempotent)."""

from __future__ import annotations

import httpx
import pytest

from tests.paths import SCANS

from .helpers import wait_for

pytestmark = pytest.mark.usefixtures("worker")


def _upload(client, data: bytes, filename: str, **extra) -> str:
    r = client.post(
        "/v1/uploads", json={"filename": filename, "size": len(data), "resolution": 64, **extra}
    )
    assert r.status_code == 201, r.text
    up = r.json()
    assert up["parts"] and all(p["url"].startswith("http://127.0.0.1:") for p in up["parts"])
    size = up["part_size"]
    for p in up["parts"]:
        i = p["part_number"] - 1
        r = httpx.put(p["url"], content=data[i * size : (i + 1) * size])  # no API key: presigned
        assert r.status_code == 200, r.text
    return up["upload_id"]


def test_presigned_upload_to_success(client):
    data = (SCANS / "laspy_fullwave.laz").read_bytes()
    upload_id = _upload(client, data, "fullwave.laz", name="presigned")
    r = client.post(f"/v1/uploads/{upload_id}/complete")
    assert r.status_code == 202, r.text
    job = r.json()
    assert (
        job["id"] == upload_id
        and job["input"]["format"] == "laz"
        and job["input"]["bytes"] == len(data)
    )
    again = client.post(f"/v1/uploads/{upload_id}/complete")
    assert again.status_code == 200 and again.json()["id"] == upload_id  # harmless twice
    job = wait_for(client, upload_id)
    assert job["state"] == "succeeded", job["error"]
    assert client.get(f"/v1/jobs/{upload_id}/mesh").status_code == 200
    listed = client.get("/v1/jobs", params={"name": "presigned"}).json()["items"]
    assert [j["id"] for j in listed] == [upload_id]  # one job, not two


def test_presigned_bad_content_422_and_oversize_413(client, other_client):
    upload_id = _upload(client, b"hello world\n" * 10, "fake.las")
    r = client.post(f"/v1/uploads/{upload_id}/complete")
    assert r.status_code == 422 and "fake.las" in r.json()["detail"]
    assert client.post(f"/v1/uploads/{upload_id}/complete").status_code == 422  # stays rejected
    assert client.get(f"/v1/jobs/{upload_id}").status_code == 404
    r = client.post("/v1/uploads", json={"filename": "big.las", "size": 10**10})
    assert r.status_code == 413
    # another tenant cannot complete my upload
    other = client.post("/v1/uploads", json={"filename": "x.las", "size": 10}).json()["upload_id"]
    assert other_client.post(f"/v1/uploads/{other}/complete").status_code == 404
    # completing without parts is a clear error
    assert client.post(f"/v1/uploads/{other}/complete").status_code == 422
