"""Bulk download: many jobs' meshes and reports as one streamed zip."""

from __future__ import annotations

from collections.abc import Iterator

from fastapi import APIRouter, HTTPException
from fastapi.responses import StreamingResponse
from zipstream import ZipStream

from core.jobs import HAS_OUTPUTS, JobRecord
from core.storage import Storage

from ..deps import ServicesDep, TenantDep
from ..errors import responses
from ..schemas import DownloadRequest

router = APIRouter(prefix="/v1/downloads", tags=["downloads"])
MAX_JOBS = 1000


def _lazy(storage: Storage, key: str) -> Iterator[bytes]:
    """Open the object only when the zip reaches it (one connection at a time)."""
    yield from storage.iter_bytes(key)


@router.post(
    "",
    summary="Stream one zip holding each job's meshes and report",
    response_class=StreamingResponse,
    responses={
        200: {"content": {"application/zip": {}}, "description": "the zip"},
        **responses(400, 404, 409),
    },
)
def bulk_download(
    body: DownloadRequest, services: ServicesDep, tenant: TenantDep
) -> StreamingResponse:
    """Members are ``<job id>/mesh.<fmt>`` and ``<job id>/report.json``, stored (meshes
    barely compress and deflate would cost CPU per byte); Zip64 is used where sizes
    need it, and the exact Content-Length is known before the first byte."""
    if not body.ids and not body.tag:
        raise HTTPException(422, "give job ids or a tag")
    recs: list[JobRecord] = []
    if body.ids:
        if len(body.ids) > MAX_JOBS:
            raise HTTPException(422, f"at most {MAX_JOBS} jobs per download")
        missing, unfinished = [], []
        for job_id in dict.fromkeys(body.ids):
            rec = services.store.get(tenant, job_id)
            if rec is None:
                missing.append(job_id)
            elif rec.state not in HAS_OUTPUTS:
                unfinished.append(f"{job_id} ({rec.state})")
            else:
                recs.append(rec)
        if missing:
            raise HTTPException(404, f"no such job(s): {', '.join(missing)}")
        if unfinished:
            raise HTTPException(409, f"not succeeded or degraded: {', '.join(unfinished)}")
    if body.tag:
        seen = {r.id for r in recs}
        cursor = None
        while True:
            page, cursor = services.store.list(
                tenant, tag=body.tag, state=HAS_OUTPUTS, cursor=cursor, limit=200
            )
            recs += [r for r in page if r.id not in seen]
            if cursor is None or len(recs) > MAX_JOBS:
                break
        if not recs:
            raise HTTPException(404, f"no succeeded or degraded jobs with tag {body.tag!r}")
    zs = ZipStream(sized=True)
    for rec in recs:
        names = [f"mesh.{f}" for f in body.formats] + (
            ["report.json"] if body.include_report else []
        )
        for name in names:
            art = rec.artifact(name)
            if art is not None:
                zs.add(_lazy(services.storage, art.key), f"{rec.id}/{name}", size=art.bytes)
    return StreamingResponse(
        zs,
        media_type="application/zip",
        headers={
            "Content-Length": str(len(zs)),
            "Content-Disposition": 'attachment; filename="meshes.zip"',
        },
    )
