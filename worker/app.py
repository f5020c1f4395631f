"""The worker's Celery application: ``celery -A worker.app worker -Q gpu,cpu -c 1``.

The configuration and the task names live in :mod:`core.tasks` (the API sends
tasks with the same configuration); this module adds the worker's tasks.
"""

from __future__ import annotations

from core.tasks import make_celery

celery_app = make_celery(include=["worker.tasks", "worker.tiled"])
app = celery_app
