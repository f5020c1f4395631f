"""Hostile and degenerate input over HTTP, and a degraded result, with the real stack
(API, Celery worker, Redis, SeaweedFS); the files are made here."""

from __future__ import annotations

import io

import numpy as np
import pytest
import trimesh

from tests.paths import SCANS

from .helpers import submit, wait_for

pytestmark = pytest.mark.usefixtures("worker")


def _npy(pts) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(pts, dtype=np.float64))
    return buf.getvalue()


def _count(client) -> int:
    return len(client.get("/v1/jobs", params={"limit": 200}).json()["items"])


@pytest.mark.parametrize(
    ("name", "body", "reason"),
    [
        ("one.npy", _npy(np.zeros((1, 3))), "identical"),
        ("three.npy", _npy(np.random.default_rng(0).random((3, 3))), "at least 10"),
        ("same.npy", _npy(np.full((5000, 3), 2.5)), "identical"),
        (
            "short.ply",
            (
                "ply\nformat ascii 1.0\nelement vertex 5000\nproperty float x\n"
                "property float y\nproperty float z\nend_header\n"
                + "".join(f"{i} {i % 7} {i % 3}\n" for i in range(1000))
            ).encode(),
            "truncated",
        ),
    ],
)
def test_degenerate_and_truncated_uploads_are_422(client, name, body, reason):
    before = _count(client)
    r = client.post("/v1/jobs", files={"file": (name, body)})
    assert r.status_code == 422, r.text
    assert reason in r.json()["detail"] and name in r.json()["detail"]
    assert _count(client) == before


def test_forged_las_count_is_a_fast_422(client, tmp_path):
    import time

    from tests.service.test_validation import _forged_las

    p = _forged_las(tmp_path, 150_000_000)
    t0 = time.perf_counter()
    r = client.post("/v1/jobs", files={"file": ("forged.las", p.read_bytes())})
    assert r.status_code == 422 and "points" in r.json()["detail"]
    assert time.perf_counter() - t0 < 3


def test_zero_area_gt_mesh_is_422(client, tmp_path):
    gt = tmp_path / "flat.obj"
    trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], process=False).export(gt)
    r = submit(client, SCANS / "laspy_simple.las", gt=gt, resolution=64)
    assert r.status_code == 422 and "zero area" in r.json()["detail"]


def test_degraded_result_end_to_end(client):
    """Uniform noise in a cube at resolution 32: the real pipeline meshes it badly; the
    job ends degraded with the reasons, its mesh downloadable, its state filterable."""
    body = _npy(np.random.default_rng(0).uniform(0, 1, (3000, 3)))
    r = client.post(
        "/v1/jobs", files={"file": ("noise.npy", body)}, data={"resolution": "32", "tags": "noise"}
    )
    assert r.status_code == 202, r.text
    job = wait_for(client, r.json()["id"], {"succeeded", "degraded", "failed", "cancelled"})
    assert job["state"] == "degraded", job
    assert job["warnings"] and "input points" in job["warnings"][0]
    assert job["error"].startswith("degraded result: ")
    assert job["metrics"]["self_check"]["status"] == "degraded"
    mesh = client.get(f"/v1/jobs/{job['id']}/mesh")
    assert mesh.status_code == 200 and len(mesh.content) > 100
    assert client.get(f"/v1/jobs/{job['id']}/report").json()["self_check"]["status"] == "degraded"
    ids = [j["id"] for j in client.get("/v1/jobs", params={"state": "degraded"}).json()["items"]]
    assert job["id"] in ids
    z = client.post("/v1/downloads", json={"ids": [job["id"]]})
    assert z.status_code == 200 and z.headers["content-type"] == "application/zip"
    r = client.post(f"/v1/jobs/{job['id']}/retry")
    assert r.status_code == 202 and r.json()["state"] == "queued" and r.json()["warnings"] == []
    wait_for(client, job["id"], {"degraded", "failed"})
