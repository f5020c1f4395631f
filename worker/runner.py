"""One job, start to finish: fetch input, reconstruct, store artifacts, update the record.

Kept apart from the Celery task so the rules (idempotence, leases, cancel)
read as plain code. Every output key is a function of the job id alone, so a
redelivered job overwrites the same objects and never adds a second copy.
"""

from __future__ import annotations

import ctypes
import functools
import logging
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import redis

from core.jobs import TERMINAL, JobRecord, JobState, JobStore, parse_time
from core.lifecycle import Event, TransitionRefused, apply
from core.storage import TransientStorageError

log = logging.getLogger("geola.worker")


class JobCancelled(BaseException):
    """The client asked to cancel: raised from the progress callback or injected by the watchdog.

    A BaseException (like KeyboardInterrupt) so that no ``except Exception`` in
    the pipeline or a library turns a cancel into an ordinary failure.
    """


class LeaseLost(BaseException):
    """Another worker took over this job (our lease expired): stop without writing."""


def _raise_in(thread_id: int, exc: type[BaseException] | None) -> None:
    """Schedule ``exc`` in another thread (None clears a pending one)."""
    ctypes.pythonapi.PyThreadState_SetAsyncExc(
        ctypes.c_ulong(thread_id), ctypes.py_object(exc) if exc is not None else None
    )


class _Heartbeat(threading.Thread):
    """Keeps the run lease alive, and stops the pipeline promptly on cancel.

    The pipeline calls back between its steps, but one step may run for many
    seconds (measured: 10 s inside extraction at resolution 256), so checking
    the cancel flag only in the callback would not stop a job "within
    seconds". While ``guard`` is on, this thread polls the flag every
    ``poll`` s and raises JobCancelled inside the computing thread, which
    takes effect at its next Python bytecode (after the current C call).
    """

    def __init__(
        self, live, job_id: str, token: str, ttl: float, *, poll: float = 0.25, inject: bool = True
    ) -> None:
        super().__init__(daemon=True, name=f"heartbeat-{job_id}")
        self.inject = inject  # False: only flag the loss; the progress callback stops the job
        self.live, self.job_id, self.token, self.ttl = live, job_id, token, ttl
        self.poll = min(poll, ttl / 3)
        self.target = threading.get_ident()  # the thread that runs the job
        self.stopped = threading.Event()
        self.lock = threading.Lock()
        self.guard = False
        self.injected: type[BaseException] | None = None
        self.lost = False

    def run(self) -> None:
        next_refresh = time.monotonic() + self.ttl / 3
        while not self.stopped.wait(self.poll):
            try:
                if time.monotonic() >= next_refresh:
                    next_refresh = time.monotonic() + self.ttl / 3
                    if not self.live.refresh_run(self.job_id, self.token, ttl=self.ttl):
                        self.lost = True
                        self._inject(LeaseLost)
                        return
                if self.guard and self.injected is None and self.live.cancel_requested(self.job_id):
                    self._inject(JobCancelled)
            except Exception:  # Redis blip: try again next beat
                log.warning("heartbeat for %s failed", self.job_id, exc_info=True)

    def _inject(self, exc: type[BaseException]) -> None:
        if not self.inject:
            return
        with self.lock:
            if self.guard and self.injected is None:
                self.injected = exc
                _raise_in(self.target, exc)

    def __enter__(self) -> _Heartbeat:
        with self.lock:
            self.guard = True
        return self

    def __exit__(self, *exc_info) -> None:
        with self.lock:
            self.guard = False
            if self.injected is not None:
                _raise_in(self.target, None)  # not delivered yet: drop it
        if self.injected is not None and exc_info[0] is None:
            raise self.injected(self.job_id)  # cancelled just as the step finished


class _Progress:
    """The pipeline callback: live progress to Redis, throttled writes to the record,
    and the cooperative cancel check (a raise here aborts the pipeline)."""

    def __init__(self, store: JobStore, live, rec: JobRecord, hb: _Heartbeat, interval: float):
        self.store, self.live, self.rec, self.hb = store, live, rec, hb
        self.interval = interval
        self.stage: str | None = None
        self.last_write = 0.0
        self.last_live = 0.0
        self.stage_started: dict[str, float] = {}

    def __call__(self, stage: str, fraction: float) -> None:
        now = time.monotonic()
        if self.hb.lost:
            raise LeaseLost(self.rec.id)
        if now - self.last_live >= 0.2 or stage != self.stage:
            self.last_live = now
            try:
                cancelled = self.live.cancel_requested(self.rec.id)
                self.live.set_progress(self.rec.id, stage, float(fraction))
            except redis.RedisError:  # Redis down: keep computing, the record stays the truth
                cancelled = False
            if cancelled:
                raise JobCancelled(self.rec.id)
        if stage != self.stage or now - self.last_write >= self.interval:
            self.stage = stage
            self.last_write = now
            pct = round(100.0 * min(max(float(fraction), 0.0), 1.0), 1)

            def change(r: JobRecord):
                if r.state != JobState.RUNNING:
                    return False
                r.stage, r.progress = stage, pct
                return r

            try:
                gone = self.store.update(self.rec.tenant, self.rec.id, change) is None
            except (redis.RedisError, TimeoutError):
                gone = False  # no lock without Redis: skip this progress write
            if gone:
                raise JobCancelled(self.rec.id)  # deleted meanwhile


def run_job(
    tenant: str,
    job_id: str,
    *,
    settings,
    store: JobStore,
    live,
    owner: str,
) -> str:
    """Run one job; returns what happened ("succeeded", "skipped: ...", "cancelled", "failed").

    Raises TransientStorageError (the task retries with backoff) and lets
    anything raised by the pipeline other than a cancel become a failed record.
    """
    rec = store.get(tenant, job_id)
    if rec is None:
        live.forget_active(job_id)
        return "skipped: no such job (deleted)"
    if rec.state in TERMINAL:
        live.forget_active(job_id)
        return f"skipped: already {rec.state}"
    if rec.cancel_requested or live.cancel_requested(job_id):
        finish_job(store, live, rec, Event.CANCEL, error="cancelled before it started")
        return "cancelled"
    token = live.acquire_run(job_id, owner, ttl=settings.heartbeat_ttl_s)
    if token is None:
        return f"skipped: running on {live.run_owner(job_id)}"
    hb = _Heartbeat(live, job_id, token, settings.heartbeat_ttl_s, inject=settings.hard_cancel)
    hb.start()
    try:
        return _run_leased(rec, settings=settings, store=store, live=live, owner=owner, hb=hb)
    except TransientStorageError:
        raise  # the task retries with backoff, then fails the job
    except Exception as exc:  # anything else (metrics, GT scoring, storing): the job ends
        log.exception("job %s failed outside the pipeline", job_id)
        finish_job(store, live, rec, Event.FAIL, error=_reason(exc))
        return "failed"
    finally:
        hb.stopped.set()
        live.release_run(job_id, token)


def job_temp_dir(settings) -> Path:
    """This worker process's folder in the service temp dir (swept if the process dies)."""
    from core.tempdir import process_dir

    return process_dir(settings.temp_dir, "worker")


def _run_leased(rec: JobRecord, *, settings, store: JobStore, live, owner: str, hb) -> str:
    from pipeline.io import read_points
    from pipeline.reconstruct import reconstruct

    from .confidence import preview_points, summarise, vertex_distances
    from .outputs import job_config, store_outputs
    from .quality import gt_scores, input_distance, mesh_stats

    started = time.time()
    wait = max(0.0, started - parse_time(rec.created_at) - rec.timings.get("upload", 0.0))

    def start(r: JobRecord):
        try:
            apply(r, Event.START, stage="fetch", worker=owner, count_attempt=True)
        except TransitionRefused:
            return False  # ended meanwhile (cancelled while queued)
        r.timings["queue_wait"] = round(wait, 3)
        return r

    rec = store.update(rec.tenant, rec.id, start)
    if rec is None:
        return "skipped: deleted"
    if rec.state != JobState.RUNNING:
        return f"skipped: already {rec.state}"
    live.set_progress(rec.id, "fetch", 0.0)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix=f"job-{rec.id}-", dir=job_temp_dir(settings)) as tmp:
        tmpd = Path(tmp)
        src = tmpd / Path(rec.input.filename).name
        store.storage.get_file(rec.input.key, src)
        gt_path = None
        if rec.gt is not None:
            gt_path = tmpd / ("gt-" + Path(rec.gt.filename).name)
            store.storage.get_file(rec.gt.key, gt_path)
        fetch_s = time.perf_counter() - t0
        progress = _Progress(store, live, rec, hb, settings.progress_write_interval_s)
        try:
            config = job_config(rec, settings)
            with hb:  # the watchdog may interrupt only this block
                cloud = read_points(src)
                result = reconstruct(cloud, config, progress=progress)
        except JobCancelled:
            finish_job(store, live, rec, Event.CANCEL, error="cancelled while running")
            return "cancelled"
        except LeaseLost:
            return "skipped: lease lost to another worker"
        except Exception as exc:
            log.exception("job %s failed", rec.id)
            finish_job(store, live, rec, Event.FAIL, error=f"{type(exc).__name__}: {exc}")
            return "failed"
        live.set_progress(rec.id, "store", 1.0)
        t1 = time.perf_counter()
        v = np.asarray(result.vertices, dtype=np.float64)
        f = np.asarray(result.faces, dtype=np.int64)
        quality: dict = {"mesh": mesh_stats(v, f)}
        if len(f):
            quality["input_to_mesh"] = input_distance(
                cloud.points, v - cloud.offset, f, max_points=settings.metrics_max_points
            )
        if gt_path is not None:
            try:
                quality["gt"] = gt_scores(v, f, str(gt_path), n_samples=settings.gt_metric_samples)
            except Exception as exc:
                raise RuntimeError(f"GT scoring against {rec.gt.filename} failed: {exc}") from exc
        dist = vertex_distances(cloud.points, v - cloud.offset)  # confidence, per vertex
        quality["vertex_distance"] = summarise(dist)
        preview = preview_points(cloud.points + cloud.offset, tmpd / "preview-points.ply")
        if result.report.get("self_check"):
            quality["self_check"] = result.report["self_check"]
        metrics_s = time.perf_counter() - t1
        t2 = time.perf_counter()
        report = dict(result.report)
        report["job"] = {
            "id": rec.id,
            "name": rec.name,
            "tags": rec.tags,
            "input": rec.input.filename,
        }
        report["quality"] = quality
        artifacts = store_outputs(
            store.storage,
            rec,
            v,
            f,
            report,
            tmpd,
            vertex_values=dist,
            extra=[("preview/points.ply", preview, "preview")],
        )
        store_s = time.perf_counter() - t2

    timings = {k: float(x) for k, x in (result.report.get("timings") or {}).items()}
    timings.update(fetch=fetch_s, metrics=metrics_s, store=store_s)
    counts = {k: int(x) for k, x in (result.report.get("counts") or {}).items()}
    counts.setdefault("vertices", int(len(v)))
    counts.setdefault("faces", int(len(f)))
    counts["points_input"] = int(len(cloud.points))

    check = quality.get("self_check") or {}
    reasons = [str(x) for x in check.get("reasons") or []]
    degraded = check.get("status") == "degraded"

    def done(r: JobRecord):
        try:
            if degraded:
                apply(r, Event.DEGRADE, warnings=reasons or ["self-check failed"])
            else:
                apply(r, Event.SUCCEED)
        except TransitionRefused:
            return False
        r.timings.update({k: round(x, 4) for k, x in timings.items()})
        r.timings["wall"] = round(time.time() - started, 4)
        r.counts, r.metrics = counts, quality
        keep = [a for a in r.artifacts if a.kind in ("input", "gt")]
        r.artifacts = keep + artifacts
        return r

    final = store.update(rec.tenant, rec.id, done)
    if final is None:
        # deleted while we ran: remove what we just wrote so nothing is left behind
        store.storage.delete_prefix(rec.prefix)
        return "skipped: deleted while running"
    live.clear_progress(rec.id)
    live.forget_active(rec.id)
    if final.state not in (JobState.SUCCEEDED, JobState.DEGRADED):
        return f"skipped: job {final.state} meanwhile"
    return str(final.state)


def _reason(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"[:2000]


def ends_job(what: str, *, clear_cancel: bool = True) -> Callable:
    """Decorate a task body ``fn(tenant, job_id, ..., store=, live=, ...)`` so that any
    exception ends the job ``failed`` with ``what`` and the reason (never a job left
    ``running`` for ever), then returns "failed"."""

    def wrap(fn: Callable) -> Callable:
        @functools.wraps(fn)
        def run(tenant: str, job_id: str, *args, **kwargs):
            try:
                return fn(tenant, job_id, *args, **kwargs)
            except Exception as exc:
                log.exception("job %s: %s failed", job_id, what)
                store, live = kwargs["store"], kwargs["live"]
                rec = store.get(tenant, job_id)
                if rec is not None:
                    error = f"{what} failed: {_reason(exc)}"
                    finish_job(store, live, rec, Event.FAIL, error=error, clear_cancel=clear_cancel)
                return "failed"

        return run

    return wrap


def finish_job(
    store: JobStore,
    live,
    rec: JobRecord,
    event: Event,
    *,
    error: str | None,
    clear_cancel: bool = True,
) -> None:
    """End a job by ``event`` (fail or cancel) and drop its live keys.

    A record that already ended stays as it is (the lifecycle refuses a second
    end: tile tasks of one tiled job may race to finish it); ``clear_cancel=False``
    keeps a cancel flag for tile tasks still queued, so they skip.
    """

    def change(r: JobRecord):
        try:
            apply(r, event, error=error)
        except TransitionRefused:
            return False
        return r

    store.update(rec.tenant, rec.id, change)
    live.clear_progress(rec.id)
    if clear_cancel:
        live.clear_cancel(rec.id)
    live.forget_active(rec.id)
