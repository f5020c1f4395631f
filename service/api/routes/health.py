"""Liveness and readiness: broker, storage and worker state."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Any, Literal

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from ..deps import Services, ServicesDep

router = APIRouter(tags=["health"])
_workers_cache: dict = {"at": -1e9, "value": None}


class Health(BaseModel):
    status: Literal["ok"]


@router.get("/healthz", summary="Liveness: the API process answers", response_model=Health)
def healthz() -> dict:
    return {"status": "ok"}


def _workers(services: Services) -> dict:
    """Workers that answer a Celery ping (cached 5 s: a ping costs up to a second)."""
    now = time.monotonic()
    if now - _workers_cache["at"] < 5 and _workers_cache["value"] is not None:
        return _workers_cache["value"]
    try:
        replies = services.celery.control.inspect(timeout=0.8).ping() or {}
        value = {"ok": bool(replies), "count": len(replies), "names": sorted(replies)}
    except Exception as exc:
        value = {"ok": False, "count": 0, "names": [], "error": str(exc)}
    _workers_cache.update(at=now, value=value)
    return value


class ReadyCheck(BaseModel):
    ok: bool
    error: str | None = None
    latency_ms: float | None = None


class Readiness(BaseModel):
    status: Literal["ready", "unready"]
    broker: dict[str, Any]
    storage: dict[str, Any]
    workers: dict[str, Any]


#: /readyz answers within this, whatever hangs (a check still running counts as down).
READY_DEADLINE_S = 1.5
_pool = ThreadPoolExecutor(max_workers=6, thread_name_prefix="geola-readyz")


def _timed(fn) -> dict:
    t = time.perf_counter()
    out = fn() or {}
    return {"ok": True, "latency_ms": round(1000 * (time.perf_counter() - t), 2), **out}


@router.get(
    "/readyz",
    summary="Readiness: broker and storage reachable; workers listed (answers within 2 s)",
    response_model=Readiness,
    responses={503: {"model": Readiness, "description": "broker or storage down or hung"}},
)
def readyz(services: ServicesDep) -> JSONResponse:
    """503 when the broker or the storage is down, or gives no answer within
    1.5 s (each check runs in its own thread; a hung one is abandoned). No worker
    is not "unready" for the API (jobs queue up), but it is shown."""
    futures = {
        "broker": _pool.submit(_timed, lambda: (services.live.ping(), None)[1]),
        "storage": _pool.submit(_timed, services.storage.check),
        "workers": _pool.submit(_workers, services),
    }
    deadline = time.monotonic() + READY_DEADLINE_S
    out: dict = {}
    for name, fut in futures.items():
        try:
            out[name] = fut.result(timeout=max(0.0, deadline - time.monotonic()))
        except FutureTimeout:
            out[name] = {"ok": False, "error": f"no answer within {READY_DEADLINE_S} s"}
        except Exception as exc:
            out[name] = {"ok": False, "error": f"{type(exc).__name__}: {exc}"[:300]}
    if not out["broker"]["ok"]:
        out["workers"] = {"ok": False, "count": 0, "names": []}
    ready = out["broker"]["ok"] and out["storage"]["ok"]
    out["status"] = "ready" if ready else "unready"
    return JSONResponse(out, status_code=200 if ready else 503)
