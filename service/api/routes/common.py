"""Helpers the routes share: job creation, record lookup, file names (options: ../options.py)."""

from __future__ import annotations

import re
from pathlib import Path

from fastapi import HTTPException

from core.config import Settings, get_settings
from core.jobs import HAS_OUTPUTS, InputFile, JobRecord, now_iso
from core.logging import current

from ..deps import Services
from ..options import PUBLIC

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def safe_filename(name: str, *, default: str = "scan") -> str:
    base = _SAFE.sub("_", Path(name or default).name).strip("._") or default
    return base[:120]


def new_record(
    tenant: str,
    job_id: str,
    opts: dict,
    inp: InputFile,
    gt: InputFile | None,
    timings: dict,
    *,
    settings: Settings | None = None,
) -> JobRecord:
    settings = settings or get_settings()
    created = now_iso()
    return JobRecord(
        id=job_id,
        tenant=tenant,
        name=opts["name"],
        tags=opts["tags"],
        options={k: opts[k] for k in PUBLIC if k in opts}
        | (
            {"voxel": opts["voxel"], "tile_meshes": opts["tile_meshes"]}
            if opts.get("voxel")
            else {}
        ),
        formats=opts["formats"],
        input=inp,
        gt=gt,
        timings=timings,
        stage="queued",
        callback_url=opts.get("callback_url"),
        created_at=created,
        expires_at=settings.expires_at(tenant, created),
        request_id=current().get("request_id"),
    )


def get_record(services: Services, tenant: str, job_id: str) -> JobRecord:
    rec = services.store.get(tenant, job_id)
    if rec is None:
        raise HTTPException(404, f"no job {job_id!r}")
    return rec


def require_succeeded(rec: JobRecord) -> None:
    """A succeeded or degraded job (both have their mesh and report stored); else 409."""
    if rec.state not in HAS_OUTPUTS:
        raise HTTPException(409, f"job {rec.id} is {rec.state}, not succeeded or degraded: no mesh")


__all__ = [
    "get_record",
    "new_record",
    "require_succeeded",
    "safe_filename",
]
