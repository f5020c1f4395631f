"""What plain and tiled jobs share: the job's config, and storing its outputs.

:func:`job_config` turns a record's options into the pipeline's
:class:`~pipeline.config.ReconstructConfig`, once per task (the API validated
them with the same rules, so a record it saved always converts).
:func:`store_outputs` writes the meshes in the job's formats, any extra files
and the report under the job's prefix, with one content-type table
(:data:`core.jobs.CONTENT_TYPES`, which the API's downloads use too).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from core.jobs import Artifact, JobRecord, content_type
from pipeline.config import OPTIONS, ReconstructConfig
from pipeline.jsonutil import jsonable

#: pipeline options the API writes into a record itself (never a client's):
#: ``max_resolution``, the service's cap on the grid "auto" may pick
SERVICE_SET = frozenset({"max_resolution"})


def job_config(rec: JobRecord, settings: Any) -> ReconstructConfig:
    """The pipeline config of a job: its public options (mode and resolution, or
    the service's defaults) on this worker's device and weights. Tiling-only
    options (voxel, tile_meshes) are not pipeline options and stay out."""
    flat = {
        k: v
        for k, v in rec.options.items()
        if k in OPTIONS and (OPTIONS[k].public or k in SERVICE_SET)
    }
    flat.setdefault("mode", settings.default_mode)
    flat.setdefault("resolution", settings.default_resolution)
    return ReconstructConfig.from_flat(
        flat | {"device": settings.device, "weights": settings.weights}
    )


def store_outputs(
    storage: Any,
    rec: JobRecord,
    vertices: np.ndarray,
    faces: np.ndarray,
    report: dict[str, Any],
    workdir: Path,
    *,
    extra: Iterable[tuple[str, Path, str]] = (),
    vertex_values: np.ndarray | None = None,
) -> list[Artifact]:
    """Store ``mesh.<fmt>`` for each of the job's formats (with ``vertex_values``,
    the per-vertex distances of :mod:`worker.confidence`, in PLY and GLB), each
    ``(name, path, kind)`` of ``extra`` (a tiled job's per-tile meshes, the
    dashboard's point preview) and ``report.json``;
    returns their artifacts in that order. Keys depend on the job id alone, so
    a redelivered job overwrites the same objects."""
    from pipeline.meshio import save_mesh

    artifacts: list[Artifact] = []

    def put(name: str, path: Path, kind: str) -> None:
        key = rec.prefix + name
        size = storage.put_file(key, path, content_type=content_type(name))
        artifacts.append(Artifact(name=name, key=key, bytes=size, kind=kind))

    for fmt in rec.formats:
        out = workdir / f"mesh.{fmt}"
        save_mesh(vertices, faces, out, vertex_values=vertex_values)
        put(out.name, out, "mesh")
    for name, path, kind in extra:
        put(name, path, kind)
    body = json.dumps(jsonable(report), indent=1, default=str).encode()
    key = rec.prefix + "report.json"
    storage.put_bytes(key, body, content_type=content_type(key))
    artifacts.append(Artifact(name="report.json", key=key, bytes=len(body), kind="report"))
    return artifacts
