"""Jobs: create (streamed upload), status, list, mesh/report download, cancel, delete, retry."""

from __future__ import annotations

import time
from typing import Annotated

import redis
from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, RedirectResponse, Response, StreamingResponse

from core import lifecycle
from core.jobs import InputFile, JobRecord, JobState, content_type, new_job_id, valid_job_id
from core.lifecycle import TransitionRefused
from core.tempdir import process_dir

from ...upload import BadUpload, UploadTooLarge, parse_multipart
from ...validation import InvalidUpload, ValidationBusy, validate_mesh, validate_upload
from .. import limits
from ..deps import Services, ServicesDep, TenantDep
from ..errors import RETRY_AFTER_S, responses
from ..options import MeshFormat, form_schema, from_form, job_options
from ..schemas import JobList, JobPublic
from .common import get_record, new_record, require_succeeded, safe_filename

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

_FORM_SCHEMA = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {
                            "type": "string",
                            "format": "binary",
                            "description": "the scan: LAS/LAZ, E57, PLY, PCD, NPY, XYZ or KITTI .bin",
                        },
                        "gt_mesh": {
                            "type": "string",
                            "format": "binary",
                            "description": "optional ground-truth mesh (CD/F1/NC in the metrics)",
                        },
                        **form_schema(),
                    },
                }
            }
        },
    }
}


def public(services: Services, rec: JobRecord) -> JobPublic:
    """The record as clients see it, with a running job's progress from Redis."""
    live = None
    if rec.state == JobState.RUNNING:
        try:
            live = services.live.get_progress(rec.id)
        except Exception:  # Redis down: the record still answers
            live = None
    return JobPublic.of(rec, live=live)


@router.post(
    "",
    status_code=202,
    response_model=JobPublic,
    openapi_extra=_FORM_SCHEMA,
    summary="Upload a scan and queue a reconstruction job",
    responses=responses(413),
)
async def create_job(request: Request, services: ServicesDep, tenant: TenantDep) -> JSONResponse:
    """The body is parsed as it streams in (never held whole in memory), spooled to a temp
    file, parsed with the pipeline's reader, stored, and only then queued."""
    s = services.settings
    t0 = time.perf_counter()
    await run_in_threadpool(services.live.ping)  # Redis down: 503 before reading the body
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > s.max_upload_bytes:
        raise HTTPException(
            413, f"upload of {declared} bytes exceeds the limit of {s.max_upload_bytes}"
        )
    incoming = int(declared) if declared and declared.isdigit() else 0
    await run_in_threadpool(limits.check_submit, services, tenant, incoming)  # 429: quotas
    try:
        form = await parse_multipart(
            request.headers.get("content-type", ""),
            request.stream(),
            limit=s.max_upload_bytes,
            spool_dir=process_dir(s.temp_dir, "api"),
        )
    except UploadTooLarge as exc:
        raise HTTPException(413, str(exc)) from None
    except BadUpload as exc:
        raise HTTPException(422, str(exc)) from None
    try:
        if "file" not in form.files:
            raise HTTPException(422, "the form has no 'file' part (the scan)")
        opts = job_options(s, from_form(form.fields))
        scan = form.files["file"]
        received = time.perf_counter() - t0
        t1 = time.perf_counter()
        filename = safe_filename(scan.filename)
        try:
            info = await run_in_threadpool(
                validate_upload, s, scan.path, filename=filename, size=scan.size
            )
            gt_file = form.files.get("gt_mesh")
            if gt_file is not None:
                gt_name = safe_filename(gt_file.filename, default="gt.obj")
                await run_in_threadpool(
                    validate_mesh, gt_file.path, filename=gt_name, size=gt_file.size
                )
        except InvalidUpload as exc:
            raise HTTPException(422, str(exc)) from None
        except ValidationBusy as exc:
            raise HTTPException(503, str(exc), headers={"Retry-After": "5"}) from None
        validated = time.perf_counter() - t1
        submitted = scan.size + (gt_file.size if gt_file is not None else 0)
        limits.check_bytes(services, tenant, submitted)  # the real size (chunked bodies)
        job_id = new_job_id()
        prefix = f"jobs/{tenant}/{job_id}/"
        t2 = time.perf_counter()
        inp = InputFile(
            key=prefix + "input/" + filename,
            filename=filename,
            format=info.format,
            bytes=scan.size,
            points=info.points,
        )
        await run_in_threadpool(services.storage.put_file, inp.key, scan.path)
        gt = None
        if gt_file is not None:
            gt = InputFile(key=prefix + "gt/" + gt_name, filename=gt_name, bytes=gt_file.size)
            await run_in_threadpool(services.storage.put_file, gt.key, gt_file.path)
        stored = time.perf_counter() - t2
    finally:
        form.cleanup()
    timings = {"upload": round(received + stored, 4), "validate": round(validated, 4)}
    rec = new_record(tenant, job_id, opts, inp, gt, timings, settings=s)
    await run_in_threadpool(_save_and_enqueue, services, rec)
    limits.count_bytes(services, tenant, submitted)
    return JSONResponse(
        public(services, rec).model_dump(),
        status_code=202,
        headers={"Location": f"/v1/jobs/{job_id}"},
    )


def _save_and_enqueue(services: Services, rec: JobRecord) -> None:
    """Record first (the truth), then queue; when the broker refuses, the record and
    the input are removed again (no job is created) and the client gets 503."""
    services.store.save(rec)
    try:
        services.enqueue(rec.tenant, rec.id)
    except Exception as exc:
        services.storage.delete_prefix(rec.prefix)
        raise HTTPException(
            503,
            f"the job queue is unavailable ({type(exc).__name__}); nothing was kept, retry later",
            headers={"Retry-After": str(RETRY_AFTER_S)},
        ) from exc


@router.get(
    "", response_model=JobList, summary="List your jobs, newest first", responses=responses()
)
def list_jobs(
    services: ServicesDep,
    tenant: TenantDep,
    state: JobState | None = None,
    tag: str | None = None,
    name: str | None = None,
    cursor: str | None = Query(None, description="next_cursor of the previous page"),
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
) -> JobList:
    recs, nxt = services.store.list(
        tenant, state=state, tag=tag, name=name, cursor=cursor, limit=limit
    )
    return JobList(items=[public(services, r) for r in recs], next_cursor=nxt)


@router.get(
    "/{job_id}",
    response_model=JobPublic,
    summary="Job status, timings, counts, metrics",
    responses=responses(404),
)
async def get_job(job_id: str, services: ServicesDep, tenant: TenantDep) -> JobPublic:
    """The hot path of every client: an unfinished job is answered on the event loop
    from its copy in Redis and its progress, read in one round trip; anything else
    (a finished job, no copy, Redis down) goes to a thread and reads storage."""
    store = services.store
    if services.aio_redis is not None and valid_job_id(job_id) and store.redis_usable():
        try:
            raw, progress = await services.live.poll_view(services.aio_redis, tenant, job_id)
        except redis.RedisError:
            raw = progress = None  # storage stays the truth; Redis skipped for a while
            store.redis_failed()
        rec = store.servable_copy(raw, tenant)
        if rec is not None:
            return JobPublic.of(rec, live=progress)
    return await run_in_threadpool(_poll_from_storage, services, tenant, job_id)


def _poll_from_storage(services: Services, tenant: str, job_id: str) -> JobPublic:
    rec = services.store.get_for_poll(tenant, job_id)
    if rec is None:
        raise HTTPException(404, f"no job {job_id!r}")
    return public(services, rec)


@router.get(
    "/{job_id}/mesh",
    summary="Download the mesh (streamed, or a redirect to a presigned URL)",
    response_class=Response,
    responses={
        200: {"content": {"application/octet-stream": {}}, "description": "the mesh"},
        307: {"description": "presigned URL"},
        **responses(404, 409),
    },
)
def get_mesh(
    job_id: str,
    services: ServicesDep,
    tenant: TenantDep,
    format: MeshFormat = "ply",
    redirect: bool | None = Query(
        None, description="redirect to a presigned S3 URL (default: setting)"
    ),
) -> Response:
    rec = get_record(services, tenant, job_id)
    require_succeeded(rec)
    art = rec.artifact(f"mesh.{format}")
    if art is None:
        raise HTTPException(404, f"job {job_id} has no {format} mesh (formats: {rec.formats})")
    filename = f"{rec.name or rec.id}.{format}".replace('"', "")
    return _serve(services, art, filename, redirect)


def _serve(services: Services, art, filename: str, redirect: bool | None) -> Response:
    """Stream a stored artifact, or redirect to a presigned URL (S3, when asked/set)."""
    want_redirect = services.settings.download_redirect if redirect is None else redirect
    if want_redirect and services.storage.supports_presign:
        url = services.storage.presign_get(
            art.key, expires_s=services.settings.presign_expiry_s, filename=filename
        )
        return RedirectResponse(url, status_code=307)
    return StreamingResponse(
        services.storage.iter_bytes(art.key),
        media_type=content_type(filename),
        headers={
            "Content-Length": str(art.bytes),
            "Content-Disposition": f'attachment; filename="{filename}"',
        },
    )


@router.get(
    "/{job_id}/artifacts/{name:path}",
    summary="Download any stored output by name (e.g. a tiled job's tile_meshes/*.ply)",
    response_class=Response,
    responses={
        200: {"content": {"application/octet-stream": {}}, "description": "the output"},
        307: {"description": "presigned URL"},
        **responses(404, 409),
    },
)
def get_artifact(
    job_id: str,
    name: str,
    services: ServicesDep,
    tenant: TenantDep,
    redirect: bool | None = Query(
        None, description="redirect to a presigned S3 URL (default: setting)"
    ),
) -> Response:
    rec = get_record(services, tenant, job_id)
    require_succeeded(rec)
    art = rec.artifact(name)
    if art is None or art.kind == "input":
        names = [a.name for a in rec.artifacts if a.kind != "input"]
        raise HTTPException(404, f"job {job_id} has no output {name!r} (outputs: {names})")
    return _serve(services, art, name.rsplit("/", 1)[-1].replace('"', ""), redirect)


@router.get(
    "/{job_id}/report",
    summary="The JSON report (timings, counts, options, model, quality, self_check)",
    response_class=Response,
    responses={
        200: {
            "content": {"application/json": {"schema": {"type": "object"}}},
            "description": "the report",
        },
        **responses(404, 409),
    },
)
def get_report(job_id: str, services: ServicesDep, tenant: TenantDep) -> Response:
    rec = get_record(services, tenant, job_id)
    require_succeeded(rec)
    art = rec.artifact("report.json")
    if art is None:
        raise HTTPException(404, f"job {job_id} has no report")
    return Response(services.storage.get_bytes(art.key), media_type="application/json")


@router.post(
    "/{job_id}/cancel",
    response_model=JobPublic,
    status_code=202,
    summary="Cancel a queued or running job",
    responses=responses(404, 409),
)
def cancel_job(job_id: str, services: ServicesDep, tenant: TenantDep) -> JobPublic:
    get_record(services, tenant, job_id)
    services.live.request_cancel(job_id)  # first: a running worker polls this flag
    try:
        rec = services.store.update(tenant, job_id, lambda r: r if lifecycle.cancel(r) else False)
    except TransitionRefused as exc:
        raise HTTPException(409, str(exc)) from None
    if rec is None:
        raise HTTPException(404, f"no job {job_id!r}")
    return public(services, rec)


@router.delete(
    "/{job_id}",
    status_code=204,
    summary="Delete a job and all its objects",
    response_class=Response,
    responses=responses(404),
)
def delete_job(job_id: str, services: ServicesDep, tenant: TenantDep) -> Response:
    get_record(services, tenant, job_id)
    services.live.request_cancel(job_id)  # a running job stops at its next progress call
    with services.live.record_lock(job_id):
        services.store.delete(tenant, job_id)
    services.live.clear_progress(job_id)
    return Response(status_code=204)


@router.post(
    "/{job_id}/retry",
    response_model=JobPublic,
    status_code=202,
    summary="Queue a failed, degraded or cancelled job again",
    responses=responses(404, 409),
)
def retry_job(job_id: str, services: ServicesDep, tenant: TenantDep) -> JobPublic:
    get_record(services, tenant, job_id)
    limits.check_concurrent(services, tenant)
    try:
        rec = services.store.update(tenant, job_id, lifecycle.retry)
    except TransitionRefused as exc:  # refused: nothing changed, a pending cancel included
        raise HTTPException(409, str(exc)) from None
    if rec is None:
        raise HTTPException(404, f"no job {job_id!r}")
    services.live.clear_cancel(job_id)  # before queueing, so the new run does not see it
    services.enqueue(tenant, job_id)
    return public(services, rec)
