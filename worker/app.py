"""The Celery application, made once from the service settings.

``celery -A worker.app worker -Q gpu,cpu -c 1`` runs it. The configuration
follows what behaved on these machines (docs/service.md): late acks, requeue
on a lost worker, prefetch 1, a visibility timeout longer than the longest
job, JSON only, no result backend (the job record is the result).
"""

from __future__ import annotations

from celery import Celery

from service.config import get_settings

TASK_RECONSTRUCT = "geola.reconstruct"
TASK_RECOVER = "geola.recover"


def make_celery(settings=None) -> Celery:
    settings = settings or get_settings()
    app = Celery("geola", broker=settings.redis_url, include=["worker.tasks", "worker.tiled"])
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
        },
    )
    return app


celery_app = make_celery()
app = celery_app
