"""Orphan recovery: a running job without a live lease is requeued once; others are left alone."""

from __future__ import annotations

import pytest
import redis

from core.jobs import InputFile, JobRecord, JobStore, new_job_id
from core.live import Live
from core.storage import LocalStorage
from worker.recovery import recover_orphans


@pytest.fixture
def env(tmp_path, redis_url, redis_prefix):
    live = Live(
        redis.Redis.from_url(redis_url, decode_responses=True),
        redis_prefix + f"rec{tmp_path.name}:",
    )
    return JobStore(LocalStorage(tmp_path), live), live


def _job(store, live, state, **options):
    rec = JobRecord(
        id=new_job_id(), tenant="alpha", state=state, options=options,
        input=InputFile(key="k", filename="f.ply"),
    )  # fmt: skip
    store.save(rec)
    live.track_active(rec.id, "alpha")
    return rec.id


def test_requeues_only_orphans(env):
    store, live = env
    orphan = _job(store, live, "running")
    leased = _job(store, live, "running")
    assert live.acquire_run(leased, "w1", ttl=30)
    queued = _job(store, live, "queued")
    done = _job(store, live, "succeeded")
    sent = []
    assert recover_orphans(store, live, lambda t, j: sent.append((t, j))) == [orphan]
    assert sent == [("alpha", orphan)]
    rec = store.get("alpha", orphan)
    assert rec.state == "queued" and "requeued" in rec.stage
    assert store.get("alpha", leased).state == "running"
    # a second pass sends nothing more: the orphan is queued now, the finished one forgotten
    assert recover_orphans(store, live, lambda t, j: sent.append((t, j))) == []
    assert len(sent) == 1
    assert done not in live.active_jobs() and queued in live.active_jobs()


def test_deleted_job_is_forgotten(env):
    store, live = env
    job = _job(store, live, "running")
    store.delete("alpha", job)
    assert recover_orphans(store, live, lambda t, j: None) == []
    assert job not in live.active_jobs()


def test_tiled_jobs_are_left_to_their_tile_tasks(env):
    """A tiled job is running without a lease by design: requeueing it would tile it twice."""
    store, live = env
    job = _job(store, live, "running", voxel="auto")
    assert recover_orphans(store, live, lambda t, j: None) == []
    assert store.get("alpha", job).state == "running"
    assert job not in live.active_jobs()
