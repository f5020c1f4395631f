"""Upload checks before a job is queued: the format from the bytes, then a real parse.

A scan is accepted only if ``pipeline.io.read_points`` reads at least one
finite point from it, so everything the worker is given can be reconstructed
(and every refusal names the reason, for the 422 body).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.meshio import READABLE_MESH_SUFFIXES


class InvalidUpload(ValueError):
    """The upload cannot be used; the message is the reason shown to the client."""


@dataclass
class ScanInfo:
    format: str
    points: int


def validate_scan(path: str | Path, *, filename: str, size: int) -> ScanInfo:
    """Parse the scan at ``path`` with the pipeline's reader; raises InvalidUpload.

    ``read_points`` sniffs the format from the bytes (refusing a name whose
    suffix promises a signature the bytes lack) and reads every point, so a
    truncated or corrupt file is caught here and not in the worker.
    """
    from pipeline.io import PointCloudError, read_points

    if size == 0:
        raise InvalidUpload(f"{filename}: the file is empty")
    tmp_name = Path(path).name
    try:
        cloud = read_points(path)
    except PointCloudError as exc:
        raise InvalidUpload(
            str(exc).replace(str(path), filename).replace(tmp_name, filename)
        ) from exc
    n = int(len(cloud.points))
    if n == 0:
        raise InvalidUpload(f"{filename}: no finite points in the file")
    return ScanInfo(format=cloud.format, points=n)


def validate_mesh(path: str | Path, *, filename: str, size: int) -> int:
    """Load a ground-truth mesh with trimesh; returns its face count."""
    import trimesh

    if size == 0:
        raise InvalidUpload(f"{filename}: the GT mesh file is empty")
    suffix = Path(filename).suffix.lower()
    if suffix not in READABLE_MESH_SUFFIXES:
        raise InvalidUpload(
            f"{filename}: GT mesh must be one of {', '.join(READABLE_MESH_SUFFIXES)}"
        )
    try:
        mesh = trimesh.load(path, file_type=suffix.lstrip("."), force="mesh", process=False)
    except Exception as exc:
        raise InvalidUpload(f"{filename}: could not be read as a mesh: {exc}") from exc
    if len(getattr(mesh, "faces", ())) == 0:
        raise InvalidUpload(f"{filename}: the GT mesh has no faces")
    return int(len(mesh.faces))
