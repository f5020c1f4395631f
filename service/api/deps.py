"""Shared dependencies: the service container and the tenant of the caller's API key."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Request, Security
from fastapi.concurrency import run_in_threadpool
from fastapi.security import APIKeyHeader

from core import quotas
from core.config import Settings
from core.jobs import JobStore
from core.live import Live
from core.logging import bind
from core.storage import Storage
from core.tasks import send_reconstruct

from ..keys import STALE, KeyRegistry
from .limits import check_rate, rate_limited


@dataclass
class Services:
    """Everything a request handler needs, made once in the app's lifespan."""

    settings: Settings
    storage: Storage
    live: Live
    store: JobStore
    keys: KeyRegistry
    celery: object  # celery.Celery, used to send tasks only
    aio_redis: object | None = None  # redis.asyncio.Redis for status polls (Live.async_client)

    def enqueue(self, tenant: str, job_id: str) -> None:
        self.live.track_active(job_id, tenant)
        quotas.track(self.live, tenant, job_id)  # a concurrency slot until the job ends
        send_reconstruct(self.celery, self.settings, tenant, job_id)


async def get_services(request: Request) -> Services:
    """Async (as every dependency without I/O): a sync one costs a thread hand-off."""
    return request.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]

api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="your API key")


async def get_tenant(
    services: ServicesDep, key: Annotated[str | None, Security(api_key_header)] = None
) -> str:
    """The caller's tenant. Runs on the event loop: the key is looked up in the cached
    registry, and only a registry re-read or a rate-limit check (Redis) goes to a
    thread, so a status poll pays no hand-off for its authentication."""
    tenant = services.keys.cached_tenant(key)
    if tenant is STALE:
        tenant = await run_in_threadpool(services.keys.tenant_for, key)
    if tenant is None:
        raise HTTPException(
            status_code=401,
            detail="missing API key (X-API-Key header)" if not key else "invalid API key",
            headers={"WWW-Authenticate": "APIKey"},
        )
    bind(tenant=tenant)  # the request's log lines name it
    if rate_limited(services, tenant):
        await run_in_threadpool(check_rate, services, tenant)  # 429 past the tenant's rate
    return tenant


TenantDep = Annotated[str, Depends(get_tenant)]
