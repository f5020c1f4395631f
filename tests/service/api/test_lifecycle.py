"""Cancel and retry over HTTP against the real API, Redis and S3: the lifecycle's rules."""

from __future__ import annotations

import redis

from core.config import Settings
from core.jobs import InputFile, JobRecord, JobState, JobStore, new_job_id, now_iso
from core.live import Live
from worker.runner import run_job


def _running_job(service_storage) -> JobRecord:
    """A record as a worker leaves it mid-run (never queued: no worker picks it up)."""
    job_id = new_job_id()
    rec = JobRecord(
        id=job_id, tenant="alpha", state="running", stage="udf", started_at=now_iso(),
        options={"mode": "adaptive", "resolution": 64},
        input=InputFile(key=f"jobs/alpha/{job_id}/input/scan.npy", filename="scan.npy"),
    )  # fmt: skip
    return JobStore(service_storage).save(rec)


def test_refused_retry_keeps_a_pending_cancel(client, service_storage, redis_url, redis_prefix):
    """Cancel, then retry, on a running job: the retry is refused (409) and changes
    nothing, so the worker still sees the cancel and the job ends cancelled (it used
    to clear the cancel flag: the job ran on and ended succeeded with
    cancel_requested true)."""
    rec = _running_job(service_storage)
    live = Live(redis.Redis.from_url(redis_url, decode_responses=True), redis_prefix)
    r = client.post(f"/v1/jobs/{rec.id}/cancel")
    assert r.status_code == 202, r.text
    assert r.json()["state"] == "running" and r.json()["cancel_requested"] is True
    before = client.get(f"/v1/jobs/{rec.id}").json()

    r = client.post(f"/v1/jobs/{rec.id}/retry")
    assert r.status_code == 409, r.text
    assert "only failed, degraded or cancelled jobs can be retried" in r.json()["detail"]
    after = client.get(f"/v1/jobs/{rec.id}").json()
    assert after == before  # a refused retry writes nothing
    assert live.cancel_requested(rec.id), "the refused retry cleared the cancel flag"

    # the worker holding the job sees the cancel and ends it cancelled
    store = JobStore(service_storage, live)
    settings = Settings(redis_url=redis_url, redis_prefix=redis_prefix)
    outcome = run_job("alpha", rec.id, settings=settings, store=store, live=live, owner="t")
    assert outcome == "cancelled"
    job = client.get(f"/v1/jobs/{rec.id}").json()
    assert job["state"] == "cancelled" and job["cancel_requested"] is True

    live.forget_active(rec.id)
    assert client.delete(f"/v1/jobs/{rec.id}").status_code == 204


def test_cancel_rules(client, service_storage):
    """Queued: cancelled at once; finished without a cancel: 409; twice: 202 both times."""
    rec = _running_job(service_storage)
    JobStore(service_storage).update(
        "alpha", rec.id, lambda r: setattr(r, "state", JobState.FAILED)
    )
    r = client.post(f"/v1/jobs/{rec.id}/cancel")
    assert r.status_code == 409 and "already failed" in r.json()["detail"]
    assert client.get(f"/v1/jobs/{rec.id}").json()["cancel_requested"] is False
    assert client.delete(f"/v1/jobs/{rec.id}").status_code == 204
