"""The Celery task under a real worker: SIGKILL mid-job, restart, the job finishes once."""

from __future__ import annotations

import time

from tests.paths import SCANS
from tests.service.api.helpers import submit, wait_for


def test_worker_killed_mid_job_finishes_after_restart(client, worker, service_storage):
    r = submit(client, SCANS / "laspy_autzen_trim.laz", resolution=128, formats=["ply", "obj"])
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    job = wait_for(client, job_id, {"running", "succeeded", "failed"}, poll=0.1, timeout=120)
    deadline = time.monotonic() + 60
    while (
        job["state"] == "running"
        and job["stage"] in (None, "fetch", "read")
        and time.monotonic() < deadline
    ):
        time.sleep(0.1)
        job = client.get(f"/v1/jobs/{job_id}").json()
    assert job["state"] == "running", job  # killed while computing, not after
    killed_at_stage = job["stage"]
    try:
        worker.kill()
        time.sleep(1.0)
        assert client.get(f"/v1/jobs/{job_id}").json()["state"] == "running"  # nobody finished it
    finally:
        worker.start()
    job = wait_for(client, job_id, timeout=240)
    assert job["state"] == "succeeded", (job["error"], killed_at_stage)
    assert job["attempts"] == 2  # the killed run and the one after the restart, no third
    names = [a["name"] for a in job["artifacts"]]
    assert sorted(names) == ["mesh.obj", "mesh.ply", "preview/points.ply", "report.json"]
    keys = sorted(o.key.rsplit("/", 1)[-1] for o in service_storage.list(f"jobs/alpha/{job_id}/"))
    assert keys == [
        "job.json",
        "laspy_autzen_trim.laz",
        "mesh.obj",
        "mesh.ply",
        "points.ply",
        "report.json",
    ]
    mesh = client.get(f"/v1/jobs/{job_id}/mesh")
    assert mesh.status_code == 200 and int(mesh.headers["content-length"]) == len(mesh.content)
    # later passes of the reaper leave the finished job alone
    time.sleep(2.5)
    assert client.get(f"/v1/jobs/{job_id}").json()["attempts"] == 2
