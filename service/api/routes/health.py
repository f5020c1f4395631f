"""Liveness and readiness: broker, storage and worker state."""

from __future__ import annotations

import time

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from ..deps import Services, ServicesDep

router = APIRouter(tags=["health"])
_workers_cache: dict = {"at": -1e9, "value": None}


@router.get("/healthz", summary="Liveness: the API process answers")
def healthz() -> dict:
    return {"status": "ok"}


def _workers(services: Services) -> dict:
    """Workers that answer a Celery ping (cached 5 s: a ping costs up to a second)."""
    now = time.monotonic()
    if now - _workers_cache["at"] < 5 and _workers_cache["value"] is not None:
        return _workers_cache["value"]
    try:
        replies = services.celery.control.inspect(timeout=1.0).ping() or {}
        value = {"ok": bool(replies), "count": len(replies), "names": sorted(replies)}
    except Exception as exc:
        value = {"ok": False, "count": 0, "names": [], "error": str(exc)}
    _workers_cache.update(at=now, value=value)
    return value


@router.get("/readyz", summary="Readiness: broker and storage reachable; workers listed")
def readyz(services: ServicesDep) -> JSONResponse:
    """503 when the broker or the storage is down. No worker is not "unready" for
    the API (jobs queue up), but it is shown so an operator sees it."""
    out: dict = {}
    try:
        out["broker"] = {"ok": True, "latency_ms": round(1000 * services.live.ping(), 2)}
    except Exception as exc:
        out["broker"] = {"ok": False, "error": str(exc)}
    try:
        out["storage"] = {"ok": True, **services.storage.check()}
    except Exception as exc:
        out["storage"] = {"ok": False, "error": str(exc)}
    out["workers"] = (
        _workers(services) if out["broker"]["ok"] else {"ok": False, "count": 0, "names": []}
    )
    ready = out["broker"]["ok"] and out["storage"]["ok"]
    out["status"] = "ready" if ready else "unready"
    return JSONResponse(out, status_code=200 if ready else 503)
