"""Requeue jobs whose worker died: record says running, but nobody holds the run lease.

With late acks Celery would redeliver such a job by itself, but only after the
broker's visibility timeout, which must exceed the longest job (hours). The
lease (refreshed every few seconds by the running worker) tells a dead worker
from a slow one within ``heartbeat_ttl_s``, so a restarted worker picks the job
up at once. A later redelivery of the original message then finds the job
finished (or leased) and does nothing.
"""

from __future__ import annotations

import logging
import threading

from core.jobs import TERMINAL, JobRecord, JobStore
from core.lifecycle import Event, allowed, apply

log = logging.getLogger("geola.worker")


def recover_orphans(store: JobStore, live, send) -> list[str]:
    """Requeue orphaned running jobs; ``send(tenant, job_id)`` enqueues one. Returns their ids."""
    requeued = []
    for job_id in sorted(live.active_jobs()):
        tenant = live.tenant_of(job_id)
        if tenant is None:
            live.forget_active(job_id)
            continue
        if live.run_owner(job_id) is not None:
            continue  # a live worker holds it
        flag = {}

        def change(r: JobRecord, flag=flag, job_id=job_id):
            if not allowed(r.state, Event.REQUEUE) or live.run_owner(job_id) is not None:
                return False
            if r.options.get("voxel") is not None:
                flag["tiled"] = True  # tiled jobs hold no lease: their tasks recover by redelivery
                return False
            apply(r, Event.REQUEUE, stage="requeued after worker loss")
            flag["requeue"] = True
            return r

        rec = store.update(tenant, job_id, change)
        if rec is None or rec.state in TERMINAL or flag.get("tiled"):
            live.forget_active(job_id)
            continue
        if flag.get("requeue"):
            send(tenant, job_id)
            requeued.append(job_id)
            log.warning("requeued orphaned job %s (tenant %s)", job_id, tenant)
    return requeued


def recover_from_storage(store: JobStore, live, send) -> list[str]:
    """Storage is the truth: after Redis lost its data (or at a worker's first pass),
    every queued or running job in storage that no live worker holds is queued again
    (a running one through the requeue transition) and tracked for the reaper.
    A message that survived as well is harmless: the second delivery is skipped."""
    requeued = []
    for tenant_dir in store.storage.list_dirs("jobs/"):
        tenant = tenant_dir.rstrip("/")
        try:
            ids = list(store.iter_ids(tenant))
        except ValueError:
            continue  # not a tenant folder
        for job_id in ids:
            rec = store.get(tenant, job_id)
            if rec is None or rec.state in TERMINAL or live.run_owner(job_id) is not None:
                continue

            def change(r: JobRecord, job_id=job_id):
                if r.state in TERMINAL or live.run_owner(job_id) is not None:
                    return False
                if allowed(r.state, Event.REQUEUE):
                    apply(r, Event.REQUEUE, stage="requeued after the live state was lost")
                return r

            rec = store.update(tenant, job_id, change)
            if rec is None or rec.state in TERMINAL:
                continue
            live.track_active(job_id, tenant)
            send(tenant, job_id)
            requeued.append(job_id)
            log.warning("recovered job %s (tenant %s) from storage", job_id, tenant)
    return requeued


class Reaper(threading.Thread):
    """Runs :func:`recover_orphans` every ``interval`` s in the worker's main process."""

    def __init__(self, make_resources, send, interval: float, sweeper=None) -> None:
        super().__init__(daemon=True, name="geola-reaper")
        self.make_resources, self.send, self.interval = make_resources, send, interval
        self.sweeper = sweeper  # worker.retention.Sweeper: expired jobs, same loop
        self.stopped = threading.Event()

    def run(self) -> None:
        while True:
            try:
                store, live = self.make_resources()
                if live.mark_epoch():  # Redis is new or came back empty
                    recover_from_storage(store, live, self.send)
                recover_orphans(store, live, self.send)
                if self.sweeper is not None:
                    self.sweeper.maybe_run(store, live)
            except Exception:
                log.warning("orphan recovery pass failed", exc_info=True)
            if self.stopped.wait(self.interval):
                return
