"""Structured logs: one JSON object per line (time, level, logger, message,
request_id, job_id, tenant, and exc_info when there is one), in the API and the workers.

The context is one dict in a context variable: the API's request-id middleware
(``service/api/ops.py``) opens it per request, :func:`bind` fills it in place
(so a sync dependency running in a thread pool still reaches the request's
lines), and Celery carries the request id to the worker in the task headers
(``geola_request_id``, added to every message sent while a context is open, by
the API and by tasks that send tasks: tiles, merge, webhooks); the worker opens
a context per task with the id, the tenant and the job id from the task's
arguments. ``GEOLA_LOG_JSON=false`` gives plain text lines instead.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from contextlib import contextmanager
from contextvars import ContextVar

_ctx: ContextVar[dict | None] = ContextVar("geola_log_context", default=None)
FIELDS = ("request_id", "job_id", "tenant")
HEADER = "geola_request_id"


def current() -> dict:
    return dict(_ctx.get() or {})


def bind(**fields) -> None:
    """Add ``fields`` to the open context (in place), or open one."""
    ctx = _ctx.get()
    if ctx is None:
        _ctx.set({k: v for k, v in fields.items() if v is not None})
    else:
        ctx.update({k: v for k, v in fields.items() if v is not None})


def adopt_request_id(request_id: str | None) -> None:
    """Name ``request_id`` (a job record's) when the open context has none: a task sent
    again by the reaper or the recovery carries no header."""
    if request_id and not (_ctx.get() or {}).get("request_id"):
        bind(request_id=request_id)


@contextmanager
def context(**fields):
    token = _ctx.set({k: v for k, v in fields.items() if v is not None})
    try:
        yield _ctx.get()
    finally:
        _ctx.reset(token)


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        ctx = _ctx.get() or {}
        out = {
            "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        for k in FIELDS:
            out[k] = ctx.get(k)
        if record.exc_info:
            out["exc_info"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


class _TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        ctx = _ctx.get() or {}
        extra = " ".join(f"{k}={ctx[k]}" for k in FIELDS if ctx.get(k))
        return super().format(record) + (f" [{extra}]" if extra else "")


def setup(settings=None) -> None:
    """Root logger -> stderr, one JSON object per line; uvicorn's loggers (access log
    on, at INFO) go through it too."""
    if settings is None:
        from .config import get_settings

        settings = get_settings()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(
        JsonFormatter()
        if settings.log_json
        else _TextFormatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    )
    root = logging.getLogger()
    root.handlers = [handler]
    root.setLevel(settings.log_level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        lg = logging.getLogger(name)
        lg.handlers, lg.propagate = [], True
    logging.getLogger("uvicorn.access").setLevel(logging.INFO)


_celery_installed = False


def install_celery(*, configure_logging: bool = True) -> None:
    """Carry the request id in task headers; a context per task in the worker; and
    (``configure_logging``) let :func:`setup` configure the worker's logging."""
    global _celery_installed
    if _celery_installed:
        return
    _celery_installed = True
    from celery import signals

    @signals.before_task_publish.connect(weak=False)
    def _add_header(headers=None, **_kw) -> None:
        rid = (_ctx.get() or {}).get("request_id")
        if rid and headers is not None and not headers.get(HEADER):
            headers[HEADER] = rid

    @signals.task_prerun.connect(weak=False)
    def _open(task=None, args=None, **_kw) -> None:
        args = list(args or ())
        req = getattr(task, "request", None)
        rid = getattr(req, HEADER, None) or ((getattr(req, "headers", None) or {}).get(HEADER))
        fields = {"request_id": rid}
        if len(args) >= 2 and all(isinstance(a, str) for a in args[:2]):
            fields.update(tenant=args[0], job_id=args[1])
        _ctx.set({k: v for k, v in fields.items() if v is not None})

    @signals.task_postrun.connect(weak=False)
    def _close(**_kw) -> None:
        _ctx.set(None)

    if configure_logging:

        @signals.setup_logging.connect(weak=False)
        def _setup(**_kw) -> None:
            setup()
