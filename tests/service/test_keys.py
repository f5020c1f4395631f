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


def test_revoke_refuses_an_empty_or_ambiguous_selector(tmp_path, capsys, monkeypatch):
    import pytest

    from service.keys import main

    storage = LocalStorage(tmp_path)
    reg = KeyRegistry(storage, {}, cache_s=0)
    keys = [reg.create("alpha") for _ in range(20)]
    digests = [hash_key(k) for k in keys]
    for sel in ("", "   ", "abc", "zzzzzzzzzz"):
        with pytest.raises(ValueError):
            reg.revoke(sel)
    assert all(reg.tenant_for(k) == "alpha" for k in keys)
    # two digests sharing a prefix cannot be told apart by it
    a, b = digests[0], digests[1]
    common = next(i for i in range(64) if a[i] != b[i])
    if common >= 8:
        with pytest.raises(ValueError, match="matches 2"):
            reg.revoke(a[:common])
    assert reg.revoke(a[:16]) == 1 and reg.tenant_for(keys[0]) is None
    # the CLI uses the service's settings (GEOLA_STORAGE_DIR) and exits 2 on a refusal
    monkeypatch.setenv("GEOLA_STORAGE_BACKEND", "local")
    monkeypatch.setenv("GEOLA_STORAGE_DIR", str(tmp_path))
    from core.config import get_settings

    get_settings.cache_clear() if hasattr(get_settings, "cache_clear") else None
    assert main(["revoke", ""]) == 2
    assert "refused" in capsys.readouterr().err
    assert all(reg.tenant_for(k) == "alpha" for k in keys[1:])
    assert main(["revoke", b[:16]]) == 0 and reg.tenant_for(keys[1]) is None
