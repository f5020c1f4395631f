"""The FastAPI application: ``uvicorn service.api.main:app``."""

from __future__ import annotations

import math
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from core.config import Settings, get_settings
from core.jobs import JobStore
from core.live import Live
from core.storage import make_storage
from core.tasks import make_celery

from ..dashboard import mount as mount_dashboard
from ..keys import KeyRegistry
from ..metrics import install as install_metrics
from .deps import Services
from .routes import downloads, health, jobs, uploads


def make_services(settings: Settings) -> Services:
    storage = make_storage(settings)
    live = Live.from_settings(settings)
    return Services(
        settings=settings,
        storage=storage,
        live=live,
        store=JobStore(storage, live),
        keys=KeyRegistry(storage, settings.api_keys, cache_s=settings.key_cache_s),
        celery=make_celery(settings),
    )


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app; clients and servers are made in the lifespan (not at import)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.services = make_services(settings or get_settings())
        yield

    app = FastAPI(
        title="geola reconstruction service",
        version="1",
        summary="Upload LiDAR scans, poll reconstruction jobs, download meshes.",
        lifespan=lifespan,
    )
    app.add_exception_handler(RequestValidationError, _invalid_request)
    app.include_router(jobs.router)
    app.include_router(uploads.router)
    app.include_router(downloads.router)
    app.include_router(health.router)
    mount_dashboard(app)  # GET / and its static files (service/dashboard/)
    install_metrics(app)  # GET /metrics, request timings (service/metrics.py)
    return app


def _finite(value: Any) -> Any:
    """JSON cannot hold NaN or infinities: name them (they reach here as refused inputs)."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


async def _invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
    """FastAPI's 422, but with a refused NaN or Infinity (Python's JSON reads those
    literals) in the body spelt out instead of failing the response with a 500."""
    return JSONResponse(
        status_code=422, content={"detail": _finite(jsonable_encoder(exc.errors()))}
    )


app = create_app()
