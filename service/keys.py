"""API keys: a key belongs to one tenant; only sha256 digests are ever stored.

The keys are random 32-byte tokens, not passwords, so one unsalted sha256 is
enough to make a leaked registry useless (nothing to brute-force) while
keeping lookup a dict access. Two sources are merged: ``GEOLA_API_KEYS``
(digest -> tenant, for deployments) and the registry object
``_system/api-keys.json`` in storage, which ``python -m service.keys create``
edits.

Usage: ``geola keys create TENANT`` (prints a new key once), ``geola keys list``,
``geola keys revoke PREFIX``, ``geola keys hash KEY`` (``python -m service.keys``
is the same tool).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import secrets
import sys
import time
from pathlib import Path

from core.jobs import check_tenant, now_iso
from core.storage import NotFound, Storage, TransientStorageError

REGISTRY_KEY = "_system/api-keys.json"
#: :meth:`KeyRegistry.cached_tenant`'s answer when the registry must be re-read
STALE = object()


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def new_key() -> str:
    return "gk_" + secrets.token_urlsafe(32)


class KeyRegistry:
    """Resolves a presented key to its tenant; re-reads storage every ``cache_s``."""

    def __init__(self, storage: Storage, seeded: dict[str, str], *, cache_s: float = 5.0) -> None:
        self.storage = storage
        self.seeded = dict(seeded)
        self.cache_s = cache_s
        self._stored: dict[str, str] = {}
        self._loaded_at = -1e9

    def _load(self) -> dict[str, dict]:
        try:
            return json.loads(self.storage.get_bytes(REGISTRY_KEY))
        except NotFound:
            return {}

    def tenant_for(self, key: str | None) -> str | None:
        """The key's tenant, or None; may read the registry from storage (blocking)."""
        cached = self.cached_tenant(key)
        if cached is not STALE:
            return cached
        try:
            self._stored = {d: v["tenant"] for d, v in self._load().items()}
        except TransientStorageError:
            if self._loaded_at < 0:  # never read: nothing to answer with (503)
                raise
            # storage hangs or fails: keep the registry last read for another cache_s
            # rather than make every request wait out the storage timeouts again
        self._loaded_at = time.monotonic()
        return self._stored.get(hash_key(key))

    def cached_tenant(self, key: str | None) -> str | None | object:
        """:meth:`tenant_for` without I/O: the answer while the cached registry is
        fresh, or :data:`STALE` when only a storage read can tell (the API then
        calls :meth:`tenant_for` off its event loop)."""
        if not key:
            return None
        digest = hash_key(key)
        if digest in self.seeded:
            return self.seeded[digest]
        if time.monotonic() - self._loaded_at > self.cache_s:
            return STALE
        return self._stored.get(digest)

    def create(self, tenant: str, *, label: str | None = None) -> str:
        """Add a new key for ``tenant`` to the storage registry; returns the plain key."""
        check_tenant(tenant)
        key = new_key()
        reg = self._load()
        reg[hash_key(key)] = {"tenant": tenant, "label": label, "created_at": now_iso()}
        self.storage.put_bytes(REGISTRY_KEY, json.dumps(reg, indent=1).encode())
        self._loaded_at = -1e9
        return key

    def revoke(self, digest_prefix: str) -> int:
        """Remove the one stored key whose digest starts with ``digest_prefix``.

        ValueError (nothing removed) for a selector under :data:`MIN_SELECTOR`
        hex digits, one that is not hex, or one that matches no key or several."""
        sel = digest_prefix.strip().lower()
        if len(sel) < MIN_SELECTOR or any(c not in "0123456789abcdef" for c in sel):
            raise ValueError(
                f"give at least {MIN_SELECTOR} hex digits of the key's digest (see 'list'), "
                f"got {digest_prefix!r}"
            )
        reg = self._load()
        gone = [d for d in reg if d.startswith(sel)]
        if len(gone) != 1:
            raise ValueError(
                f"{sel!r} matches {len(gone)} keys"
                + (f" ({', '.join(d[:12] for d in gone)}): give more digits" if gone else "")
            )
        for d in gone:
            del reg[d]
        self.storage.put_bytes(REGISTRY_KEY, json.dumps(reg, indent=1).encode())
        self._loaded_at = -1e9
        return len(gone)

    def entries(self) -> dict[str, dict]:
        return self._load()


#: Hex digits a revoke selector needs at least (an empty one would match every key).
MIN_SELECTOR = 8


def tool_settings(data_dir: Path):
    """The service's settings as ``geola serve`` in ``data_dir`` gives them to its API.

    GEOLA_* variables already set win; then the storage settings a running (or last)
    ``geola serve`` recorded in ``DATA_DIR/serve.json`` (S3 endpoint, and the
    credentials of the SeaweedFS it started); else local storage in
    ``DATA_DIR/storage``, an absolute path, as serve uses it."""
    from core.config import Settings

    env: dict[str, str] = {}
    state = data_dir / "serve.json"
    if state.is_file():
        env.update(json.loads(state.read_text()).get("env", {}))
    creds = data_dir / "seaweed" / "credentials.json"
    if env.get("GEOLA_S3_ENDPOINT_URL") and creds.is_file():
        c = json.loads(creds.read_text())
        env.update(GEOLA_S3_ACCESS_KEY=c["access_key"], GEOLA_S3_SECRET_KEY=c["secret_key"])
    env.setdefault("GEOLA_STORAGE_DIR", str((data_dir / "storage").resolve()))
    env.update({k: v for k, v in os.environ.items() if k.startswith("GEOLA_")})
    fields = {f"GEOLA_{n.upper()}": n for n in Settings.model_fields}
    return Settings(**{fields[k]: v for k, v in env.items() if k in fields})


def run(args: argparse.Namespace) -> int:
    from core.storage import make_storage

    if args.cmd == "hash":
        print(hash_key(args.key))
        return 0
    settings = tool_settings(args.data_dir)
    reg = KeyRegistry(make_storage(settings), settings.api_keys)
    where = (
        f"s3 {settings.s3_endpoint_url or 'AWS'}/{settings.s3_bucket}"
        if settings.storage_backend == "s3"
        else f"local {settings.storage_dir}"
    )
    if args.cmd == "create":
        print(reg.create(args.tenant, label=args.label))
        print(f"stored in {where}", file=sys.stderr)
    elif args.cmd == "list":
        for digest, v in reg.entries().items():
            print(f"{digest[:12]}  {v['tenant']}  {v.get('label') or ''}  {v['created_at']}")
        print(f"registry in {where}", file=sys.stderr)
    elif args.cmd == "revoke":
        try:
            print(f"revoked {reg.revoke(args.prefix)} key")
        except ValueError as exc:
            print(f"refused: {exc}", file=sys.stderr)
            return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    from pipeline.cli.keys import add_arguments

    parser = argparse.ArgumentParser(
        prog="python -m service.keys", description=__doc__.split("\n")[0]
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
