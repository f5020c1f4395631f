"""Settings parse from the environment and refuse unsafe values."""

from __future__ import annotations

import hashlib
import json

import pytest
from pydantic import ValidationError

from core.config import Settings


def test_api_keys_from_env_json(monkeypatch):
    digest = hashlib.sha256(b"k").hexdigest()
    monkeypatch.setenv("GEOLA_API_KEYS", json.dumps({digest: "acme"}))
    monkeypatch.setenv("GEOLA_MAX_UPLOAD_BYTES", "1000")
    s = Settings()
    assert s.api_keys == {digest: "acme"}
    assert s.max_upload_bytes == 1000


def test_plain_keys_refused():
    with pytest.raises(ValidationError, match="sha256"):
        Settings(api_keys={"plain-key": "acme"})


def test_visibility_timeout_must_exceed_job_limit():
    with pytest.raises(ValidationError, match="VISIBILITY"):
        Settings(visibility_timeout_s=100, job_time_limit_s=200)


def test_changethis_secret_refused():
    with pytest.raises(ValidationError, match="changethis"):
        Settings(storage_backend="s3", s3_access_key="changethis", s3_secret_key="x")


def test_every_setting_is_documented():
    from tests.paths import REPO

    doc = (REPO / "docs" / "service.md").read_text()
    missing = [
        f"GEOLA_{n.upper()}" for n in Settings.model_fields if f"GEOLA_{n.upper()}" not in doc
    ]
    assert not missing, f"document in docs/service.md: {missing}"


def test_default_resolution_is_the_pipelines_auto_and_obeys_the_cap(monkeypatch):
    """A job without a resolution gets the library's default (the grid from the data),
    and the grid "auto" may pick never exceeds GEOLA_MAX_RESOLUTION."""
    from pipeline.config import ReconstructConfig
    from service.api.options import JobOptions, job_options

    monkeypatch.delenv("GEOLA_DEFAULT_RESOLUTION", raising=False)
    assert Settings().default_resolution == "auto"
    monkeypatch.setenv("GEOLA_DEFAULT_RESOLUTION", "64")
    assert Settings().default_resolution == 64
    with pytest.raises(ValidationError, match="DEFAULT_RESOLUTION"):
        Settings(default_resolution=17)
    flat = job_options(Settings(default_resolution="auto", max_resolution=128), JobOptions())
    assert flat["resolution"] == "auto" and flat["max_resolution"] == 128
    run = {k: flat[k] for k in ("mode", "resolution", "max_resolution")}
    assert ReconstructConfig.from_flat(run).sampling.max_resolution == 128
    flat = job_options(Settings(default_resolution="auto", max_resolution=512), JobOptions())
    assert "max_resolution" not in flat  # the pipeline's own cap (256) is the smaller
