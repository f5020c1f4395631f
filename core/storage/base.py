"""The storage interface that the API and the worker share, and its errors."""

from __future__ import annotations

import abc
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path


class StorageError(RuntimeError):
    """A storage operation failed for good (bad request, missing permissions)."""


class TransientStorageError(StorageError):
    """A storage operation failed in a way a retry may fix (timeout, 5xx, throttling)."""


class NotFound(StorageError, KeyError):
    """The object does not exist."""


@dataclass(frozen=True)
class ObjectInfo:
    key: str
    size: int


class Storage(abc.ABC):
    """Flat key -> bytes object store; keys are ``/``-separated relative paths.

    The two backends (a local directory, S3) behave the same for every method
    here, so the API, the worker and the tests never branch on the backend
    except for presigned URLs, which only S3 can give.
    """

    name: str = "storage"

    @abc.abstractmethod
    def put_bytes(self, key: str, data: bytes, *, content_type: str | None = None) -> None:
        """Write a small object whole (atomic: readers see the old or the new one)."""

    @abc.abstractmethod
    def put_file(self, key: str, path: str | Path, *, content_type: str | None = None) -> int:
        """Copy a local file to ``key`` (streamed; multipart on S3); returns its size."""

    @abc.abstractmethod
    def get_bytes(self, key: str) -> bytes:
        """Read a small object whole; raises NotFound."""

    @abc.abstractmethod
    def get_file(self, key: str, path: str | Path) -> int:
        """Copy ``key`` to a local file (streamed); returns its size; raises NotFound."""

    @abc.abstractmethod
    def iter_bytes(self, key: str, *, chunk_size: int = 1 << 20) -> Iterator[bytes]:
        """Stream an object in chunks; raises NotFound before the first chunk."""

    @abc.abstractmethod
    def head(self, key: str) -> ObjectInfo | None:
        """Size of ``key``, or None when it does not exist."""

    @abc.abstractmethod
    def list(self, prefix: str) -> Iterator[ObjectInfo]:
        """Every object under ``prefix`` in key order."""

    @abc.abstractmethod
    def list_dirs(self, prefix: str, *, start_after: str | None = None) -> Iterator[str]:
        """Names of the immediate "folders" under ``prefix`` (ending in /), in key order.

        ``start_after`` is a folder name; listing resumes after it (cursor pagination).
        Some S3 servers (SeaweedFS) keep a folder after its last object is deleted,
        so callers must skip folders that turn out empty.
        """

    @abc.abstractmethod
    def delete(self, key: str) -> None:
        """Remove one object; missing is fine."""

    def delete_prefix(self, prefix: str) -> int:
        """Remove every object under ``prefix``; returns how many."""
        keys = [o.key for o in self.list(prefix)]
        for k in keys:
            self.delete(k)
        return len(keys)

    @abc.abstractmethod
    def check(self) -> dict:
        """Cheap readiness probe; raises StorageError when the store cannot be used."""

    # presigned access: S3 only
    supports_presign: bool = False

    def presign_get(self, key: str, *, expires_s: int, filename: str | None = None) -> str:
        raise StorageError(f"{self.name} storage cannot presign URLs")

    def create_multipart(self, key: str) -> str:
        raise StorageError(f"{self.name} storage has no presigned multipart uploads")

    def presign_part(self, key: str, upload_id: str, part_number: int, *, expires_s: int) -> str:
        raise StorageError(f"{self.name} storage has no presigned multipart uploads")

    def complete_multipart(self, key: str, upload_id: str) -> int:
        raise StorageError(f"{self.name} storage has no presigned multipart uploads")

    def abort_multipart(self, key: str, upload_id: str) -> None:
        raise StorageError(f"{self.name} storage has no presigned multipart uploads")


def check_key(key: str) -> str:
    """Reject keys that could escape a prefix (``..``, absolute, empty parts)."""
    if not key or key.startswith("/") or "\\" in key or "\x00" in key:
        raise ValueError(f"invalid storage key {key!r}")
    parts = key.rstrip("/").split("/")
    if any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"invalid storage key {key!r}")
    return key
