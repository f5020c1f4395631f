"""The job runner in-process on real Redis and local storage: idempotent, leased, cancellable."""

from __future__ import annotations

import shutil
import threading
import time

import pytest
import redis

from core.config import Settings
from core.jobs import InputFile, JobRecord, JobStore, new_job_id
from core.live import Live
from core.storage import LocalStorage
from tests.paths import SCANS
from worker.runner import run_job


@pytest.fixture
def env(tmp_path, redis_url, redis_prefix):
    settings = Settings(
        storage_backend="local",
        storage_dir=tmp_path / "store",
        redis_url=redis_url,
        redis_prefix=redis_prefix + f"run{tmp_path.name}:",
        device="cpu",
        heartbeat_ttl_s=3,
        progress_write_interval_s=0.2,
        metrics_max_points=5000,
    )
    live = Live(redis.Redis.from_url(redis_url, decode_responses=True), settings.redis_prefix)
    return settings, JobStore(LocalStorage(settings.storage_dir), live), live


def _job(store: JobStore, scan: str, *, resolution: int = 64) -> JobRecord:
    job_id = new_job_id()
    key = f"jobs/alpha/{job_id}/input/{scan}"
    src = SCANS / scan
    store.storage.put_file(key, src)
    rec = JobRecord(
        id=job_id, tenant="alpha", options={"mode": "adaptive", "resolution": resolution},
        formats=["ply"], input=InputFile(key=key, filename=scan, bytes=src.stat().st_size),
    )  # fmt: skip
    return store.save(rec)


def _run(env, rec, owner="w1"):
    settings, store, live = env
    return run_job(rec.tenant, rec.id, settings=settings, store=store, live=live, owner=owner)


def test_second_delivery_changes_nothing(env):
    _, store, live = env
    rec = _job(store, "laspy_simple.las")
    assert _run(env, rec) == "succeeded"
    done = store.get("alpha", rec.id)
    keys = sorted(o.key for o in store.storage.list(rec.prefix))
    mesh = store.storage.get_bytes(rec.prefix + "mesh.ply")
    assert _run(env, rec, owner="w2") == "skipped: already succeeded"
    again = store.get("alpha", rec.id)
    assert again.attempts == done.attempts == 1 and again.finished_at == done.finished_at
    assert sorted(o.key for o in store.storage.list(rec.prefix)) == keys
    assert store.storage.get_bytes(rec.prefix + "mesh.ply") == mesh
    assert [a.name for a in again.artifacts] == ["mesh.ply", "preview/points.ply", "report.json"]
    assert rec.id not in live.active_jobs() and live.run_owner(rec.id) is None


def test_leased_job_is_not_run_twice(env):
    _, store, live = env
    rec = _job(store, "laspy_simple.las")
    assert live.acquire_run(rec.id, "other", ttl=30)
    assert _run(env, rec).startswith("skipped: running on other")
    assert store.get("alpha", rec.id).state == "queued"


def test_cancel_before_and_during(env):
    _, store, live = env
    rec = _job(store, "laspy_simple.las")
    live.request_cancel(rec.id)
    assert _run(env, rec) == "cancelled"
    assert store.get("alpha", rec.id).state == "cancelled"

    rec = _job(store, "laspy_autzen_trim.laz", resolution=128)
    stamps = {}

    def cancel_when_running():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            r = store.get("alpha", rec.id)
            if r.state == "running" and r.stage not in (None, "fetch"):
                stamps["t"] = time.monotonic()
                live.request_cancel(rec.id)
                return
            time.sleep(0.02)

    t = threading.Thread(target=cancel_when_running)
    t.start()
    outcome = _run(env, rec)
    stopped = time.monotonic()
    t.join()
    assert outcome == "cancelled" and "t" in stamps
    assert stopped - stamps["t"] < 3.0
    final = store.get("alpha", rec.id)
    assert final.state == "cancelled" and not final.artifacts
    assert store.storage.head(rec.prefix + "mesh.ply") is None


def test_failure_is_recorded(env, tmp_path):
    _, store, _ = env
    rec = _job(store, "laspy_simple.las")
    bad = tmp_path / "junk.las"
    shutil.copyfile(SCANS / "laspy_simple.las", bad)
    bad.write_bytes(bad.read_bytes()[:300])  # corrupt after upload validation
    store.storage.put_file(rec.input.key, bad)
    assert _run(env, rec) == "failed"
    final = store.get("alpha", rec.id)
    assert final.state == "failed" and "PointCloudError" in final.error and final.finished_at


def test_watchdog_interrupts_a_step_without_callbacks(env):
    """A cancel lands inside a long computation that never calls back, within a second."""
    import numpy as np

    from worker.runner import JobCancelled, _Heartbeat

    _, _, live = env
    job_id = new_job_id()
    token = live.acquire_run(job_id, "w1", ttl=3)
    hb = _Heartbeat(live, job_id, token, 3)
    hb.start()
    threading.Timer(0.5, live.request_cancel, args=(job_id,)).start()
    t0 = time.monotonic()
    with pytest.raises(JobCancelled):
        with hb:
            a = np.random.default_rng(0).random((200, 200))
            while time.monotonic() - t0 < 20:  # numpy work, no callback
                a = np.tanh(a @ a.T / 200)
    assert time.monotonic() - t0 < 1.5
    hb.stopped.set()
    # outside the guarded block nothing is injected
    hb2 = _Heartbeat(live, job_id, token, 3)
    hb2.start()
    time.sleep(0.6)
    hb2.stopped.set()
    assert hb2.injected is None
    live.release_run(job_id, token)
