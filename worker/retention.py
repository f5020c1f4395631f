"""Retention: jobs, their input and outputs are deleted once ``expires_at`` has passed.

Every record gets ``expires_at`` = created + the tenant's ``retention_s``
(``GEOLA_RETENTION_S``, per tenant in ``GEOLA_TENANT_LIMITS``) when it is made;
records from before that field are judged by ``created_at`` + the same period.
:func:`sweep_expired` deletes each ended (terminal) job past it: its whole prefix
in storage (record, input, GT, meshes, report, preview, tiles) and its Redis
entries (progress, cancel flag, active and quota sets). A job still queued or
running is left until it ends. Stale presigned-upload records
(``uploads/<tenant>/<id>.json``) older than the period go too. Each worker's
reaper thread runs it every ``GEOLA_RETENTION_SWEEP_INTERVAL_S``; a Redis lock
lets one worker sweep at a time.
"""

from __future__ import annotations

import json
import logging
import time

from core import quotas
from core.jobs import TERMINAL, JobRecord, JobStore, parse_time

log = logging.getLogger("geola.worker")


def expiry(settings, rec: JobRecord) -> float | None:
    """Seconds since the epoch when ``rec`` expires; None: never."""
    at = rec.expires_at or settings.expires_at(rec.tenant, rec.created_at)
    return parse_time(at) if at else None


def sweep_expired(store: JobStore, live, settings, *, now: float | None = None) -> list[str]:
    """Delete every ended job past its ``expires_at``; returns their ids."""
    now = time.time() if now is None else now
    gone = []
    for tenant_dir in list(store.storage.list_dirs("jobs/")):
        tenant = tenant_dir.rstrip("/")
        try:
            ids = list(store.iter_ids(tenant))
        except ValueError:
            continue
        for job_id in ids:
            rec = store.get(tenant, job_id)
            if rec is None or rec.state not in TERMINAL:
                continue
            at = expiry(settings, rec)
            if at is None or at > now:
                continue
            with live.record_lock(job_id):
                current = store.get(tenant, job_id)
                if current is None or current.state not in TERMINAL:
                    continue  # retried meanwhile
                store.delete(tenant, job_id)
            live.clear_progress(job_id)
            live.clear_cancel(job_id)
            live.forget_active(job_id)
            quotas.release(live, tenant, job_id)
            gone.append(job_id)
            log.info("job %s (tenant %s) expired at %s: deleted", job_id, tenant, rec.expires_at)
    _sweep_uploads(store, settings, now)
    return gone


def _sweep_uploads(store: JobStore, settings, now: float) -> None:
    for tenant_dir in list(store.storage.list_dirs("uploads/")):
        tenant = tenant_dir.rstrip("/")
        period = settings.limit(tenant, "retention_s") if tenant else 0
        if not period:
            continue
        for obj in list(store.storage.list(f"uploads/{tenant}/")):
            try:
                up = json.loads(store.storage.get_bytes(obj.key))
            except Exception:
                continue
            if float(up.get("started", now)) + float(period) < now:
                store.storage.delete(obj.key)


class Sweeper:
    """Runs :func:`sweep_expired` at most every ``interval`` s (called from the reaper's loop)."""

    def __init__(self, settings) -> None:
        self.settings = settings
        self.next_at = 0.0

    def maybe_run(self, store: JobStore, live) -> list[str] | None:
        interval = self.settings.retention_sweep_interval_s
        if interval <= 0 or time.monotonic() < self.next_at:
            return None
        self.next_at = time.monotonic() + interval
        lock = live.r.lock(f"{live.p}retention-sweep", timeout=max(60.0, interval))
        if not lock.acquire(blocking=False):
            return None  # another worker is sweeping
        try:
            return sweep_expired(store, live, self.settings)
        finally:
            try:
                lock.release()
            except Exception:
                pass
