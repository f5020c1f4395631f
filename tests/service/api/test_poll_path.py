"""GET /v1/jobs/{id} on the live API: the event-loop path from the Redis copy, and
the storage path for everything else (same answers a client can tell apart)."""

from __future__ import annotations

import redis

from core.jobs import InputFile, JobRecord, JobState, JobStore, new_job_id
from core.live import Live


def _store(service_env, service_storage) -> JobStore:
    live = Live(
        redis.Redis.from_url(service_env["GEOLA_REDIS_URL"], decode_responses=True),
        service_env["GEOLA_REDIS_PREFIX"],
    )
    return JobStore(service_storage, live)


def _running(tenant: str) -> JobRecord:
    return JobRecord(
        id=new_job_id(),
        tenant=tenant,
        input=InputFile(key="k", filename="a.ply"),
        state=JobState.RUNNING,
        stage="udf",
    )


def test_running_job_is_served_from_its_copy_with_progress(
    client, other_client, service_env, service_storage
):
    store = _store(service_env, service_storage)
    rec = store.save(_running("alpha"))  # stored, and copied to Redis (unfinished)
    store.live.set_progress(rec.id, "extract", 0.5)
    # storage changes behind the copy's back: a poll served from the copy does not see it
    behind = rec.model_copy(update={"stage": "from-storage"})
    service_storage.put_bytes(store.key("alpha", rec.id), behind.model_dump_json().encode())

    job = client.get(f"/v1/jobs/{rec.id}").json()
    assert job["state"] == "running" and job["stage"] == "extract" and job["progress"] == 50.0
    assert other_client.get(f"/v1/jobs/{rec.id}").status_code == 404  # the copy is per tenant

    store.live.drop_record("alpha", rec.id)  # no copy: read from storage, copied again
    assert client.get(f"/v1/jobs/{rec.id}").json()["stage"] == "extract"  # progress still live
    assert store.live.cached_record("alpha", rec.id) is not None


def test_finished_job_is_read_from_storage(client, service_env, service_storage):
    store = _store(service_env, service_storage)
    rec = store.save(_running("alpha"))
    assert store.live.cached_record("alpha", rec.id) is not None
    rec.state = JobState.SUCCEEDED
    store.save(rec)  # the end write drops the copy
    assert store.live.cached_record("alpha", rec.id) is None
    assert client.get(f"/v1/jobs/{rec.id}").json()["state"] == "succeeded"
    assert store.live.cached_record("alpha", rec.id) is None  # finished jobs are not copied
    assert client.get("/v1/jobs/" + "0" * 20).status_code == 404
    assert client.get("/v1/jobs/not-an-id").status_code == 404
