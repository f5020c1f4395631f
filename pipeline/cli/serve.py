"""``geola serve``: start the local service stack (API, worker, Redis/S3 if absent).

Only the sub-command's flags live here; the stack runner is the service's
(:mod:`service.serve`), imported when the command runs, so the library does not
depend on the service and ``geola --help`` works without the service extra.
"""

from __future__ import annotations

import argparse
from pathlib import Path

DESCRIPTION = (
    "Starts what is missing (Redis, and SeaweedFS when the S3 backend is asked for without "
    "an endpoint), one Celery worker per GPU (CUDA_VISIBLE_DEVICES) or one CPU worker, and "
    "the API; prints the URL and an API key; stops everything it started on Ctrl-C or SIGTERM."
)


def add_parser(subparsers, summary: str) -> None:
    p = subparsers.add_parser("serve", help=summary, description=DESCRIPTION)
    p.add_argument("--host", default="127.0.0.1", help="API bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="API port (default 8000)")
    p.add_argument(
        "--data-dir",
        type=Path,
        default=Path("var"),
        help="storage, SeaweedFS data and logs (default ./var)",
    )
    p.add_argument(
        "--storage",
        choices=["local", "s3"],
        default=None,
        help="storage backend (default: GEOLA_STORAGE_BACKEND or local); s3 without "
        "GEOLA_S3_ENDPOINT_URL starts SeaweedFS",
    )
    p.add_argument("--redis-url", default=None, help="default: GEOLA_REDIS_URL")
    p.add_argument(
        "--workers",
        default="auto",
        help="'auto' (one per GPU, else one CPU worker), a number of CPU workers, or 0",
    )
    p.add_argument(
        "--tenant", default="local", help="tenant of the API key created when none exists"
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="start, wait until /readyz shows a worker, print the status, stop (a smoke test)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from service.serve import run as serve

    return serve(args)
