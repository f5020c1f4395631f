"""Client-side helpers for the HTTP tests: submit a scan, poll a job."""

from __future__ import annotations

import time
from pathlib import Path

import httpx
import numpy as np
import trimesh

TERMINAL = {"succeeded", "degraded", "failed", "cancelled"}


def submit(
    client: httpx.Client,
    path: Path,
    *,
    filename: str | None = None,
    gt: Path | None = None,
    **fields,
) -> httpx.Response:
    files = {"file": (filename or path.name, path.read_bytes())}
    if gt is not None:
        files["gt_mesh"] = (gt.name, gt.read_bytes())
    data = {k: (",".join(v) if isinstance(v, list | tuple) else str(v)) for k, v in fields.items()}
    return client.post("/v1/jobs", files=files, data=data)


def wait_for(
    client: httpx.Client, job_id: str, states=TERMINAL, *, timeout: float = 240.0, poll: float = 0.3
) -> dict:
    """Poll GET /v1/jobs/{id} until its state is in ``states``; returns the job."""
    deadline = time.monotonic() + timeout
    job = {}
    while time.monotonic() < deadline:
        r = client.get(f"/v1/jobs/{job_id}")
        assert r.status_code == 200, r.text
        job = r.json()
        if job["state"] in states:
            return job
        time.sleep(poll)
    raise AssertionError(
        f"job {job_id} still {job.get('state')} / {job.get('stage')} after {timeout} s"
    )


def sampled_mesh(mesh_path: Path, out: Path, *, n: int = 20_000, seed: int = 0) -> Path:
    """An .npy cloud sampled uniformly on a mesh (seeded), in the mesh's own frame."""
    mesh = trimesh.load(mesh_path, force="mesh", process=False)
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    np.save(out, np.asarray(pts, dtype=np.float64))
    return out
