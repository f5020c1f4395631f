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


def _geola_keys(monkeypatch, capsys, env: dict[str, str], *args: str) -> tuple[int, str, str]:
    """``geola keys ARGS`` in this process with only ``env`` as GEOLA_* settings."""
    import os

    from pipeline.cli import main

    for k in [k for k in os.environ if k.startswith("GEOLA_")]:
        monkeypatch.delenv(k)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    code = main(["keys", *args])
    out = capsys.readouterr()
    return code, out.out, out.err


def _round_trip(run, storage) -> None:
    """create -> list -> refused revokes -> revoke, checked in ``storage`` directly."""
    code, out, err = run("create", "gamma", "--label", "ci")
    key = out.strip()
    assert code == 0 and key.startswith("gk_"), err
    reg = KeyRegistry(storage, {}, cache_s=0)
    assert reg.tenant_for(key) == "gamma"
    code, out, _ = run("list")
    assert code == 0 and f"{hash_key(key)[:12]}  gamma  ci" in out
    for sel in ("", "0", hash_key(key)[:4]):
        assert run("revoke", sel)[0] == 2
    assert reg.tenant_for(key) == "gamma"
    assert run("revoke", hash_key(key)[:10])[0] == 0
    assert reg.tenant_for(key) is None


def test_geola_keys_local_storage_of_a_data_dir(tmp_path, monkeypatch, capsys):
    """With no settings, the tool uses geola serve's local storage in --data-dir (absolute),
    whatever the current folder."""
    data = tmp_path / "var"
    monkeypatch.chdir(tmp_path.parent)
    run = lambda *a: _geola_keys(monkeypatch, capsys, {}, "--data-dir", str(data), *a)  # noqa: E731
    _round_trip(run, LocalStorage(data / "storage"))
    assert not (tmp_path.parent / "var").exists()


def test_geola_keys_on_s3_from_env_and_from_serve_state(seaweed, tmp_path, monkeypatch, capsys):
    import json
    import secrets

    from core.storage import S3Storage

    bucket = "keys-" + secrets.token_hex(4)
    storage = S3Storage(
        bucket=bucket, endpoint_url=seaweed.endpoint, access_key=seaweed.access_key,
        secret_key=seaweed.secret_key, create_bucket=True,
    )  # fmt: skip
    env = {
        "GEOLA_STORAGE_BACKEND": "s3",
        "GEOLA_S3_ENDPOINT_URL": seaweed.endpoint,
        "GEOLA_S3_BUCKET": bucket,
        "GEOLA_S3_ACCESS_KEY": seaweed.access_key,
        "GEOLA_S3_SECRET_KEY": seaweed.secret_key,
    }
    _round_trip(lambda *a: _geola_keys(monkeypatch, capsys, env, *a), storage)
    # what a running `geola serve --storage s3` recorded: endpoint in serve.json, the
    # credentials of the SeaweedFS it started beside its data
    data = tmp_path / "var"
    (data / "seaweed").mkdir(parents=True)
    (data / "serve.json").write_text(json.dumps({"env": {
        k: env[k] for k in ("GEOLA_STORAGE_BACKEND", "GEOLA_S3_ENDPOINT_URL", "GEOLA_S3_BUCKET")
    }}))  # fmt: skip
    (data / "seaweed" / "credentials.json").write_text(
        json.dumps({"access_key": seaweed.access_key, "secret_key": seaweed.secret_key})
    )
    run = lambda *a: _geola_keys(monkeypatch, capsys, {}, "--data-dir", str(data), *a)  # noqa: E731
    _round_trip(run, storage)
    assert not (data / "storage").exists()
