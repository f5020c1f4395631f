"""The worker's Celery application: ``celery -A worker.app worker -Q gpu,cpu -c 1``.

The configuration and the task names live in :mod:`core.tasks` (the API sends
tasks with the same configuration); this module adds the worker's tasks.
"""

from __future__ import annotations

from core.logging import install_celery
from core.tasks import make_celery

install_celery()  # JSON logs, the request id from the task headers (core/logging.py)
celery_app = make_celery(include=["worker.tasks", "worker.tiled", "worker.webhooks"])
app = celery_app
