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


def make_storage(settings) -> Storage:
    """The backend ``settings.storage_backend`` names, configured from ``settings``."""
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
    )
