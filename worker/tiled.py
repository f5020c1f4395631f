"""Tiled jobs fanned out over Celery: tile the scan, one task per tile on the
``gpu`` queue, and a merge when the last tile is in.

A job whose options carry ``voxel`` (metres, or ``"auto"`` for point
spacing) goes through :func:`fan_out` instead of the single-run path. The
service app has no result backend (the job record is the result), so the
chord is built the way Celery's Redis chord works inside: each finished tile
adds its name to a Redis set; the task that completes the set (and wins a
``SET NX`` guard) enqueues the merge, the chord's callback. Every object key
is a function of the job id and tile name, so redelivered tasks (acks_late)
overwrite instead of duplicating, and a tile already in the set is skipped.

Storage layout under the job prefix::

    tiles/manifest.json, tiles/<tile>.npy            (fan_out)
    tiles/<tile>.mesh.npz, tiles/<tile>.report.json  (run_tile)
    mesh.<fmt>, report.json, [tile_meshes/...]       (merge_job)
"""

from __future__ import annotations

import json
import logging
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from core.jobs import TERMINAL, JobState, content_type, parse_time
from core.lifecycle import Event, TransitionRefused, apply
from core.tasks import TASK_MERGE, TASK_TILE, send_merge, send_tile
from pipeline.jsonutil import jsonable
from pipeline.tiling.run import PipelineTile, TileError, TileResult, reconstruct_tile
from pipeline.tiling.schedule import share_scan_schedule
from pipeline.tiling.tiler import MANIFEST, TileManifest, tile_scan

from .outputs import job_config, store_outputs
from .runner import ends_job, finish_job, job_temp_dir

log = logging.getLogger("geola.worker.tiled")

Enqueue = Callable[..., None]


def tiles_prefix(rec: Any) -> str:
    return rec.prefix + "tiles/"


def _update(store: Any, rec: Any, **fields: Any) -> Any:
    """Progress, counts and timings of a job that has not ended (never its state)."""

    def change(r):
        if r.state in TERMINAL:
            return False
        for k, v in fields.items():
            if k in ("counts", "timings"):
                getattr(r, k).update(v)
            else:
                setattr(r, k, v)
        return r

    return store.update(rec.tenant, rec.id, change)


def _finish_tiled(store: Any, live: Any, rec: Any, event: Event, error: str) -> None:
    """End a tiled job: tile tasks may race to end the same job, so a record that
    already ended stays as it is, and the cancel flag stays for queued tiles."""
    finish_job(store, live, rec, event, error=error, clear_cancel=False)


@ends_job("tiling", clear_cancel=False)
def fan_out(
    tenant: str,
    job_id: str,
    *,
    settings: Any,
    store: Any,
    live: Any,
    enqueue_tile: Enqueue,
) -> str:
    """Tile the job's input into storage and enqueue one tile task per tile.

    ``enqueue_tile(tenant, job_id, tile_name)`` sends the task (Celery in
    production, a direct call in tests).
    """
    rec = store.get(tenant, job_id)
    if rec is None:
        return "skipped: no such job"
    if rec.state in TERMINAL:
        return f"skipped: already {rec.state}"
    voxel = rec.options.get("voxel")
    voxel = None if voxel in (None, "auto") else float(voxel)

    def start(r):
        try:
            return apply(r, Event.START, stage="tile")
        except TransitionRefused:
            return False

    rec = store.update(tenant, job_id, start)
    if rec is None or rec.state != JobState.RUNNING:
        return f"skipped: {'no such job' if rec is None else 'already ' + rec.state}"
    t0 = time.perf_counter()
    prefix = tiles_prefix(rec)
    with tempfile.TemporaryDirectory(prefix=f"tile-{job_id}-", dir=job_temp_dir(settings)) as tmp:
        src = Path(tmp) / Path(rec.input.filename).name
        store.storage.get_file(rec.input.key, src)
        try:
            config = job_config(rec, settings)
            manifest = tile_scan(src, Path(tmp) / "tiles", voxel=voxel, config=config)
        except (ValueError, OSError) as exc:
            _finish_tiled(
                store, live, rec, Event.FAIL, f"tiling failed: {type(exc).__name__}: {exc}"
            )
            return "failed"
        share_scan_schedule(manifest, config)
        for e in manifest.tiles:
            store.storage.put_file(prefix + e.file, manifest.directory / e.file)
        store.storage.put_file(prefix + MANIFEST, manifest.directory / MANIFEST)
    names = [e.name for e in manifest.tiles]
    if not names:
        _finish_tiled(store, live, rec, Event.FAIL, "tiling found no finite points")
        return "failed"
    live.start_tiles(job_id, len(names))
    _update(
        store,
        rec,
        stage="tiles",
        progress=0.0,
        counts={"tiles_total": len(names), "tiles_done": 0, "points_read": manifest.n_read},
        timings={"tile": round(time.perf_counter() - t0, 4)},
    )
    live.set_progress(job_id, "tiles", 0.0)
    for name in names:
        enqueue_tile(tenant, job_id, name)
    return f"fanned out: {len(names)} tiles"


@ends_job("a tile task", clear_cancel=False)
def run_tile(
    tenant: str,
    job_id: str,
    name: str,
    *,
    settings: Any,
    store: Any,
    live: Any,
    enqueue_merge: Enqueue,
    reconstructor: Any = None,
    retries: int = 1,
) -> str:
    """Reconstruct one tile (retried ``retries`` times), store its mesh, count it
    done, and enqueue the merge when it was the last one.

    A tile that still fails fails the job, naming the tile and the reason; a
    cancel request (or a failed sibling) makes the remaining tiles skip.
    """
    rec = store.get(tenant, job_id)
    if rec is None:
        return "skipped: no such job"
    if rec.state in TERMINAL:
        return f"skipped: job {rec.state}"
    if rec.cancel_requested or live.cancel_requested(job_id):
        _finish_tiled(store, live, rec, Event.CANCEL, "cancelled while tiles were running")
        return "cancelled"
    if live.tile_done(job_id, name):
        return "skipped: tile already done"
    prefix = tiles_prefix(rec)
    if reconstructor is None:
        try:
            reconstructor = PipelineTile(job_config(rec, settings))
        except ValueError as exc:
            _finish_tiled(store, live, rec, Event.FAIL, f"{type(exc).__name__}: {exc}")
            return "failed"
    with tempfile.TemporaryDirectory(prefix=f"{job_id}-{name}-", dir=job_temp_dir(settings)) as tmp:
        d = Path(tmp)
        store.storage.get_file(prefix + MANIFEST, d / MANIFEST)
        store.storage.get_file(prefix + f"{name}.npy", d / f"{name}.npy")
        try:
            res = reconstruct_tile(d, name, reconstructor=reconstructor, retries=retries)
        except TileError as exc:
            _finish_tiled(store, live, rec, Event.FAIL, str(exc))
            return "failed"
        store.storage.put_file(
            prefix + res.path.name, res.path, content_type=content_type(res.path.name)
        )
        store.storage.put_bytes(
            prefix + f"{name}.report.json",
            json.dumps(jsonable(res.to_json()), default=str).encode(),
            content_type=content_type(".json"),
        )
    done, total = live.finish_tile(job_id, name)
    frac = done / max(total, 1)
    live.set_progress(job_id, "tiles", 0.95 * frac)
    _update(store, rec, stage="tiles", progress=round(95.0 * frac, 1), counts={"tiles_done": done})
    if total and done >= total and live.claim_merge(job_id):
        enqueue_merge(tenant, job_id)
    return f"tile {name} done ({done}/{total})"


@ends_job("merging the tiles", clear_cancel=False)
def merge_job(tenant: str, job_id: str, *, settings: Any, store: Any, live: Any) -> str:
    """The chord callback: merge the tile meshes, store mesh(es), report and
    optional per-tile meshes, and mark the job succeeded."""
    from pipeline.tiling.run import merge_tile_results, tiled_report, write_tile_meshes

    rec = store.get(tenant, job_id)
    if rec is None or rec.state in TERMINAL:
        return "skipped"
    live.set_progress(job_id, "merge", 0.95)
    _update(store, rec, stage="merge", progress=95.0)
    t0 = time.perf_counter()
    prefix = tiles_prefix(rec)
    with tempfile.TemporaryDirectory(prefix=f"merge-{job_id}-", dir=job_temp_dir(settings)) as tmp:
        d = Path(tmp)
        store.storage.get_file(prefix + MANIFEST, d / MANIFEST)
        manifest = TileManifest.load(d)
        results = []
        for e in manifest.tiles:
            path = d / f"{e.name}.mesh.npz"
            store.storage.get_file(prefix + path.name, path)
            tr = json.loads(store.storage.get_bytes(prefix + f"{e.name}.report.json"))
            results.append(
                TileResult(e.name, e.n_points, tr["seconds"], tr["attempts"], path, tr["report"])
            )
        merged = merge_tile_results(manifest, results)
        merge_s = time.perf_counter() - t0
        extra = []
        if rec.options.get("tile_meshes"):
            index = write_tile_meshes(manifest, merged, d / "tile_meshes")
            for f in sorted(index.parent.iterdir()):
                kind = "report" if f.suffix == ".json" else "mesh"
                extra.append(("tile_meshes/" + f.name, f, kind))
        tile_seconds = [r.seconds for r in results]
        tiles_sum, tile_max = float(np.sum(tile_seconds)), float(np.max(tile_seconds))
        report = tiled_report(
            manifest,
            results,
            merged,
            timings={
                "tile": float(rec.timings.get("tile", 0.0)),
                "reconstruct": tiles_sum,  # tile tasks run in parallel: the sum of their times
                "merge": merge_s,
                "total": time.time() - parse_time(rec.started_at or rec.created_at),
                "tiles_sum": tiles_sum,
                "tile_max": tile_max,
            },
            workers="celery",
        )
        report["job"] = {"id": rec.id, "input": rec.input.filename, "tiled": True}
        check = merged_self_check(store, manifest, merged, prefix, d)
        report["self_check"] = check
        artifacts = store_outputs(
            store.storage, rec, merged.vertices, merged.faces, report, d, extra=extra
        )

    degraded = check["status"] == "degraded"

    def done(r):
        try:
            if degraded:
                apply(r, Event.DEGRADE, warnings=list(check["reasons"]) or ["self-check failed"])
            else:
                apply(r, Event.SUCCEED)
        except TransitionRefused:
            return False  # cancelled or failed by a sibling meanwhile
        r.metrics["self_check"] = check
        r.timings.update({"merge": round(merge_s, 4), "tiles_sum": round(tiles_sum, 4)})
        r.counts.update(
            {
                "vertices": int(len(merged.vertices)),
                "faces": int(len(merged.faces)),
                "seam_boundary_edges": int(merged.info.get("seam_boundary_edges", 0)),
            }
        )
        r.artifacts = [a for a in r.artifacts if a.kind in ("input", "gt")] + artifacts
        return r

    final = store.update(tenant, job_id, done)
    live.clear_progress(job_id)
    live.forget_active(job_id)
    return str(final.state) if final is not None else "skipped: deleted"


def merged_self_check(store: Any, manifest: Any, merged: Any, prefix: str, d: Path) -> dict:
    """The self-check of the merged mesh against the tiles' points (the tiled path
    has no scan-wide one): coverage and precision at the plan's voxel."""
    from pipeline.selfcheck import MAX_POINTS, self_check

    rng = np.random.default_rng(0)
    parts = []
    per_tile = max(1, MAX_POINTS // max(len(manifest.tiles), 1))
    for e in manifest.tiles:
        path = manifest.directory / e.file
        if not path.exists():
            store.storage.get_file(prefix + e.file, path)
        pts = manifest.points(e, mmap=True)
        if len(pts) > per_tile:
            pts = pts[np.sort(rng.choice(len(pts), per_tile, replace=False))]
        parts.append(np.asarray(pts, dtype=np.float64))
    points = np.concatenate(parts) if parts else np.zeros((0, 3))
    offset = np.asarray(manifest.plan.offset, dtype=np.float64)
    check = self_check(
        points, np.asarray(merged.vertices) - offset, merged.faces, voxel=manifest.plan.voxel
    )
    return check.as_dict()


# Celery wiring -----------------------------------------------------------------
# Own clients per process (made after fork), the same way worker.tasks makes its
# own; importing worker.tasks here would be circular once it imports this module.
_clients: dict[int, tuple[Any, Any, Any]] = {}


def _resources() -> tuple[Any, Any, Any]:
    import os

    from core.config import get_settings
    from core.jobs import JobStore
    from core.live import Live
    from core.storage import make_storage

    pid = os.getpid()
    if pid not in _clients:
        settings = get_settings()
        live = Live.from_settings(settings)
        _clients[pid] = (settings, JobStore(make_storage(settings), live), live)
    return _clients[pid]


def _send_tile(tenant: str, job_id: str, name: str) -> None:
    settings, _, _ = _resources()
    send_tile(celery_app, settings, tenant, job_id, name)


def _send_merge(tenant: str, job_id: str) -> None:
    settings, _, _ = _resources()
    send_merge(celery_app, settings, tenant, job_id)


def start_tiled(tenant: str, job_id: str) -> str:
    """Entry point for the service's reconstruct task when a job has ``voxel``."""
    settings, store, live = _resources()
    return fan_out(
        tenant, job_id, settings=settings, store=store, live=live, enqueue_tile=_send_tile
    )


try:  # the service's app; absent in a pipeline-only install
    from worker.app import celery_app
except ModuleNotFoundError as _exc:  # pragma: no cover - depends on the install
    celery_app = None
    log.debug("Celery wiring skipped: %s", _exc)
else:

    @celery_app.task(name=TASK_TILE, bind=True, acks_late=True, reject_on_worker_lost=True)
    def tile_task(self, tenant: str, job_id: str, name: str) -> str:
        """One tile on the gpu queue."""
        settings, store, live = _resources()
        return run_tile(
            tenant,
            job_id,
            name,
            settings=settings,
            store=store,
            live=live,
            enqueue_merge=_send_merge,
        )

    @celery_app.task(name=TASK_MERGE, bind=True, acks_late=True, reject_on_worker_lost=True)
    def merge_task(self, tenant: str, job_id: str) -> str:
        """The chord callback (cpu queue): merge once every tile is in."""
        settings, store, live = _resources()
        return merge_job(tenant, job_id, settings=settings, store=store, live=live)
