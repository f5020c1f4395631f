"""One error body for every 4xx/5xx: ``{"error": code, "detail": message}``.

``install(app)`` maps HTTPException, request validation errors, Redis outages
(503 with ``Retry-After``: routes that need Redis never answer 500), storage
timeouts (503) and anything unexpected (500, logged) onto :class:`ErrorBody`;
:data:`RESPONSES` documents them in the OpenAPI schema of every route.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("geola.api")

#: Seconds a client is asked to wait after a 503.
RETRY_AFTER_S = 5

CODES = {
    400: "bad_request",
    401: "unauthorized",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    410: "gone",
    413: "too_large",
    422: "invalid",
    429: "too_many_requests",  # the body names the limit: rate_limited, quota_exceeded
    500: "internal",
    501: "not_implemented",
    503: "unavailable",
}


class ErrorBody(BaseModel):
    """Every error answer."""

    error: str = Field(description="a stable code: " + ", ".join(sorted(set(CODES.values()))))
    detail: str = Field(description="what went wrong, for a person")


def _doc(description: str) -> dict:
    return {"model": ErrorBody, "description": description}


#: Responses shared by the routes (OpenAPI), by status code.
ERRORS: dict[int, dict] = {
    400: _doc("the body could not be read as JSON (not UTF-8, not JSON at all)"),
    401: _doc("missing or unknown API key"),
    404: _doc("no such job (or not yours)"),
    409: _doc("the job is not in a state that allows this"),
    410: _doc("gone: the job of this upload was deleted"),
    413: _doc("upload too large"),
    422: _doc("invalid request, file or option"),
    429: _doc("a rate limit or quota of your tenant: retry after Retry-After s"),
    501: _doc("not available on this storage backend"),
    503: _doc("Redis, storage or validation unavailable for now: retry after Retry-After s"),
}


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The documented error responses of a route: 401, 422, 429, 503 always, plus ``codes``."""
    return {c: ERRORS[c] for c in sorted({401, 422, 429, 503, *codes})}


def error(
    status: int, detail: str, headers: dict | None = None, *, code: str | None = None
) -> JSONResponse:
    return JSONResponse(
        {"error": code or CODES.get(status, "error"), "detail": detail},
        status_code=status,
        headers=headers,
    )


async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    if len(detail) > 500:
        detail = detail[:500] + "..."  # never echo a huge input back
    return error(
        exc.status_code, detail, getattr(exc, "headers", None), code=getattr(exc, "code", None)
    )


async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
    """FastAPI's 422 in the one error model: ``detail`` lists each field and reason
    (a refused NaN or Infinity spelt out, never failing the response)."""
    parts = []
    for e in exc.errors():
        loc = ".".join(str(x) for x in e.get("loc", ()) if x != "body") or "body"
        parts.append(f"{loc}: {e.get('msg', 'invalid')}")
    return error(422, "; ".join(parts)[:2000] or "invalid request")


def _unavailable(what: str):
    async def handler(request: Request, exc: Exception) -> JSONResponse:
        log.warning("%s unavailable for %s %s: %s", what, request.method, request.url.path, exc)
        return error(
            503,
            f"{what} is unavailable ({type(exc).__name__}); retry in {RETRY_AFTER_S} s",
            {"Retry-After": str(RETRY_AFTER_S)},
        )

    return handler


async def _internal(request: Request, exc: Exception) -> JSONResponse:
    if isinstance(exc, MemoryError):
        return error(413, "the request needs more memory than the service grants")
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return error(500, f"internal error ({type(exc).__name__})")


def install(app: FastAPI) -> None:
    import redis

    from core.storage import TransientStorageError

    app.add_exception_handler(StarletteHTTPException, _http)
    app.add_exception_handler(HTTPException, _http)
    app.add_exception_handler(RequestValidationError, _invalid)
    app.add_exception_handler(redis.RedisError, _unavailable("the job queue (Redis)"))
    app.add_exception_handler(TimeoutError, _unavailable("a job lock (Redis)"))
    app.add_exception_handler(TransientStorageError, _unavailable("storage"))
    app.add_exception_handler(Exception, _internal)
