"""Storage in an S3 bucket via boto3 (SeaweedFS, MinIO or AWS S3)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .base import NotFound, ObjectInfo, Storage, StorageError, TransientStorageError, check_key

_TRANSIENT_CODES = {
    "InternalError",
    "ServiceUnavailable",
    "SlowDown",
    "RequestTimeout",
    "RequestTimeTooSkewed",
    "Throttling",
    "500",
    "502",
    "503",
    "504",
}
_MISSING_CODES = {"NoSuchKey", "404", "NotFound", "NoSuchUpload"}


@contextmanager
def _translate(key: str = ""):
    """Map boto errors onto ours: missing -> NotFound, retryable -> TransientStorageError."""
    from botocore.exceptions import (
        ClientError,
        ConnectionClosedError,
        ConnectTimeoutError,
        EndpointConnectionError,
        ReadTimeoutError,
    )

    try:
        yield
    except ClientError as exc:
        code = str(exc.response.get("Error", {}).get("Code", ""))
        if code in _MISSING_CODES:
            raise NotFound(key) from exc
        if code in _TRANSIENT_CODES:
            raise TransientStorageError(f"S3 {code} on {key!r}: {exc}") from exc
        raise StorageError(f"S3 {code} on {key!r}: {exc}") from exc
    except (
        EndpointConnectionError,
        ConnectTimeoutError,
        ReadTimeoutError,
        ConnectionClosedError,
    ) as exc:
        raise TransientStorageError(f"S3 unreachable ({key!r}): {exc}") from exc


class S3Storage(Storage):
    """Objects in one bucket; presigned URLs are signed for ``public_endpoint``.

    Two clients because the API may reach S3 on an internal address (compose
    service name) while clients need the public one in the URLs they are given.
    """

    name = "s3"
    supports_presign = True

    def __init__(
        self,
        *,
        bucket: str,
        endpoint_url: str | None,
        public_endpoint_url: str | None = None,
        access_key: str | None = None,
        secret_key: str | None = None,
        region: str = "us-east-1",
        part_bytes: int = 16 * 1024**2,
        create_bucket: bool = False,
        connect_timeout: float = 5.0,
        read_timeout: float = 60.0,
        max_attempts: int = 3,
    ) -> None:
        import boto3
        from boto3.s3.transfer import TransferConfig
        from botocore.config import Config

        cfg = Config(
            signature_version="s3v4",
            s3={"addressing_style": "path"},
            retries={"max_attempts": max_attempts, "mode": "standard"},
            connect_timeout=connect_timeout,
            read_timeout=read_timeout,
        )
        common = dict(
            aws_access_key_id=access_key,
            aws_secret_access_key=secret_key,
            region_name=region,
            config=cfg,
        )
        self.bucket = bucket
        self.client = boto3.client("s3", endpoint_url=endpoint_url, **common)
        self.public = boto3.client("s3", endpoint_url=public_endpoint_url or endpoint_url, **common)
        self.transfer = TransferConfig(
            multipart_threshold=part_bytes, multipart_chunksize=part_bytes, max_concurrency=4
        )
        if create_bucket:
            self._ensure_bucket()

    def _ensure_bucket(self) -> None:
        from botocore.exceptions import ClientError

        try:
            self.client.head_bucket(Bucket=self.bucket)
        except ClientError:
            with _translate(self.bucket):
                self.client.create_bucket(Bucket=self.bucket)

    def put_bytes(self, key: str, data: bytes, *, content_type: str | None = None) -> None:
        extra = {"ContentType": content_type} if content_type else {}
        with _translate(key):
            self.client.put_object(Bucket=self.bucket, Key=check_key(key), Body=data, **extra)

    def put_file(self, key: str, path: str | Path, *, content_type: str | None = None) -> int:
        extra = {"ContentType": content_type} if content_type else None
        with _translate(key):
            self.client.upload_file(
                str(path), self.bucket, check_key(key), ExtraArgs=extra, Config=self.transfer
            )
        return Path(path).stat().st_size

    def get_bytes(self, key: str) -> bytes:
        with _translate(key):
            return self.client.get_object(Bucket=self.bucket, Key=check_key(key))["Body"].read()

    def get_file(self, key: str, path: str | Path) -> int:
        if self.head(key) is None:
            raise NotFound(key)
        with _translate(key):
            self.client.download_file(self.bucket, check_key(key), str(path), Config=self.transfer)
        return Path(path).stat().st_size

    def iter_bytes(self, key: str, *, chunk_size: int = 1 << 20) -> Iterator[bytes]:
        with _translate(key):
            body = self.client.get_object(Bucket=self.bucket, Key=check_key(key))["Body"]

        def gen() -> Iterator[bytes]:
            try:
                with _translate(key):
                    yield from body.iter_chunks(chunk_size)
            finally:
                body.close()

        return gen()

    def head(self, key: str) -> ObjectInfo | None:
        try:
            with _translate(key):
                r = self.client.head_object(Bucket=self.bucket, Key=check_key(key))
        except NotFound:
            return None
        return ObjectInfo(key, int(r["ContentLength"]))

    def list(self, prefix: str) -> Iterator[ObjectInfo]:
        pages = self.client.get_paginator("list_objects_v2").paginate(
            Bucket=self.bucket, Prefix=prefix
        )
        with _translate(prefix):
            for page in pages:
                for obj in page.get("Contents", []):
                    yield ObjectInfo(obj["Key"], int(obj["Size"]))

    def list_dirs(self, prefix: str, *, start_after: str | None = None) -> Iterator[str]:
        if prefix and not prefix.endswith("/"):
            raise ValueError("list_dirs needs a prefix ending in /")
        kwargs = dict(Bucket=self.bucket, Prefix=prefix, Delimiter="/")
        if start_after is not None:
            # after every key of that folder: "/" sorts below every other printable char
            kwargs["StartAfter"] = prefix + start_after.rstrip("/") + "/\U0010ffff"
        pages = self.client.get_paginator("list_objects_v2").paginate(**kwargs)
        with _translate(prefix):
            for page in pages:
                for cp in page.get("CommonPrefixes", []):
                    name = cp["Prefix"][len(prefix) :]
                    if start_after is None or name > start_after.rstrip("/") + "/":
                        yield name

    def delete(self, key: str) -> None:
        with _translate(key):
            self.client.delete_object(Bucket=self.bucket, Key=check_key(key))

    def delete_prefix(self, prefix: str) -> int:
        keys = [o.key for o in self.list(prefix)]
        for i in range(0, len(keys), 1000):
            batch = [{"Key": k} for k in keys[i : i + 1000]]
            with _translate(prefix):
                self.client.delete_objects(Bucket=self.bucket, Delete={"Objects": batch})
        return len(keys)

    def check(self) -> dict:
        try:
            with _translate(self.bucket):
                self.client.head_bucket(Bucket=self.bucket)
        except NotFound as exc:
            raise StorageError(f"bucket {self.bucket!r} does not exist") from exc
        return {"backend": "s3", "bucket": self.bucket, "endpoint": self.client.meta.endpoint_url}

    def presign_get(self, key: str, *, expires_s: int, filename: str | None = None) -> str:
        params = {"Bucket": self.bucket, "Key": check_key(key)}
        if filename:
            params["ResponseContentDisposition"] = f'attachment; filename="{filename}"'
        return self.public.generate_presigned_url("get_object", Params=params, ExpiresIn=expires_s)

    def create_multipart(self, key: str) -> str:
        with _translate(key):
            r = self.client.create_multipart_upload(Bucket=self.bucket, Key=check_key(key))
        return r["UploadId"]

    def presign_part(self, key: str, upload_id: str, part_number: int, *, expires_s: int) -> str:
        return self.public.generate_presigned_url(
            "upload_part",
            Params={
                "Bucket": self.bucket,
                "Key": check_key(key),
                "UploadId": upload_id,
                "PartNumber": part_number,
            },
            ExpiresIn=expires_s,
        )

    def complete_multipart(self, key: str, upload_id: str) -> int:
        """Complete from the parts S3 holds (the client need not send ETags back)."""
        parts = []
        with _translate(key):
            pages = self.client.get_paginator("list_parts").paginate(
                Bucket=self.bucket, Key=key, UploadId=upload_id
            )
            for page in pages:
                parts += [
                    {"PartNumber": p["PartNumber"], "ETag": p["ETag"]}
                    for p in page.get("Parts", [])
                ]
        if not parts:
            raise StorageError("no parts were uploaded")
        parts.sort(key=lambda p: p["PartNumber"])
        with _translate(key):
            self.client.complete_multipart_upload(
                Bucket=self.bucket, Key=key, UploadId=upload_id, MultipartUpload={"Parts": parts}
            )
        info = self.head(key)
        if info is None:
            raise StorageError(f"completed upload {key!r} is missing")
        return info.size

    def abort_multipart(self, key: str, upload_id: str) -> None:
        try:
            with _translate(key):
                self.client.abort_multipart_upload(Bucket=self.bucket, Key=key, UploadId=upload_id)
        except NotFound:
            pass
