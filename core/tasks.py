"""Celery task names, queues and the app configuration both sides need.

The API only sends tasks (by name, :func:`send_reconstruct`); the worker
(``worker.app``) registers them on an app made by :func:`make_celery`. The
configuration follows what behaved on these machines (docs/service.md): late
acks, requeue on a lost worker, prefetch 1, a visibility timeout longer than
the longest job, JSON only, no result backend (the job record is the result).
"""

from __future__ import annotations

from collections.abc import Sequence

from celery import Celery

from .config import Settings, get_settings

TASK_RECONSTRUCT = "geola.reconstruct"
TASK_RECOVER = "geola.recover"
TASK_TILE = "geola.tiled.tile"
TASK_MERGE = "geola.tiled.merge"
TASK_WEBHOOK = "geola.webhook"


def make_celery(settings: Settings | None = None, *, include: Sequence[str] = ()) -> Celery:
    """The Celery app; ``include`` names the modules that define its tasks (the worker's)."""
    settings = settings or get_settings()
    app = Celery("geola", broker=settings.redis_url, include=list(include))
    app.conf.update(
        task_serializer="json",
        accept_content=["json"],
        result_serializer="json",
        task_ignore_result=True,
        result_backend=None,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_track_started=False,
        worker_prefetch_multiplier=1,
        worker_max_tasks_per_child=50,
        worker_hijack_root_logger=False,
        broker_connection_retry_on_startup=True,
        broker_connection_timeout=2,  # a send while Redis is down fails within seconds
        task_publish_retry_policy={"max_retries": 2, "interval_start": 0, "interval_step": 0.5},
        broker_transport_options={
            "visibility_timeout": settings.visibility_timeout_s,
            "global_keyprefix": settings.redis_prefix + "celery:",
        },
        task_time_limit=settings.job_time_limit_s + 60,
        task_soft_time_limit=settings.job_time_limit_s,
        task_default_queue=settings.queue_cpu,
        task_routes={
            TASK_RECONSTRUCT: {"queue": settings.queue_gpu},
            TASK_RECOVER: {"queue": settings.queue_cpu},
            TASK_TILE: {"queue": settings.queue_gpu},
            TASK_MERGE: {"queue": settings.queue_cpu},
            TASK_WEBHOOK: {"queue": settings.queue_cpu},
        },
    )
    return app


def send_reconstruct(app: Celery, settings: Settings, tenant: str, job_id: str) -> None:
    """Queue a job on the gpu queue (the worker routes tiled jobs from there)."""
    app.send_task(TASK_RECONSTRUCT, args=[tenant, job_id], queue=settings.queue_gpu)


def send_tile(app: Celery, settings: Settings, tenant: str, job_id: str, name: str) -> None:
    app.send_task(TASK_TILE, args=[tenant, job_id, name], queue=settings.queue_gpu)


def send_merge(app: Celery, settings: Settings, tenant: str, job_id: str) -> None:
    app.send_task(TASK_MERGE, args=[tenant, job_id], queue=settings.queue_cpu)


def send_webhook(app: Celery, settings: Settings, tenant: str, job_id: str, body: str) -> None:
    """Queue the delivery of a finished job's record (``body``, signed at each attempt)."""
    app.send_task(TASK_WEBHOOK, args=[tenant, job_id, body], queue=settings.queue_cpu)
