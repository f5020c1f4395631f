"""Operations settings (webhooks, quotas, rate limits, retention, logs): a mixin of
:class:`core.config.Settings`, so they are read from the same ``GEOLA_*`` environment.

Every per-tenant value has a default here and may be overridden for one tenant
in ``GEOLA_TENANT_LIMITS`` (JSON ``{"acme": {"max_concurrent_jobs": 50,
"retention_s": 604800}}``); :meth:`OpsSettings.limit` reads the effective value.
A limit of 0 switches that limit off. docs/service.md lists them.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings

#: The names GEOLA_TENANT_LIMITS may override per tenant.
PER_TENANT = (
    "rate_limit_rps",
    "rate_limit_burst",
    "max_concurrent_jobs",
    "max_daily_upload_bytes",
    "retention_s",
)


class OpsSettings(BaseSettings):
    # webhooks (core/webhooks.py, worker/webhooks.py)
    webhook_secret: str | None = None  # master of the per-tenant secrets; None: one kept in storage
    webhook_max_attempts: int = 12
    webhook_backoff_s: float = 2.0  # attempt n waits backoff * 2**(n-1), capped
    webhook_backoff_max_s: float = 600.0
    webhook_timeout_s: float = 10.0
    webhook_tolerance_s: int = 300  # the replay window receivers should apply

    # quotas and rate limits per tenant (service/api/limits.py)
    rate_limit_rps: float = 20.0  # token bucket refill, requests per second
    rate_limit_burst: int = 40  # bucket size
    max_concurrent_jobs: int = 20  # queued + running
    max_daily_upload_bytes: int = 100 * 1024**3  # submitted bytes per UTC day
    tenant_limits: dict[str, dict[str, float]] = Field(default_factory=dict)

    # retention (worker/retention.py)
    retention_s: int = (
        30 * 86400
    )  # a job, its input and outputs are deleted this long after creation
    retention_sweep_interval_s: float = 3600.0

    # logs (core/logging.py)
    log_json: bool = True
    log_level: str = "INFO"

    @field_validator("tenant_limits", mode="before")
    @classmethod
    def _parse_limits(cls, value: object) -> object:
        if isinstance(value, str):
            value = json.loads(value) if value.strip() else {}
        for tenant, limits in dict(value).items():
            bad = set(limits) - set(PER_TENANT)
            if bad:
                raise ValueError(
                    f"GEOLA_TENANT_LIMITS[{tenant!r}]: unknown {sorted(bad)}; allowed: {PER_TENANT}"
                )
        return value

    def limit(self, tenant: str, name: str) -> float:
        """The effective per-tenant value of ``name`` (0: no limit)."""
        assert name in PER_TENANT, name
        return self.tenant_limits.get(tenant, {}).get(name, getattr(self, name))

    def expires_at(self, tenant: str, created_at: str) -> str | None:
        """When a job of ``tenant`` created at ``created_at`` (ISO) expires; None: never."""
        period = self.limit(tenant, "retention_s")
        if not period:
            return None
        created = datetime.fromisoformat(created_at.replace("Z", "+00:00"))
        return (
            (created + timedelta(seconds=float(period)))
            .astimezone(UTC)
            .isoformat(timespec="milliseconds")
            .replace("+00:00", "Z")
        )
