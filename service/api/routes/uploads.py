"""Presigned multipart uploads for large scans: the bytes go from the client to S3 directly."""

from __future__ import annotations

import json
import math
import tempfile
import time
from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from core.jobs import InputFile, new_job_id, now_iso, valid_job_id
from core.storage import NotFound
from core.tempdir import process_dir

from ...validation import InvalidUpload, ValidationBusy, validate_upload
from .. import limits
from ..deps import Services, ServicesDep, TenantDep
from ..errors import responses
from ..options import job_options
from ..schemas import JobPublic, UploadCreate, UploadCreated, UploadPart
from .common import new_record, safe_filename
from .jobs import public

router = APIRouter(prefix="/v1/uploads", tags=["uploads"])
S3_MIN_PART = 5 * 1024**2
S3_MAX_PARTS = 10_000


def _upload_key(tenant: str, upload_id: str) -> str:
    return f"uploads/{tenant}/{upload_id}.json"


@router.post(
    "",
    status_code=201,
    response_model=UploadCreated,
    summary="Start a presigned multipart upload",
    responses=responses(400, 413, 501),
)
def create_upload(body: UploadCreate, services: ServicesDep, tenant: TenantDep) -> UploadCreated:
    """Returns one presigned PUT URL per part; PUT each part's bytes there, then call complete_url.

    The upload id is the future job's id, and the object lands where the job's
    input lives, so completing needs no copy.
    """
    s = services.settings
    if not services.storage.supports_presign:
        raise HTTPException(501, "presigned uploads need the S3 storage backend; use POST /v1/jobs")
    if body.size > s.max_upload_bytes:
        raise HTTPException(
            413, f"upload of {body.size} bytes exceeds the limit of {s.max_upload_bytes}"
        )
    opts = job_options(s, body)
    limits.check_submit(services, tenant, body.size)  # 429: quotas
    part = max(s.upload_part_bytes, S3_MIN_PART, math.ceil(body.size / S3_MAX_PARTS))
    n_parts = max(1, math.ceil(body.size / part))
    upload_id = new_job_id()
    filename = safe_filename(body.filename)
    key = f"jobs/{tenant}/{upload_id}/input/{filename}"
    s3_id = services.storage.create_multipart(key)
    urls = [
        UploadPart(
            part_number=i,
            url=services.storage.presign_part(key, s3_id, i, expires_s=s.presign_expiry_s),
        )
        for i in range(1, n_parts + 1)
    ]
    record = {
        "id": upload_id, "tenant": tenant, "key": key, "filename": filename, "s3_upload_id": s3_id,
        "size": body.size, "options": opts, "state": "pending", "created_at": now_iso(),
        "started": time.time(), "job_id": None, "error": None,
    }  # fmt: skip
    services.storage.put_bytes(_upload_key(tenant, upload_id), json.dumps(record).encode())
    return UploadCreated(
        upload_id=upload_id,
        part_size=part,
        parts=urls,
        expires_in=s.presign_expiry_s,
        complete_url=f"/v1/uploads/{upload_id}/complete",
    )


@router.post(
    "/{upload_id}/complete",
    status_code=202,
    summary="Finish a presigned upload: validate the scan and queue its job (idempotent)",
    response_model=JobPublic,
    responses={
        200: {"model": JobPublic, "description": "already completed: the same job"},
        **responses(404, 410, 413),
    },
)
async def complete_upload(upload_id: str, services: ServicesDep, tenant: TenantDep) -> JSONResponse:
    if not valid_job_id(upload_id):
        raise HTTPException(404, f"no upload {upload_id!r}")
    return await run_in_threadpool(_complete, services, tenant, upload_id)


def _complete(services: Services, tenant: str, upload_id: str) -> JSONResponse:
    with services.live.record_lock("upload-" + upload_id, timeout=600):
        try:
            up = json.loads(services.storage.get_bytes(_upload_key(tenant, upload_id)))
        except NotFound:
            raise HTTPException(404, f"no upload {upload_id!r}") from None
        if up["state"] == "completed":
            rec = services.store.get(tenant, up["job_id"])
            if rec is None:
                raise HTTPException(410, f"the job of upload {upload_id} was deleted")
            return JSONResponse(public(services, rec).model_dump(), status_code=200)
        if up["state"] == "rejected":
            raise HTTPException(up.get("status", 422), up["error"])
        limits.check_concurrent(services, tenant)
        status, error = _finish(services, tenant, up)
        if error:
            up.update(state="rejected", error=error, status=status)
            services.storage.put_bytes(_upload_key(tenant, upload_id), json.dumps(up).encode())
            services.storage.delete(up["key"])
            raise HTTPException(status, error)
        rec = services.store.get(tenant, upload_id)
        up.update(state="completed", job_id=upload_id)
        services.storage.put_bytes(_upload_key(tenant, upload_id), json.dumps(up).encode())
        return JSONResponse(
            public(services, rec).model_dump(),
            status_code=202,
            headers={"Location": f"/v1/jobs/{upload_id}"},
        )


def _finish(services: Services, tenant: str, up: dict) -> tuple[int, str | None]:
    """Complete the S3 upload, check size and content, create and queue the job."""
    storage, s = services.storage, services.settings
    try:
        size = storage.complete_multipart(up["key"], up["s3_upload_id"])
    except NotFound:
        info = storage.head(up["key"])  # completed before a crash: carry on
        if info is None:
            return 422, "the upload has no data: PUT the parts before completing"
        size = info.size
    except Exception as exc:
        return 422, f"could not complete the upload: {exc}"
    if size > s.max_upload_bytes:
        return 413, f"upload of {size} bytes exceeds the limit of {s.max_upload_bytes}"
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="geola-up-", dir=process_dir(s.temp_dir, "api")) as tmp:
        local = Path(tmp) / up["filename"]
        storage.get_file(up["key"], local)
        try:
            info = validate_upload(s, local, filename=up["filename"], size=size)
        except InvalidUpload as exc:
            return 422, str(exc)
        except ValidationBusy as exc:
            raise HTTPException(503, str(exc), headers={"Retry-After": "5"}) from None
    validated = time.perf_counter() - t0
    inp = InputFile(
        key=up["key"], filename=up["filename"], format=info.format, bytes=size, points=info.points
    )
    timings = {
        "upload": round(time.time() - up["started"] - validated, 4),
        "validate": round(validated, 4),
    }
    rec = new_record(tenant, up["id"], up["options"], inp, None, timings, settings=s)
    services.store.save(rec)
    services.enqueue(tenant, rec.id)
    limits.count_bytes(services, tenant, size)
    return 202, None
