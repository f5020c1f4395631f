"""``geola keys create|list|revoke|hash``: the service's API keys.

Only the flags live here; the tool is the service's (:mod:`service.keys`),
imported when the command runs, so the library does not depend on the service.
"""

from __future__ import annotations

import argparse
from pathlib import Path

DESCRIPTION = (
    "Create, list, revoke or hash API keys in the key registry of the service's storage "
    "(the same settings as the API: GEOLA_* variables, else what geola serve in DATA_DIR "
    "recorded). A revoke selector must match exactly one key (at least 8 hex digits)."
)


def add_parser(subparsers, summary: str) -> None:
    p = subparsers.add_parser("keys", help=summary, description=DESCRIPTION)
    add_arguments(p)
    p.set_defaults(func=run)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The keys tool's sub-commands (shared by ``geola keys`` and ``python -m service.keys``)."""
    parser.add_argument(
        "--data-dir",
        type=Path,
        default=Path("var"),
        help="geola serve's data folder (default ./var): its serve.json gives a running "
        "stack's storage settings, else local storage in DATA_DIR/storage; GEOLA_* "
        "variables in the environment win",
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("create", help="create a key for a tenant and print it (once)")
    c.add_argument("tenant")
    c.add_argument("--label")
    h = sub.add_parser("hash", help="print the sha256 digest of a key (for GEOLA_API_KEYS)")
    h.add_argument("key")
    sub.add_parser("list", help="list stored digests (prefixes) and tenants")
    r = sub.add_parser("revoke", help="remove the one stored key whose digest starts with PREFIX")
    r.add_argument("prefix")


def run(args: argparse.Namespace) -> int:
    from service.keys import run as keys

    return keys(args)
