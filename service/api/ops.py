"""Operations wiring of the API: JSON logs, the request id, the webhook secret route.

``X-Request-ID``: a client's value (1-128 of ``A-Za-z0-9._:-``) is kept, anything
else is replaced by a new random id; it is returned in the response header, named
in every log line of the request (``core/logging.py``; the uvicorn access log
included) and carried to the worker in the headers of the tasks it sends.
"""

from __future__ import annotations

import re
import secrets

from fastapi import APIRouter, FastAPI
from pydantic import BaseModel

from core.logging import context, install_celery, setup
from core.webhooks import SIGNATURE_HEADER, tenant_secret

from .deps import ServicesDep, TenantDep
from .errors import responses

REQUEST_ID = "X-Request-ID"
_RID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")
_JOB = re.compile(r"^/v1/(?:jobs|uploads)/([0-9a-f]{20})(?:/|$)")


class RequestIdMiddleware:
    """Pure ASGI (streamed bodies pass untouched): a log context per request."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        given = next((v for k, v in scope["headers"] if k == b"x-request-id"), b"").decode(
            "latin-1"
        )
        rid = given if _RID.match(given) else secrets.token_hex(16)
        m = _JOB.match(scope.get("path", ""))

        async def send_with_id(message):
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                headers.append((b"x-request-id", rid.encode()))
                message = {**message, "headers": headers}
            await send(message)

        with context(request_id=rid, job_id=m.group(1) if m else None):
            await self.app(scope, receive, send_with_id)


class WebhookSecret(BaseModel):
    secret: str
    header: str
    scheme: str
    tolerance_s: int


router = APIRouter(prefix="/v1/webhooks", tags=["webhooks"])


@router.get(
    "/secret",
    response_model=WebhookSecret,
    summary="Your tenant's webhook signing secret, and how deliveries are signed",
    responses=responses(),
)
def webhook_secret(services: ServicesDep, tenant: TenantDep) -> WebhookSecret:
    s = services.settings
    return WebhookSecret(
        secret=tenant_secret(s, services.storage, tenant),
        header=SIGNATURE_HEADER,
        scheme="t=<unix seconds>,v1=<hex HMAC-SHA256(secret, f'{t}.{body}')>",
        tolerance_s=s.webhook_tolerance_s,
    )


def install(app: FastAPI, settings) -> None:
    setup(settings)
    install_celery(configure_logging=False)
    app.add_middleware(RequestIdMiddleware)
    app.include_router(router)
