"""What the service (``service/``) and the workers (``worker/``) share, and nothing else.

The job record and its states (:mod:`core.jobs`), the lifecycle that changes
them (:mod:`core.lifecycle`), the storage backends and key layout
(:mod:`core.storage`), the live state in Redis (:mod:`core.live`), the
settings (:mod:`core.config`) and the Celery task names and app configuration
(:mod:`core.tasks`). Both sides import this package; neither imports the other.
"""
