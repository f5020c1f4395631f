"""The FastAPI application: ``uvicorn service.api.main:app``."""

from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi_offline import FastAPIOffline

from core.config import Settings, get_settings
from core.jobs import JobStore
from core.live import Live
from core.storage import make_storage
from core.tasks import make_celery
from core.tempdir import process_dir, sweep

from ..dashboard import mount as mount_dashboard
from ..keys import KeyRegistry
from ..metrics import install as install_metrics
from .deps import Services
from .errors import install as install_errors
from .ops import install as install_ops
from .routes import downloads, health, jobs, uploads


def make_services(settings: Settings) -> Services:
    storage = make_storage(settings, api=True)
    live = Live.from_settings(settings)
    return Services(
        settings=settings,
        storage=storage,
        live=live,
        store=JobStore(storage, live),
        keys=KeyRegistry(storage, settings.api_keys, cache_s=settings.key_cache_s),
        celery=make_celery(settings),
        aio_redis=live.async_client(settings),  # made in the lifespan: the serving loop's
    )


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app; clients and servers are made in the lifespan (not at import)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.services = make_services(settings or get_settings())
        temp = app.state.services.settings.temp_dir
        sweep(temp)  # folders of API/worker processes that died (SIGKILL) with temp files
        process_dir(temp, "api")
        yield
        await app.state.services.aio_redis.aclose()

    app = FastAPIOffline(  # /docs and /redoc with the package's Swagger UI files, no CDN
        title="geola reconstruction service",
        version="1",
        summary="Upload LiDAR scans, poll reconstruction jobs, download meshes.",
        lifespan=lifespan,
    )
    install_errors(app)  # one error body {"error", "detail"}; Redis down -> 503 (errors.py)
    app.include_router(jobs.router)
    app.include_router(uploads.router)
    app.include_router(downloads.router)
    app.include_router(health.router)
    mount_dashboard(app)  # GET / and its static files (service/dashboard/)
    install_metrics(app)  # GET /metrics, request timings (service/metrics.py)
    install_ops(app, settings or get_settings())  # JSON logs, X-Request-ID, webhook secret
    return app


app = create_app()
