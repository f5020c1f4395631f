"""Celery worker: runs the reconstruction pipeline for queued jobs."""
