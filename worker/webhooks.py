"""``geola.webhook`` (cpu queue): POST a finished job's record to its callback URL.

The body was fixed when the job ended (``core.webhooks.job_ended``); each attempt
signs it afresh (the timestamp is the attempt's), records itself on the job, and
a failure (no answer, or not 2xx) is retried with exponential backoff as a Celery
retry, i.e. a new broker message that outlives a restart of this worker.
"""

from __future__ import annotations

import json
import logging
import random

from core.config import get_settings
from core.jobs import WebhookAttempt, now_iso
from core.tasks import TASK_WEBHOOK
from core.webhooks import deliver, tenant_secret

from .app import celery_app
from .tasks import resources

log = logging.getLogger("geola.worker")
_settings = get_settings()


def backoff(settings, attempt: int) -> float:
    """Seconds before attempt ``attempt + 1`` (``attempt`` >= 1 failed), +-20 % jitter."""
    base = min(settings.webhook_backoff_max_s, settings.webhook_backoff_s * 2 ** (attempt - 1))
    return base * random.uniform(0.8, 1.2)


@celery_app.task(
    name=TASK_WEBHOOK,
    bind=True,
    acks_late=True,
    reject_on_worker_lost=True,
    max_retries=max(0, _settings.webhook_max_attempts - 1),
)
def deliver_webhook(self, tenant: str, job_id: str, body: str) -> str:
    store, _live = resources()
    rec = store.get(tenant, job_id)
    if rec is None or not rec.callback_url:
        return "skipped: job deleted or no callback"
    sent = json.loads(body)
    attempt = self.request.retries + 1
    status, error, seconds = deliver(
        rec.callback_url,
        body,
        secret=tenant_secret(_settings, store.storage, tenant),
        state=sent["state"],
        delivery=f"{job_id}.{sent['state']}.{sent.get('finished_at') or ''}",
        timeout=_settings.webhook_timeout_s,
    )
    entry = WebhookAttempt(
        attempt=attempt, at=now_iso(), state=sent["state"], status=status, error=error,
        seconds=round(seconds, 4),
    )  # fmt: skip

    def record(r):
        r.webhooks.append(entry)
        return r

    store.update(tenant, job_id, record)
    if error is None:
        log.info("job %s: webhook delivered (attempt %d, HTTP %s)", job_id, attempt, status)
        return f"delivered: {status}"
    if self.request.retries >= self.max_retries:
        log.warning("job %s: webhook gave up after %d attempts: %s", job_id, attempt, error)
        return f"gave up: {error}"
    delay = backoff(_settings, attempt)
    log.info(
        "job %s: webhook attempt %d failed (%s), retry in %.1f s", job_id, attempt, error, delay
    )
    raise self.retry(countdown=delay)
