"""Upload checks before a job is queued: cheap, bounded, and with the reason for the 422.

* The format comes from the bytes (``pipeline.io.sniff_file``).
* A scan up to ``full_parse_bytes`` is parsed whole with the pipeline's reader
  (``pipeline.io.read_points``), which checks every header count against the
  file's size before allocating anything, and refuses truncated bodies.
* A larger scan is never parsed whole in the API process: its header is checked
  and a bounded sample (the first :data:`SAMPLE_POINTS` points) is read through
  the pipeline's chunked readers (``pipeline.tiling.sources.open_scan``: LAS/LAZ,
  NPY, binary PLY); the full read happens in the worker, which fails the job with
  the reason if the rest of the file is broken. Text formats that large are only
  sniffed here.
* Degenerate clouds are refused: fewer usable (finite, distinct) points than the
  pipeline's minimum (``pipeline.io.MIN_POINTS``), all points identical,
  or a zero extent.
* A MemoryError while validating is a refusal (never a 500), and at most
  ``concurrency`` validations run at once (:func:`validation_slot`), which bounds
  what validation holds in memory.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.meshio import READABLE_MESH_SUFFIXES

#: Points read from a large scan at the edge (the rest is read by the worker).
SAMPLE_POINTS = 200_000
#: Formats whose large files are checked by header and sample (chunked readers).
_STREAMED = ("las", "laz", "npy", "ply")
_slots: dict[int, threading.BoundedSemaphore] = {}
_slots_lock = threading.Lock()


class InvalidUpload(ValueError):
    """The upload cannot be used; the message is the reason shown to the client."""

    status = 422


class ValidationBusy(RuntimeError):
    """Every validation slot stayed taken: the client should retry (503)."""


@dataclass
class ScanInfo:
    format: str
    points: int
    sampled: bool = False  # True: header and a sample checked, the full read is the worker's


@contextmanager
def validation_slot(concurrency: int, *, timeout: float = 120.0):
    """At most ``concurrency`` validations at once in this process; ValidationBusy
    after ``timeout`` s without a free slot."""
    with _slots_lock:
        sem = _slots.setdefault(concurrency, threading.BoundedSemaphore(max(1, concurrency)))
    if not sem.acquire(timeout=timeout):
        raise ValidationBusy(f"{concurrency} uploads are being validated; retry in a moment")
    try:
        yield
    finally:
        sem.release()


def validate_scan(
    path: str | Path, *, filename: str, size: int, full_parse_bytes: int = 64 * 1024**2
) -> ScanInfo:
    """Check the scan at ``path``; raises InvalidUpload with the reason (named after
    ``filename``, never the temp file)."""
    from pipeline.io import PointCloudError, sniff_file

    if size == 0:
        raise InvalidUpload(f"{filename}: the file is empty")
    tmp_name = Path(path).name

    def named(msg: str) -> str:
        return msg.replace(str(path), filename).replace(tmp_name, filename)

    try:
        fmt = sniff_file(path)
        if size <= full_parse_bytes:
            info = _parse_whole(path, filename)
        elif fmt in _STREAMED:
            info = _header_and_sample(path, filename, fmt)
        else:
            info = ScanInfo(format=fmt, points=0, sampled=True)
    except PointCloudError as exc:
        raise InvalidUpload(named(str(exc))) from exc
    except MemoryError:
        raise InvalidUpload(
            f"{filename}: too large to validate (out of memory reading it); its header "
            "probably claims more points than it holds"
        ) from None
    return info


def _parse_whole(path: str | Path, filename: str) -> ScanInfo:
    from pipeline.io import read_points

    cloud = read_points(path)  # finite, unique points
    check_usable(cloud.points, filename, distinct=len(cloud.points))
    return ScanInfo(format=cloud.format, points=int(len(cloud.points)))


def _header_and_sample(path: str | Path, filename: str, fmt: str) -> ScanInfo:
    from pipeline.io import PointCloudError
    from pipeline.tiling.sources import ScanSourceError, open_scan

    p = Path(path)
    if fmt == "ply" and b"format ascii" in p.open("rb").read(4096):
        return ScanInfo(format=fmt, points=0, sampled=True)  # text: the worker reads it
    if fmt in ("las", "laz"):
        _check_las_header(p, filename)
    try:
        src = open_scan(p)
        sample = next(iter(src.chunks(SAMPLE_POINTS)), np.zeros((0, 3)))
    except (ScanSourceError, ValueError, OSError) as exc:
        if isinstance(exc, PointCloudError):
            raise
        raise PointCloudError(f"{filename}: unreadable {fmt} file ({exc})") from exc
    check_usable(sample, filename, total=src.n_points)
    return ScanInfo(format=fmt, points=int(src.n_points), sampled=True)


def _check_las_header(p: Path, filename: str) -> None:
    """The LAS/LAZ point count against the bytes after the header (as
    ``pipeline.io`` does before a whole read), so a forged count is refused at once."""
    import laspy

    from pipeline.io import PointCloudError

    try:
        with laspy.open(p) as reader:
            hdr = reader.header
            need = int(hdr.point_count) * int(hdr.point_format.size)
            body = p.stat().st_size - int(hdr.offset_to_point_data)
            compressed = bool(getattr(hdr, "are_points_compressed", False))
    except Exception as exc:
        raise PointCloudError(f"{filename}: unreadable LAS header ({exc})") from exc
    if need > (body * 256 if compressed else body):
        raise PointCloudError(
            f"{filename}: header says {hdr.point_count} points ({need} bytes), the file "
            f"holds {max(body, 0)} bytes of point data (truncated or a bad header)"
        )


def check_usable(
    points: np.ndarray, filename: str, *, distinct: int | None = None, total: int | None = None
) -> None:
    """Refuse a cloud the pipeline cannot mesh: fewer usable points than its minimum,
    all points identical, or a zero extent (InvalidUpload with the reason)."""
    from pipeline.io import MIN_POINTS

    pts = np.asarray(points, dtype=np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if total is not None and total < MIN_POINTS:
        raise InvalidUpload(
            f"{filename}: {total} points; the reconstruction needs at least {MIN_POINTS}"
        )
    if len(pts) == 0:
        raise InvalidUpload(f"{filename}: no finite points in the file")
    n = distinct if distinct is not None else len(np.unique(pts, axis=0))
    if n == 1:
        raise InvalidUpload(f"{filename}: all {len(pts)} points are identical")
    extent = float(np.max(np.ptp(pts, axis=0)))
    scale = float(np.max(np.abs(pts))) or 1.0
    if extent <= 1e-12 * scale:
        raise InvalidUpload(f"{filename}: the points have zero extent")
    if n < MIN_POINTS:
        raise InvalidUpload(
            f"{filename}: {n} usable (finite, distinct) points; the reconstruction needs "
            f"at least {MIN_POINTS}"
        )


def validate_upload(settings, path: str | Path, *, filename: str, size: int) -> ScanInfo:
    """:func:`validate_scan` with the service's limits, in one of its validation slots."""
    with validation_slot(settings.validate_concurrency):
        return validate_scan(
            path, filename=filename, size=size, full_parse_bytes=settings.validate_full_bytes
        )


def validate_mesh(path: str | Path, *, filename: str, size: int) -> int:
    """Load a ground-truth mesh with trimesh; returns its face count. A mesh with no
    faces or no area (degenerate triangles only) cannot be scored: refused."""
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
    except MemoryError:
        raise InvalidUpload(f"{filename}: the GT mesh is too large to read") from None
    except Exception as exc:
        raise InvalidUpload(f"{filename}: could not be read as a mesh: {exc}") from exc
    if len(getattr(mesh, "faces", ())) == 0:
        raise InvalidUpload(f"{filename}: the GT mesh has no faces")
    if not float(mesh.area) > 0:
        raise InvalidUpload(f"{filename}: the GT mesh has zero area (degenerate triangles only)")
    return int(len(mesh.faces))
