"""Tiled jobs: fan-out to one task per tile, chord-style merge, progress counts
tiles, a failing tile fails the job by name, cancel stops the remaining tiles.

The Celery sends are replaced by a local queue drained in order (the tasks'
bodies are plain functions); storage is the local backend, Redis is real.
"""

from __future__ import annotations

import json
from collections import deque

import numpy as np
import pytest
import redis

from core.config import Settings
from core.jobs import InputFile, JobRecord, JobStore, new_job_id
from core.live import Live
from core.storage import LocalStorage
from tests.pipeline.tiling.surfaces import Failing, LatticeMC, tilted_plane
from worker.tiled import fan_out, merge_job, run_tile


@pytest.fixture
def env(tmp_path, redis_url, redis_prefix):
    live = Live(redis.Redis.from_url(redis_url, decode_responses=True), redis_prefix + "tiled:")
    store = JobStore(LocalStorage(tmp_path / "storage"), live)
    settings = Settings(storage_dir=tmp_path / "storage", default_resolution=96)
    return settings, store, live


def _job(store, tmp_path, **options):
    pts, _ = tilted_plane(20_000, seed=7)
    np.save(tmp_path / "plane.npy", pts)
    job_id = new_job_id()
    key = f"jobs/alpha/{job_id}/input/plane.npy"
    store.storage.put_file(key, tmp_path / "plane.npy")
    rec = JobRecord(
        id=job_id, tenant="alpha", input=InputFile(key=key, filename="plane.npy"), options=options
    )
    return store.save(rec)


def _drain(env, rec, reconstructor, *, before_tile=None):
    settings, store, live = env
    queue: deque = deque()
    seen_progress = []
    fan_out(
        rec.tenant,
        rec.id,
        settings=settings,
        store=store,
        live=live,
        enqueue_tile=lambda *a: queue.append(("tile", a)),
    )
    outcomes = []
    while queue:
        kind, args = queue.popleft()
        if kind == "tile":
            if before_tile:
                before_tile(len(outcomes))
            outcomes.append(
                run_tile(
                    *args,
                    settings=settings,
                    store=store,
                    live=live,
                    enqueue_merge=lambda *a: queue.append(("merge", a)),
                    reconstructor=reconstructor,
                )
            )
            seen_progress.append(store.get(rec.tenant, rec.id).progress)
        else:
            outcomes.append(merge_job(*args, settings=settings, store=store, live=live))
    return outcomes, seen_progress


def test_fan_out_and_merge(env, tmp_path):
    settings, store, live = env
    rec = _job(store, tmp_path, voxel=0.02, tile_meshes=True)
    outcomes, progress = _drain(env, rec, LatticeMC("plane"))
    final = store.get(rec.tenant, rec.id)
    assert final.state == "succeeded", final.error
    n = final.counts["tiles_total"]
    assert n >= 2 and final.counts["tiles_done"] == n
    assert outcomes[-1] == "succeeded" and outcomes.count("succeeded") == 1  # one merge
    assert progress == sorted(progress) and progress[-1] == pytest.approx(95.0)
    names = {a.name for a in final.artifacts}
    assert {"mesh.ply", "report.json", "tile_meshes/tiles.json"} <= names
    report = json.loads(store.storage.get_bytes(final.prefix + "report.json"))
    assert len(report["tiles"]) == n and all(t["seconds"] > 0 for t in report["tiles"])
    assert report["merge"]["seam_boundary_edges"] <= 0.05 * report["merge"]["boundary_edges"]
    # redelivery of a finished tile is a no-op
    again = run_tile(
        rec.tenant,
        rec.id,
        report["tiles"][0]["name"],
        settings=settings,
        store=store,
        live=live,
        enqueue_merge=lambda *a: None,
    )
    assert again.startswith("skipped")


def test_failed_tile_fails_the_job_by_name(env, tmp_path):
    settings, store, live = env
    rec = _job(store, tmp_path, voxel=0.02)
    outcomes, _ = _drain(env, rec, Failing("t001_000_000", str(tmp_path / "log")))
    final = store.get(rec.tenant, rec.id)
    assert final.state == "failed"
    assert "tile t001_000_000 failed: RuntimeError: out of memory" in final.error
    assert "failed" in outcomes and "succeeded" not in outcomes
    # 2 attempts on the bad tile (1 retry); the tiles after it were skipped
    assert (tmp_path / "log").read_text().split().count("t001_000_000") == 2


def test_cancel_stops_remaining_tiles(env, tmp_path):
    settings, store, live = env
    rec = _job(store, tmp_path, voxel=0.02)
    log = tmp_path / "log"

    def cancel_after_first(done):
        if done == 1:
            live.request_cancel(rec.id)

    _drain(env, rec, Failing("none", str(log)), before_tile=cancel_after_first)
    final = store.get(rec.tenant, rec.id)
    assert final.state == "cancelled"
    assert len(log.read_text().split()) == 1
    live.clear_cancel(rec.id)
