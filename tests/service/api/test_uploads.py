"""Presigned multipart upload: parts PUT straight to S3, complete validates and queues (idempotent)."""

from __future__ import annotations

import httpx
import pytest

from tests.paths import SCANS

from .helpers import wait_for

pytestmark = pytest.mark.usefixtures("worker")


def _upload(client, data: bytes, filename: str, **extra) -> str:
    body = {"filename": filename, "size": len(data), "resolution": 64, **extra}
    r = client.post("/v1/uploads", json=body)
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


def test_presigned_tiled_scan_returns_merged_mesh_and_tile_report(client, tmp_path):
    """A real aerial LiDAR tile (Autzen, 110k points over 1.2 x 0.6 km) through the
    presigned upload as a tiled job: one task per tile, merged mesh in the scan's
    coordinates, the per-tile report, and each tile's mesh downloadable."""
    import json

    import numpy as np
    import trimesh

    from pipeline.io import read_points

    src = SCANS / "laspy_autzen_trim.laz"
    data = src.read_bytes()
    # resolution 96 per tile: at 64 the overlap leaves too small a core
    upload_id = _upload(
        client,
        data,
        "autzen.laz",
        name="tiled-presigned",
        voxel=8.0,
        tile_meshes=True,
        resolution=96,
    )
    r = client.post(f"/v1/uploads/{upload_id}/complete")
    assert r.status_code == 202, r.text
    assert r.json()["options"]["voxel"] == 8.0
    job = wait_for(client, upload_id, timeout=600)
    assert job["state"] == "succeeded", job["error"]
    total = job["counts"]["tiles_total"]
    assert total >= 4 and job["counts"]["tiles_done"] == total

    report = client.get(f"/v1/jobs/{upload_id}/report").json()
    assert report["job"]["tiled"] is True and len(report["tiles"]) == total
    for t in report["tiles"]:
        assert t["seconds"] > 0 and t["attempts"] >= 1 and "n_points" in t
    assert sum(t["n_points"] for t in report["tiles"]) >= 110_000  # overlap counts twice
    assert report["merge"]["seam_boundary_edges"] == job["counts"]["seam_boundary_edges"]

    mesh = client.get(f"/v1/jobs/{upload_id}/mesh", params={"redirect": False})
    assert mesh.status_code == 200
    (tmp_path / "merged.ply").write_bytes(mesh.content)
    merged = trimesh.load(tmp_path / "merged.ply", process=False)
    assert len(merged.faces) == job["counts"]["faces"] > 1000
    cloud = read_points(src)
    lo = cloud.points.min(0) + cloud.offset
    hi = cloud.points.max(0) + cloud.offset
    assert (merged.vertices >= lo - 16.0).all() and (merged.vertices <= hi + 16.0).all()

    tiles = [a for a in job["artifacts"] if a["name"].startswith("tile_meshes/")]
    index = next(a for a in tiles if a["name"].endswith(".json"))
    got = client.get(index["url"], params={"redirect": False})
    assert got.status_code == 200
    listed = json.loads(got.content)
    assert listed and len([a for a in tiles if a["name"].endswith(".ply")]) >= 1
    one = next(a for a in tiles if a["name"].endswith(".ply"))
    r = client.get(one["url"], params={"redirect": False})
    assert r.status_code == 200 and int(r.headers["content-length"]) == one["bytes"]
    tile_mesh = trimesh.load(trimesh.util.wrap_as_stream(r.content), file_type="ply")
    assert np.isfinite(tile_mesh.vertices).all()
    missing = client.get(f"/v1/jobs/{upload_id}/artifacts/nope.ply")
    assert missing.status_code == 404 and "outputs" in missing.json()["detail"]
