"""Status polls of unfinished jobs come from the Redis copy; storage stays the truth."""

from __future__ import annotations

import time

import redis

from core.jobs import InputFile, JobRecord, JobState, JobStore, new_job_id
from core.live import Live
from core.storage import LocalStorage


def _record(tenant: str) -> JobRecord:
    inp = InputFile(key="k", filename="a.ply")
    return JobRecord(id=new_job_id(), tenant=tenant, input=inp, stage="queued")


def _behind_its_back(storage, store, rec: JobRecord, stage: str) -> None:
    """Rewrite the stored record directly (no Redis copy updated)."""
    changed = rec.model_copy(update={"stage": stage})
    storage.put_bytes(store.key(rec.tenant, rec.id), changed.model_dump_json().encode())


def test_poll_copy_of_unfinished_jobs(tmp_path, redis_url, redis_prefix):
    storage = LocalStorage(tmp_path)
    live = Live(redis.Redis.from_url(redis_url, decode_responses=True), redis_prefix + "poll:")
    store = JobStore(storage, live)
    rec = store.save(_record("alpha"))
    _behind_its_back(storage, store, rec, "from-storage")
    assert store.get_for_poll("alpha", rec.id).stage == "queued"  # the copy: no storage read
    assert store.get_for_poll("beta", rec.id) is None  # another tenant never sees it
    assert store.get("alpha", rec.id).stage == "from-storage"

    live.drop_record("alpha", rec.id)  # copy gone (TTL, Redis restarted): storage, re-copied
    assert store.get_for_poll("alpha", rec.id).stage == "from-storage"
    _behind_its_back(storage, store, rec, "later")
    assert store.get_for_poll("alpha", rec.id).stage == "from-storage"

    rec.state, rec.stage = JobState.SUCCEEDED, "done"
    store.save(rec)  # the end drops the copy: finished jobs always come from storage
    _behind_its_back(storage, store, rec, "truth")
    assert store.get_for_poll("alpha", rec.id).stage == "truth"
    assert live.cached_record("alpha", rec.id) is None

    other = store.save(_record("alpha"))
    store.delete("alpha", other.id)
    assert store.get_for_poll("alpha", other.id) is None
    assert store.get_for_poll("alpha", "../../x") is None


def test_poll_without_redis_reads_storage(tmp_path):
    storage = LocalStorage(tmp_path)
    dead = Live(redis.Redis(port=1, socket_connect_timeout=0.2, decode_responses=True))
    store = JobStore(storage, dead)
    rec = _record("alpha")
    JobStore(storage).save(rec)
    assert store.get_for_poll("alpha", rec.id).id == rec.id  # one slow try of Redis
    t0 = time.monotonic()
    for _ in range(20):
        assert store.get_for_poll("alpha", rec.id).id == rec.id
    assert time.monotonic() - t0 < 1.0  # then storage alone while Redis is down
