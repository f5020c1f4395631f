"""API keys resolve to tenants; only digests are stored."""

from __future__ import annotations

import hashlib

from core.storage import LocalStorage
from service.keys import REGISTRY_KEY, KeyRegistry, hash_key


def test_seeded_and_created_keys(tmp_path):
    storage = LocalStorage(tmp_path)
    reg = KeyRegistry(storage, {hashlib.sha256(b"seed-key").hexdigest(): "alpha"}, cache_s=0)
    assert reg.tenant_for("seed-key") == "alpha"
    assert reg.tenant_for("wrong") is None
    assert reg.tenant_for(None) is None
    key = reg.create("beta", label="ci")
    assert reg.tenant_for(key) == "beta"
    stored = storage.get_bytes(REGISTRY_KEY).decode()
    assert key not in stored and hash_key(key) in stored
    # a second process (fresh registry) sees it too
    assert KeyRegistry(storage, {}, cache_s=0).tenant_for(key) == "beta"
    assert reg.revoke(hash_key(key)[:16]) == 1
    assert reg.tenant_for(key) is None
