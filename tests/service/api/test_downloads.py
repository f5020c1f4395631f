"""Bulk download: one streamed zip with every requested mesh and report, checked member by member."""

from __future__ import annotations

import io
import json
import zipfile

import httpx
import pytest
import trimesh

from tests.paths import SCANS

from .helpers import submit, wait_for

pytestmark = pytest.mark.usefixtures("worker")


@pytest.fixture(scope="module")
def finished(client):
    scans = ["laspy_simple.las", "pcl_lamppost.pcd", "geoudf_MGN.ply"]
    ids = [
        submit(client, SCANS / s, resolution=64, tags=["bulk"], formats=["ply", "glb"]).json()["id"]
        for s in scans
    ]
    jobs = [wait_for(client, i) for i in ids]
    # both end states hold a mesh and are zipped alike (the lamppost at grid 64
    # ends degraded with losf_lidar4: its pole is thinner than the cover there)
    assert all(j["state"] in ("succeeded", "degraded") for j in jobs), [j["error"] for j in jobs]
    assert all(j["counts"]["faces"] > 0 for j in jobs)
    return jobs


def _check_zip(content: bytes, jobs: list[dict], formats: list[str]) -> None:
    zf = zipfile.ZipFile(io.BytesIO(content))
    assert zf.testzip() is None  # every CRC checks
    expected = {f"{j['id']}/mesh.{f}" for j in jobs for f in formats} | {
        f"{j['id']}/report.json" for j in jobs
    }
    assert set(zf.namelist()) == expected
    for j in jobs:
        report = json.loads(zf.read(f"{j['id']}/report.json"))
        assert report["job"]["id"] == j["id"]
        for f in formats:
            mesh = trimesh.load(
                io.BytesIO(zf.read(f"{j['id']}/mesh.{f}")), file_type=f, force="mesh", process=False
            )
            assert len(mesh.faces) == j["counts"]["faces"]


def test_zip_by_ids(client, finished):
    r = client.post(
        "/v1/downloads", json={"ids": [j["id"] for j in finished], "formats": ["ply", "glb"]}
    )
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/zip"
    assert int(r.headers["content-length"]) == len(r.content)
    _check_zip(r.content, finished, ["ply", "glb"])


def test_zip_by_tag_streams(client, finished):
    with client.stream("POST", "/v1/downloads", json={"tag": "bulk"}) as r:
        assert r.status_code == 200
        chunks = list(r.iter_raw())
    content = b"".join(chunks)
    assert int(r.headers["content-length"]) == len(content)
    _check_zip(content, finished, ["ply"])


def test_zip_errors(client, finished):
    assert client.post("/v1/downloads", json={}).status_code == 422
    assert client.post("/v1/downloads", json={"ids": ["0" * 20]}).status_code == 404
    assert client.post("/v1/downloads", json={"tag": "no-such-tag"}).status_code == 404
    queued = submit(client, SCANS / "laspy_simple.las", resolution=64).json()["id"]
    r = client.post("/v1/downloads", json={"ids": [finished[0]["id"], queued]})
    assert r.status_code in (200, 409)  # 409 unless the job already finished
    wait_for(client, queued)


def test_mesh_redirect_to_presigned_url(client, finished):
    job = finished[0]
    r = client.get(f"/v1/jobs/{job['id']}/mesh", params={"redirect": "true"})
    assert r.status_code == 307
    url = r.headers["location"]
    assert url.startswith("http://127.0.0.1:") and "X-Amz-Signature" in url
    direct = httpx.get(url)  # no API key: the signature is the authorisation
    assert direct.status_code == 200
    assert direct.content == client.get(f"/v1/jobs/{job['id']}/mesh").content


def test_finished_jobs_survive_losing_redis(finished, service_env, api_keys):
    """A second API with an empty Redis namespace (as after losing Redis) still serves them."""
    from service.stack import free_port, start_api, stop

    port = free_port()
    env = service_env | {"GEOLA_REDIS_PREFIX": service_env["GEOLA_REDIS_PREFIX"] + "fresh:"}
    proc = start_api(env, port=port)
    try:
        with httpx.Client(
            base_url=f"http://127.0.0.1:{port}", headers={"X-API-Key": api_keys["alpha"]}
        ) as c:
            for j in finished:
                again = c.get(f"/v1/jobs/{j['id']}").json()
                assert again["state"] == j["state"] and again["counts"] == j["counts"]
                assert c.get(f"/v1/jobs/{j['id']}/mesh").status_code == 200
            listed = {x["id"] for x in c.get("/v1/jobs", params={"tag": "bulk"}).json()["items"]}
            assert {j["id"] for j in finished} <= listed
    finally:
        stop(proc)
