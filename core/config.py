"""Service and worker settings, read once from the environment (prefix ``GEOLA_``)."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from pipeline.config import ConfigError, Mode, check_resolution

from .opsconfig import OpsSettings


class Settings(OpsSettings, BaseSettings):
    """Every knob of the API and the worker; docs/service.md lists them with defaults.

    One object for both processes so the API and the worker can never disagree on
    where the storage, the broker or the queues are.
    """

    model_config = SettingsConfigDict(env_prefix="GEOLA_", env_file=None, extra="ignore")

    # storage
    storage_backend: Literal["local", "s3"] = "local"
    storage_dir: Path = Path("var/storage")
    s3_endpoint_url: str | None = None
    s3_public_endpoint_url: str | None = None  # what clients reach for presigned URLs
    s3_bucket: str = "geola"
    s3_region: str = "us-east-1"
    s3_access_key: str | None = None
    s3_secret_key: str | None = None
    s3_create_bucket: bool = True

    # broker and live state
    redis_url: str = "redis://127.0.0.1:6379/0"
    redis_prefix: str = "geola:"
    queue_gpu: str = "gpu"
    queue_cpu: str = "cpu"
    visibility_timeout_s: int = 6 * 3600
    job_time_limit_s: int = 3 * 3600
    heartbeat_ttl_s: float = 30.0
    hard_cancel: bool = False
    recovery_interval_s: float = 15.0
    progress_write_interval_s: float = 2.0
    storage_retries: int = 5
    serve_max_restarts: int = 5  # geola serve: restarts of a dead child before it gives up
    worker_nice: int = 10  # os.nice() of worker processes, so the API stays responsive

    # uploads and downloads
    max_upload_bytes: int = 2 * 1024**3
    temp_dir: Path | None = None  # every temp file (core/tempdir.py); None = <tmp>/geola-<uid>
    api_storage_connect_timeout_s: float = 2.0  # the API's storage calls (a hang -> 503)
    api_storage_read_timeout_s: float = 3.0  # per socket read: a long download still streams
    api_storage_max_attempts: int = 2  # a frozen storage -> 503 within about 2 x the timeout
    validate_full_bytes: int = 64 * 1024**2  # larger scans: header + sample at the edge
    validate_concurrency: int = 2  # validations at once per API process (bounds memory)
    upload_part_bytes: int = 16 * 1024**2
    presign_expiry_s: int = 3600
    download_redirect: bool = False  # True: mesh downloads redirect to presigned S3 URLs

    # auth: sha256 hex of a key -> tenant; more keys live in the storage registry
    api_keys: dict[str, str] = Field(default_factory=dict)
    key_cache_s: float = 5.0

    # reconstruction defaults
    default_mode: Mode = Mode.ADAPTIVE  # the pipeline's modes
    default_resolution: int | str = "auto"  # the library's default: the grid from the data
    max_resolution: int = 512
    device: str = "auto"
    weights: str | None = None
    metrics_max_points: int = 50_000
    gt_metric_samples: int = 100_000

    @field_validator("api_keys", mode="before")
    @classmethod
    def _parse_keys(cls, value: object) -> object:
        if isinstance(value, str):
            return json.loads(value) if value.strip() else {}
        return value

    @field_validator("api_keys")
    @classmethod
    def _check_hashes(cls, value: dict[str, str]) -> dict[str, str]:
        for digest in value:
            if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
                raise ValueError(
                    "GEOLA_API_KEYS maps sha256 hex digests (64 lower-case hex chars) to "
                    "tenants, never plain keys: hash a key with `python -m service.keys hash KEY`"
                )
        return value

    @model_validator(mode="after")
    def _check_s3(self) -> Settings:
        if self.storage_backend == "s3":
            for name in ("s3_access_key", "s3_secret_key"):
                val = getattr(self, name)
                if val in ("changethis",):
                    raise ValueError(f"GEOLA_{name.upper()} must be changed from {val!r}")
        try:  # the pipeline's rule, so a job that takes the default runs
            self.default_resolution = check_resolution(
                self.default_resolution, maximum=self.max_resolution, allow_auto=True
            )
        except ConfigError as exc:
            raise ValueError(f"GEOLA_DEFAULT_RESOLUTION: {exc}") from None
        if self.visibility_timeout_s <= self.job_time_limit_s:
            raise ValueError(
                "GEOLA_VISIBILITY_TIMEOUT_S must exceed GEOLA_JOB_TIME_LIMIT_S, or a long job "
                "is redelivered while it still runs"
            )
        return self

    @property
    def public_s3_endpoint(self) -> str | None:
        return self.s3_public_endpoint_url or self.s3_endpoint_url


@lru_cache
def get_settings() -> Settings:
    """The process-wide settings (cached; tests clear the cache or override the dependency)."""
    return Settings()
