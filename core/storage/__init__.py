"""Object storage: one interface, a local-directory backend and an S3 backend."""

from __future__ import annotations

from .base import NotFound, ObjectInfo, Storage, StorageError, TransientStorageError
from .local import LocalStorage
from .s3 import S3Storage

__all__ = [
    "LocalStorage",
    "NotFound",
    "ObjectInfo",
    "S3Storage",
    "Storage",
    "StorageError",
    "TransientStorageError",
    "make_storage",
]


def make_storage(settings, *, api: bool = False) -> Storage:
    """The backend ``settings.storage_backend`` names, configured from ``settings``;
    ``api=True``: the API's short timeouts (``GEOLA_API_STORAGE_*``), so a hung
    storage answers 503 in seconds instead of holding requests for minutes."""
    if settings.storage_backend == "local":
        return LocalStorage(settings.storage_dir)
    return S3Storage(
        bucket=settings.s3_bucket,
        endpoint_url=settings.s3_endpoint_url,
        public_endpoint_url=settings.public_s3_endpoint,
        access_key=settings.s3_access_key,
        secret_key=settings.s3_secret_key,
        region=settings.s3_region,
        part_bytes=settings.upload_part_bytes,
        create_bucket=settings.s3_create_bucket,
        **(
            dict(
                connect_timeout=settings.api_storage_connect_timeout_s,
                read_timeout=settings.api_storage_read_timeout_s,
                max_attempts=settings.api_storage_max_attempts,
            )
            if api
            else {}
        ),
    )
