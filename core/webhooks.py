"""Completion webhooks: a job with a ``callback_url`` is POSTed its public record on
every terminal state (succeeded, degraded, failed, cancelled).

- **Where**: :meth:`core.jobs.JobStore.update` sees every write that moves a job
  into a terminal state (every state change goes through ``core.lifecycle.apply``
  inside ``update``) and calls :func:`job_ended`, which queues one
  ``geola.webhook`` task (cpu queue) with the body fixed at that moment; the
  worker (``worker/webhooks.py``) POSTs it and retries with exponential backoff
  (``GEOLA_WEBHOOK_BACKOFF_S`` x 2^(n-1), capped at ``GEOLA_WEBHOOK_BACKOFF_MAX_S``,
  ``GEOLA_WEBHOOK_MAX_ATTEMPTS`` in all) as Celery retries, i.e. broker messages
  that outlive a worker restart. Every attempt is appended to the record's
  ``webhooks`` (attempt, time, state, HTTP status or error, seconds).
- **Signature**: ``X-Geola-Signature: t=<unix seconds>,v1=<hex>`` where hex is
  HMAC-SHA256 over ``f"{t}.{body}"`` under the tenant's secret; ``t`` is the time
  of the attempt. A receiver recomputes it, compares in constant time and refuses
  a ``t`` older than its replay window (:func:`verify`, 300 s by default,
  ``GEOLA_WEBHOOK_TOLERANCE_S``); ``X-Geola-Delivery`` (job id, state and end
  time) is the same for every attempt of one delivery, for de-duplication.
- **Secrets**: derived, never stored per tenant: HMAC-SHA256(master,
  ``"geola-webhook:" + tenant``), prefixed ``whsec_``. The master is
  ``GEOLA_WEBHOOK_SECRET`` or, when unset, 32 random bytes kept in storage at
  ``_system/webhook-master.key`` (made on first use). A tenant reads its secret
  with ``GET /v1/webhooks/secret``; changing the master rotates every tenant's.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import secrets
import time
from typing import Any

from .jobs import JobRecord
from .storage import NotFound, Storage

log = logging.getLogger("geola.webhooks")

MASTER_KEY = "_system/webhook-master.key"
SIGNATURE_HEADER = "X-Geola-Signature"
DELIVERY_HEADER = "X-Geola-Delivery"
EVENT_HEADER = "X-Geola-Event"
MAX_URL_LENGTH = 2048


def public_record(rec: JobRecord, *, base: str = "") -> dict[str, Any]:
    """The job as clients see it (``JobPublic``): no storage keys, no tenant, no worker;
    artifacts with their download URLs."""
    data = rec.model_dump(mode="json", exclude={"tenant", "worker"})
    data["input"] = {k: v for k, v in data["input"].items() if k != "key"}
    if data.get("gt"):
        data["gt"] = {k: v for k, v in data["gt"].items() if k != "key"}
    arts = []
    for a in rec.artifacts:
        url = None
        if "/" in a.name:  # a tiled job's per-tile outputs
            url = f"{base}/v1/jobs/{rec.id}/artifacts/{a.name}"
        elif a.kind == "mesh":
            url = f"{base}/v1/jobs/{rec.id}/mesh?format={a.name.rsplit('.', 1)[-1]}"
        elif a.kind == "report":
            url = f"{base}/v1/jobs/{rec.id}/report"
        arts.append({"name": a.name, "kind": a.kind, "bytes": a.bytes, "url": url})
    data["artifacts"] = arts
    return data


def webhook_body(rec: JobRecord) -> str:
    """What a delivery POSTs: the public record without the delivery log itself."""
    data = public_record(rec)
    data.pop("webhooks", None)
    return json.dumps(data, separators=(",", ":"))


def check_callback_url(url: str | None) -> str | None:
    """An http(s) URL with a host, at most :data:`MAX_URL_LENGTH` chars; ValueError else."""
    from urllib.parse import urlsplit

    if url is None or not str(url).strip():
        return None
    url = str(url).strip()
    if len(url) > MAX_URL_LENGTH:
        raise ValueError(f"callback_url is longer than {MAX_URL_LENGTH} characters")
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ValueError("callback_url must be an http:// or https:// URL with a host")
    if parts.username or parts.password:
        raise ValueError("callback_url must not carry credentials")
    return url


# secrets ---------------------------------------------------------------------
_masters: dict[int, bytes] = {}


def master_secret(settings, storage: Storage) -> bytes:
    if settings.webhook_secret:
        return settings.webhook_secret.encode()
    pid = os.getpid()
    if pid not in _masters:
        try:
            raw = storage.get_bytes(MASTER_KEY)
        except NotFound:
            raw = secrets.token_hex(32).encode()
            storage.put_bytes(MASTER_KEY, raw)
            raw = storage.get_bytes(MASTER_KEY)  # a concurrent first writer wins for both
        _masters[pid] = raw.strip()
    return _masters[pid]


def tenant_secret(settings, storage: Storage, tenant: str) -> str:
    digest = hmac.new(
        master_secret(settings, storage), b"geola-webhook:" + tenant.encode(), "sha256"
    )
    return "whsec_" + digest.hexdigest()


def sign(secret: str, body: bytes | str, *, t: int | None = None) -> str:
    """The ``X-Geola-Signature`` value for ``body`` at time ``t`` (now)."""
    t = int(time.time()) if t is None else int(t)
    raw = body.encode() if isinstance(body, str) else body
    mac = hmac.new(secret.encode(), f"{t}.".encode() + raw, hashlib.sha256).hexdigest()
    return f"t={t},v1={mac}"


def verify(
    secret: str, body: bytes | str, header: str | None, *, tolerance_s: float = 300, now=None
) -> bool:
    """A receiver's check: the signature matches ``body`` and its timestamp is within
    ``tolerance_s`` of ``now`` (the replay window)."""
    if not header:
        return False
    fields = dict(p.split("=", 1) for p in header.split(",") if "=" in p)
    try:
        t = int(fields["t"])
    except (KeyError, ValueError):
        return False
    now = time.time() if now is None else now
    if abs(now - t) > tolerance_s:
        return False
    expected = sign(secret, body, t=t).split("v1=", 1)[1]
    return hmac.compare_digest(expected, fields.get("v1", ""))


# the end of a job ----------------------------------------------------------------
_apps: dict[int, Any] = {}


def _celery():
    from .config import get_settings
    from .tasks import make_celery

    pid = os.getpid()
    if pid not in _apps:
        _apps[pid] = make_celery(get_settings())
    return _apps[pid]


def job_ended(store, rec: JobRecord) -> None:
    """``rec`` was just written in a terminal state: release its quota slot and queue
    its webhook. Never raises (the state change is already stored)."""
    from .config import get_settings
    from .quotas import release

    try:
        if store.live is not None:
            release(store.live, rec.tenant, rec.id)
    except Exception:
        log.warning("job %s: could not release its quota slot", rec.id, exc_info=True)
    if not rec.callback_url:
        return
    try:
        from .tasks import send_webhook

        send_webhook(_celery(), get_settings(), rec.tenant, rec.id, webhook_body(rec))
    except Exception:
        log.exception("job %s: could not queue its webhook", rec.id)


def deliver(url: str, body: str, *, secret: str, state: str, delivery: str, timeout: float):
    """One POST; returns (status or None, error or None, seconds). 2xx is a success."""
    import httpx

    headers = {
        "Content-Type": "application/json",
        "User-Agent": "geola-webhook/1",
        SIGNATURE_HEADER: sign(secret, body),
        DELIVERY_HEADER: delivery,
        EVENT_HEADER: f"job.{state}",
    }
    t0 = time.perf_counter()
    try:
        r = httpx.post(url, content=body.encode(), headers=headers, timeout=timeout)
    except httpx.HTTPError as exc:
        return None, f"{type(exc).__name__}: {exc}"[:500], time.perf_counter() - t0
    err = None if 200 <= r.status_code < 300 else f"HTTP {r.status_code}"
    return r.status_code, err, time.perf_counter() - t0
