"""Helpers the routes share: option parsing, job creation, record lookup."""

from __future__ import annotations

import re
from pathlib import Path

from fastapi import HTTPException

from core.jobs import MESH_FORMATS, TERMINAL, InputFile, JobRecord, JobState

from ..deps import Services

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def safe_filename(name: str, *, default: str = "scan") -> str:
    base = _SAFE.sub("_", Path(name or default).name).strip("._") or default
    return base[:120]


def job_options(
    services: Services, *, mode, resolution, formats, name, tags, voxel=None, tile_meshes=None
) -> dict:
    """Checked job options (422 naming the bad value).

    ``voxel`` (metres, or "auto") makes a tiled job: the worker splits the scan
    into tiles of ``resolution`` voxels and reconstructs them as separate tasks
    (worker/tiled.py); ``tile_meshes`` also stores each tile's mesh.
    """
    s = services.settings
    mode = mode or s.default_mode
    if mode not in ("adaptive", "baseline"):
        raise HTTPException(422, f"mode must be 'adaptive' or 'baseline', not {mode!r}")
    try:
        res = int(resolution) if resolution not in (None, "") else s.default_resolution
    except (TypeError, ValueError):
        raise HTTPException(422, f"resolution must be an integer, not {resolution!r}") from None
    if not 16 <= res <= s.max_resolution:
        raise HTTPException(422, f"resolution must be in 16..{s.max_resolution}, not {res}")
    if isinstance(formats, str):
        formats = [f.strip().lower() for f in formats.split(",") if f.strip()]
    formats = list(dict.fromkeys(formats or ["ply"]))
    bad = [f for f in formats if f not in MESH_FORMATS]
    if bad:
        raise HTTPException(422, f"unknown mesh format(s) {bad}; allowed: {list(MESH_FORMATS)}")
    if isinstance(tags, str):
        tags = [t.strip() for t in tags.split(",") if t.strip()]
    tags = list(dict.fromkeys(tags or []))
    if any(len(t) > 64 for t in tags) or len(tags) > 32:
        raise HTTPException(422, "at most 32 tags of at most 64 characters")
    if name is not None and len(name) > 200:
        raise HTTPException(422, "name is longer than 200 characters")
    if voxel in ("", None):
        voxel = None
    elif str(voxel).strip().lower() != "auto":
        try:
            voxel = float(voxel)
        except (TypeError, ValueError):
            raise HTTPException(
                422, f"voxel must be a length in metres or 'auto', not {voxel!r}"
            ) from None
        if not voxel > 0:
            raise HTTPException(422, f"voxel must be positive, not {voxel}")
    else:
        voxel = "auto"
    tiles = str(tile_meshes).strip().lower() in ("1", "true", "yes", "on")
    return {
        "mode": mode, "resolution": res, "formats": formats, "name": name or None, "tags": tags,
        "voxel": voxel, "tile_meshes": tiles,
    }  # fmt: skip


def new_record(
    tenant: str, job_id: str, opts: dict, inp: InputFile, gt: InputFile | None, timings: dict
) -> JobRecord:
    return JobRecord(
        id=job_id,
        tenant=tenant,
        name=opts["name"],
        tags=opts["tags"],
        options={"mode": opts["mode"], "resolution": opts["resolution"]}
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
    )


def get_record(services: Services, tenant: str, job_id: str) -> JobRecord:
    rec = services.store.get(tenant, job_id)
    if rec is None:
        raise HTTPException(404, f"no job {job_id!r}")
    return rec


def require_succeeded(rec: JobRecord) -> None:
    if rec.state != JobState.SUCCEEDED:
        raise HTTPException(409, f"job {rec.id} is {rec.state}, not succeeded: no mesh yet")


__all__ = [
    "TERMINAL",
    "get_record",
    "job_options",
    "new_record",
    "require_succeeded",
    "safe_filename",
]
