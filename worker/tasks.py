"""Celery tasks: ``geola.reconstruct`` (gpu queue) and ``geola.recover`` (cpu queue)."""

from __future__ import annotations

import logging
import os
import random
import socket

from celery.signals import worker_init, worker_ready, worker_shutdown

from core.config import get_settings
from core.jobs import JobStore
from core.lifecycle import Event, TransitionRefused, apply
from core.live import Live
from core.logging import adopt_request_id
from core.storage import TransientStorageError, make_storage
from core.tasks import TASK_RECONSTRUCT, TASK_RECOVER, send_reconstruct
from core.tempdir import sweep

from .app import celery_app
from .priority import lower_priority
from .recovery import Reaper, recover_orphans
from .runner import run_job

log = logging.getLogger("geola.worker")
_resources: dict[int, tuple[JobStore, Live]] = {}
_settings = get_settings()


def resources() -> tuple[JobStore, Live]:
    """Storage and Redis clients for this process (made after fork: clients don't survive it)."""
    pid = os.getpid()
    if pid not in _resources:
        live = Live.from_settings(_settings)
        _resources[pid] = (JobStore(make_storage(_settings), live), live)
    return _resources[pid]


def enqueue(tenant: str, job_id: str) -> None:
    send_reconstruct(celery_app, _settings, tenant, job_id)


@celery_app.task(
    name=TASK_RECONSTRUCT,
    bind=True,
    acks_late=True,
    reject_on_worker_lost=True,
    max_retries=_settings.storage_retries,
)
def reconstruct_job(self, tenant: str, job_id: str) -> str:
    """Run one job (idempotent: outputs are keyed by the job id; a finished job is skipped)."""
    store, live = resources()
    rec = store.get(tenant, job_id)
    adopt_request_id(rec.request_id if rec is not None else None)  # a re-sent task has no header
    if rec is not None and rec.options.get("voxel") is not None:
        from .tiled import start_tiled  # tiles fan out as their own tasks

        return start_tiled(tenant, job_id)
    owner = f"{self.request.hostname or socket.gethostname()}:{os.getpid()}"
    try:
        outcome = run_job(tenant, job_id, settings=_settings, store=store, live=live, owner=owner)
    except TransientStorageError as exc:
        if self.request.retries >= self.max_retries:
            _give_up(store, live, tenant, job_id, exc)
            return "failed: storage"
        delay = min(120.0, 2.0 * 2**self.request.retries) * random.uniform(0.75, 1.25)
        log.warning("job %s: transient storage error, retry in %.0f s: %s", job_id, delay, exc)
        raise self.retry(exc=exc, countdown=delay) from exc
    log.info("job %s: %s", job_id, outcome)
    return outcome


def _give_up(store: JobStore, live: Live, tenant: str, job_id: str, exc: Exception) -> None:
    """Out of retries: fail the job (else the reaper would requeue it for ever)."""

    def change(r):
        try:
            return apply(r, Event.FAIL, error=f"storage unavailable: {exc}")
        except TransitionRefused:
            return False  # ended meanwhile

    try:
        store.update(tenant, job_id, change)
    except Exception:
        log.exception("job %s: could not record the failure", job_id)
    live.forget_active(job_id)


@celery_app.task(name=TASK_RECOVER)
def recover() -> list[str]:
    """One orphan-recovery pass on demand (the reaper thread runs it periodically)."""
    store, live = resources()
    return recover_orphans(store, live, enqueue)


_reaper: Reaper | None = None


@worker_init.connect
def _lower_priority(**_kw) -> None:
    """Before the pool forks: the worker yields the CPU to the API (GEOLA_WORKER_NICE)."""
    if _settings.worker_nice:
        lower_priority(_settings.worker_nice)
    sweep(_settings.temp_dir)  # temp folders of workers and APIs that were killed


def _reaper_resources() -> tuple[JobStore, Live]:
    """Each reaper pass also removes the temp folders of pool children that died."""
    sweep(_settings.temp_dir)
    return resources()


@worker_ready.connect
def _start_reaper(**_kw) -> None:
    global _reaper
    from .retention import Sweeper  # expired jobs, in the same loop

    _reaper = Reaper(_reaper_resources, enqueue, _settings.recovery_interval_s, Sweeper(_settings))
    _reaper.start()


@worker_shutdown.connect
def _stop_reaper(**_kw) -> None:
    if _reaper is not None:
        _reaper.stopped.set()
