"""Quotas and rate limits per tenant: 429 with ``Retry-After`` in the one error model.

- requests per second: a token bucket in Redis per tenant (``GEOLA_RATE_LIMIT_RPS``
  refill, ``GEOLA_RATE_LIMIT_BURST`` size), taken by every authenticated request
  (``deps.get_tenant``); ``{"error": "rate_limited"}``, Retry-After = seconds
  until a token is back;
- concurrent jobs: unfinished (queued or running) jobs per tenant
  (``GEOLA_MAX_CONCURRENT_JOBS``), checked before a submission's body is read, at
  presigned upload create and complete, and at retry; ``{"error": "quota_exceeded"}``,
  Retry-After ``CONCURRENCY_RETRY_S``;
- submitted bytes per UTC day (``GEOLA_MAX_DAILY_UPLOAD_BYTES``): checked against
  ``Content-Length`` (or the declared size of a presigned upload) before reading,
  and against the real size after; counted once a scan is accepted;
  ``quota_exceeded``, Retry-After = seconds to the next UTC midnight.

Per-tenant overrides: ``GEOLA_TENANT_LIMITS``. Redis down: limits are not enforced
(reads keep answering from storage, as everywhere else); the routes that need
Redis answer 503 anyway.
"""

from __future__ import annotations

import logging
import math

import redis
from fastapi import HTTPException

from core import quotas
from core.jobs import TERMINAL

log = logging.getLogger("geola.api")
CONCURRENCY_RETRY_S = 10


class LimitExceeded(HTTPException):
    """A 429 whose body's ``error`` is ``code`` (rate_limited, quota_exceeded)."""

    def __init__(self, code: str, detail: str, retry_after: float) -> None:
        super().__init__(429, detail, headers={"Retry-After": str(max(1, math.ceil(retry_after)))})
        self.code = code


def rate_limited(services, tenant: str) -> bool:
    """Does a rate limit apply to ``tenant`` (a rate and a burst both set)?"""
    s = services.settings
    return bool(s.limit(tenant, "rate_limit_rps") and s.limit(tenant, "rate_limit_burst"))


def check_rate(services, tenant: str) -> None:
    s = services.settings
    rate, burst = s.limit(tenant, "rate_limit_rps"), s.limit(tenant, "rate_limit_burst")
    if not rate or not burst:
        return
    try:
        wait = quotas.take_token(services.live, tenant, rate=rate, burst=burst)
    except redis.RedisError:
        return
    if wait:
        raise LimitExceeded(
            "rate_limited",
            f"more than {rate:g} requests/s (burst {burst:g}) for tenant {tenant}",
            wait,
        )


def unfinished_jobs(services, tenant: str, *, stop_at: int) -> int:
    """The tenant's queued or running jobs (up to ``stop_at``); stale entries are dropped."""
    n = 0
    for job_id in sorted(quotas.active_ids(services.live, tenant)):
        rec = services.store.get(tenant, job_id)
        if rec is None or rec.state in TERMINAL:
            quotas.release(services.live, tenant, job_id)
            continue
        n += 1
        if n >= stop_at:
            break
    return n


def check_concurrent(services, tenant: str) -> None:
    limit = int(services.settings.limit(tenant, "max_concurrent_jobs"))
    if not limit:
        return
    try:
        n = unfinished_jobs(services, tenant, stop_at=limit)
    except redis.RedisError:
        return
    if n >= limit:
        raise LimitExceeded(
            "quota_exceeded",
            f"tenant {tenant} has {n} unfinished jobs, the most allowed at once is {limit}",
            CONCURRENCY_RETRY_S,
        )


def check_bytes(services, tenant: str, incoming: int) -> None:
    limit = int(services.settings.limit(tenant, "max_daily_upload_bytes"))
    if not limit:
        return
    try:
        used = quotas.bytes_today(services.live, tenant)
    except redis.RedisError:
        return
    if used + incoming > limit:
        raise LimitExceeded(
            "quota_exceeded",
            f"tenant {tenant} submitted {used} bytes today (UTC); {incoming} more would exceed "
            f"the daily quota of {limit}",
            quotas.seconds_to_midnight(),
        )


def check_submit(services, tenant: str, incoming: int = 0) -> None:
    """Before a new job: a free concurrency slot and room for ``incoming`` bytes."""
    check_concurrent(services, tenant)
    check_bytes(services, tenant, incoming)


def count_bytes(services, tenant: str, n: int) -> None:
    try:
        quotas.add_bytes(services.live, tenant, n)
    except redis.RedisError:
        log.warning("could not count %d bytes for tenant %s", n, tenant)
