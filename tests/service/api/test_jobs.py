"""Jobs over HTTP with the real stack: upload, poll, download, validation errors, control."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
import trimesh

from pipeline.io import read_points
from tests.paths import MESHES, SCANS

from .helpers import sampled_mesh, submit, wait_for

pytestmark = pytest.mark.usefixtures("worker")


def _mesh(content: bytes, fmt: str) -> trimesh.Trimesh:
    return trimesh.load(io.BytesIO(content), file_type=fmt, force="mesh", process=False)


def test_scan_end_to_end(client):
    """A real LAS scan: 202, poll to success, download ply and obj that parse, report."""
    r = submit(
        client, SCANS / "laspy_simple.las", resolution=64, formats=["ply", "obj"], name="simple"
    )
    assert r.status_code == 202, r.text
    assert r.headers["location"] == f"/v1/jobs/{r.json()['id']}"
    job = r.json()
    assert (
        job["state"] == "queued"
        and job["input"]["format"] == "las"
        and job["input"]["points"] > 1000
    )
    assert job["timings"]["upload"] > 0
    job = wait_for(client, job["id"])
    assert job["state"] == "succeeded", job["error"]
    assert job["progress"] == 100.0 and job["started_at"] and job["finished_at"]
    for k in ("upload", "read", "patch", "udf", "extract", "total", "store", "wall"):
        assert job["timings"][k] >= 0, k
    counts = job["counts"]
    assert counts["faces"] > 0 and counts["vertices"] > 0 and counts["points_input"] > 1000
    assert counts["queries_evaluated"] > 0
    q = job["metrics"]
    assert q["mesh"]["faces"] == counts["faces"]
    d = q["input_to_mesh"]
    # the mesh lies within a few grid cells of the input (measured: p95 = 1.2 cells)
    pts = read_points(SCANS / "laspy_simple.las").points
    cell = np.ptp(pts, axis=0).max() / (64 - 1)
    assert 0 <= d["mean"] <= d["p95"] <= d["max"] and d["p95"] < 3 * cell
    names = sorted(a["name"] for a in job["artifacts"] if a["kind"] in ("mesh", "report"))
    assert names == ["mesh.obj", "mesh.ply", "report.json"]
    for fmt in ("ply", "obj"):
        r = client.get(f"/v1/jobs/{job['id']}/mesh", params={"format": fmt})
        assert r.status_code == 200
        assert int(r.headers["content-length"]) == len(r.content)
        mesh = _mesh(r.content, fmt)
        assert len(mesh.faces) == counts["faces"]
        assert np.isfinite(mesh.vertices).all()
    assert client.get(f"/v1/jobs/{job['id']}/mesh", params={"format": "glb"}).status_code == 404
    report = client.get(f"/v1/jobs/{job['id']}/report").json()
    assert report["counts"]["faces"] == counts["faces"] and report["job"]["id"] == job["id"]


def test_sampled_mesh_with_gt(client, tmp_path):
    """Points sampled on a GT mesh plus the mesh: CD/F1/NC land in the metrics."""
    cloud = sampled_mesh(MESHES / "fandisk.obj", tmp_path / "fandisk.npy")
    r = submit(client, cloud, gt=MESHES / "fandisk.obj", resolution=64, tags=["gt"])
    assert r.status_code == 202, r.text
    assert r.json()["gt"]["filename"] == "fandisk.obj"
    job = wait_for(client, r.json()["id"])
    assert job["state"] == "succeeded", job["error"]
    gt = job["metrics"]["gt"]
    assert set(gt) >= {"cd", "cd_l2", "f1_0.005", "f1_0.01", "nc", "failed"}
    # measured at resolution 64 (EVAL.md frame, 20k samples): CD 0.81, F1@0.01 0.73, NC 0.82;
    # the bounds catch a broken frame or an empty mesh (CD inf, F1 0), not small regressions
    assert not gt["failed"] and 0 < gt["cd"] < 2.0 and gt["f1_0.01"] > 0.4 and gt["nc"] > 0.6
    d = job["metrics"]["input_to_mesh"]
    assert d["p95"] < 3 * 5.25 / 63  # 3 grid cells of the shape's extent


@pytest.mark.parametrize(
    ("name", "content", "reason"),
    [
        ("empty.las", b"", "empty"),
        ("notes.laz", b"1.0 2.0 3.0\n" * 50, "notes.laz"),
        ("truncated.las", None, "truncated.las"),
        ("garbage.bin.xyz", b"\x00\xff" * 100, "garbage"),
    ],
)
def test_bad_files_422(client, name, content, reason):
    if content is None:
        data = (SCANS / "laspy_simple.las").read_bytes()
        content = data[: len(data) // 3]
    before = client.get("/v1/jobs", params={"limit": 200}).json()["items"]
    r = client.post("/v1/jobs", files={"file": (name, content)})
    assert r.status_code == 422, r.text
    assert reason in r.json()["detail"]
    after = client.get("/v1/jobs", params={"limit": 200}).json()["items"]
    assert len(after) == len(before)  # nothing was queued


def test_bad_options_and_form_422(client):
    scan = SCANS / "laspy_simple.las"
    assert submit(client, scan, mode="fast").status_code == 422
    assert submit(client, scan, resolution=4).status_code == 422
    assert submit(client, scan, formats=["stl"]).status_code == 422
    r = client.post("/v1/jobs", data={"mode": "adaptive"}, files={"other": ("x", b"1")})
    assert r.status_code == 422
    r = client.post("/v1/jobs", json={"file": "x"})
    assert r.status_code == 422 and "multipart" in r.json()["detail"]


def test_oversize_413(client):
    """The test stack caps uploads at 4 MiB: both the declared length and the running count."""
    big = np.random.default_rng(0).random((200_000, 3)).astype(np.float64)
    buf = io.BytesIO()
    np.save(buf, big)
    r = client.post("/v1/jobs", files={"file": ("big.npy", buf.getvalue())})
    assert r.status_code == 413 and "limit" in r.json()["detail"]

    def chunked():  # no Content-Length: only the running count can stop it
        boundary = b"--xyz"
        yield (
            boundary + b'\r\nContent-Disposition: form-data; name="file"; filename="s.npy"\r\n\r\n'
        )
        for _ in range(6):
            yield b"\0" * (1024**2)
        yield b"\r\n" + boundary + b"--\r\n"

    r = client.post(
        "/v1/jobs", content=chunked(), headers={"Content-Type": "multipart/form-data; boundary=xyz"}
    )
    assert r.status_code == 413


def test_list_pagination_and_filters(client):
    ids = []
    for i in range(3):
        r = submit(client, SCANS / "laspy_simple.las", tags=["page"], name=f"p{i}", resolution=64)
        assert r.status_code == 202
        ids.append(r.json()["id"])
    seen, cursor = [], None
    while True:
        params = {"tag": "page", "limit": 2} | ({"cursor": cursor} if cursor else {})
        body = client.get("/v1/jobs", params=params).json()
        seen += [j["id"] for j in body["items"]]
        cursor = body["next_cursor"]
        if cursor is None:
            break
    assert seen == ids[::-1]  # newest first, each once
    assert [j["name"] for j in client.get("/v1/jobs", params={"name": "p1"}).json()["items"]] == [
        "p1"
    ]
    assert client.get("/v1/jobs", params={"state": "bogus"}).status_code == 422
    for job_id in ids:
        wait_for(client, job_id)


def test_cancel_running_job(client):
    """A larger job is cancelled while running and stops within seconds, leaving no mesh."""
    r = submit(client, SCANS / "laspy_autzen_trim.laz", resolution=256)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    wait_for(client, job_id, {"running", "succeeded", "failed"}, poll=0.1)
    time.sleep(0.5)
    t0 = time.monotonic()
    r = client.post(f"/v1/jobs/{job_id}/cancel")
    assert r.status_code == 202, r.text
    job = wait_for(client, job_id, timeout=30, poll=0.1)
    assert job["state"] == "cancelled", job
    assert time.monotonic() - t0 < 10
    assert not [a for a in job["artifacts"] if a["kind"] == "mesh"]
    assert client.get(f"/v1/jobs/{job_id}/mesh").status_code == 409
    # cancelling a finished job is a conflict only when it did not end by cancel
    assert client.post(f"/v1/jobs/{job_id}/cancel").status_code == 202
    # retry brings it back to the queue
    r = client.post(f"/v1/jobs/{job_id}/retry")
    assert r.status_code == 202 and r.json()["state"] == "queued"
    client.post(f"/v1/jobs/{job_id}/cancel")
    wait_for(client, job_id, timeout=60)


def test_delete_removes_everything(client, service_storage):
    r = submit(client, SCANS / "laspy_simple.las", resolution=64)
    job = wait_for(client, r.json()["id"])
    assert job["state"] == "succeeded"
    prefix = f"jobs/alpha/{job['id']}/"
    # input, job.json, mesh.ply, report.json, preview/points.ply (the viewer's overlay)
    assert len(list(service_storage.list(prefix))) == 5
    assert client.post(f"/v1/jobs/{job['id']}/retry").status_code == 409
    assert client.delete(f"/v1/jobs/{job['id']}").status_code == 204
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 404
    assert client.delete(f"/v1/jobs/{job['id']}").status_code == 404
    assert list(service_storage.list(prefix)) == []


def test_tiled_job_over_http(client):
    """voxel=auto routes the job through worker/tiled.py: tiles fan out and merge."""
    r = submit(client, SCANS / "laspy_simple.las", resolution=96, voxel="auto")
    assert r.status_code == 202, r.text
    assert r.json()["options"]["voxel"] == "auto"
    job = wait_for(client, r.json()["id"])
    assert job["state"] == "succeeded", job["error"]
    assert (
        job["counts"]["tiles_total"] >= 1
        and job["counts"]["tiles_done"] == job["counts"]["tiles_total"]
    )
    mesh = client.get(f"/v1/jobs/{job['id']}/mesh")
    assert mesh.status_code == 200 and len(mesh.content) > 100
    assert submit(client, SCANS / "laspy_simple.las", voxel="-1").status_code == 422
