"""Point-cloud files -> float64 points with an offset, one reader per format.

Formats: PLY (ascii/binary, via trimesh), XYZ/TXT/CSV/PTS text, NPY, PCD (ascii,
binary, binary_compressed, via pypcd4), LAS/LAZ (laspy + lazrs), E57 (pye57, all
scans, pose applied) and KITTI-style float32 x4 ``.bin``. The format is decided
from the file's first bytes where the format has a signature, and from the suffix
only where it has none (text, KITTI), so a file with a lying suffix is refused
with a reason instead of being parsed into garbage.

LiDAR coordinates are large (UTM eastings ~ 5e5, northings ~ 5e6): the points are
kept in float64 *relative to* ``offset`` (a rounded bounding-box corner), so every
later stage works on small numbers and the mesh can be mapped back exactly.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["PointCloud", "PointCloudError", "read_points", "sniff_file", "sniff_format", "FORMATS"]

#: Formats ``read_points`` understands (the ``PointCloud.format`` values).
FORMATS = ("ply", "xyz", "npy", "pcd", "las", "laz", "e57", "kitti-bin")

_TEXT_SUFFIXES = {".xyz", ".txt", ".csv", ".pts", ".asc"}
_SUFFIX_FORMAT = {
    ".ply": "ply",
    ".npy": "npy",
    ".pcd": "pcd",
    ".las": "las",
    ".laz": "laz",
    ".e57": "e57",
    ".bin": "kitti-bin",
    **{s: "xyz" for s in _TEXT_SUFFIXES},
}
#: Offsets are only used when coordinates are this large (metres, say): small
#: synthetic shapes keep ``offset = 0`` so their points are the file's numbers.
_OFFSET_ABOVE = 1.0e4


class PointCloudError(ValueError):
    """A point-cloud file could not be read; the message names the file and why."""


@dataclass
class PointCloud:
    """Points read from a file, cleaned of non-finite values and exact duplicates.

    Attributes
    ----------
    points : (n, 3) float64
        Coordinates relative to ``offset`` (input coordinates = points + offset).
    offset : (3,) float64
        Zero for small coordinates; a rounded corner of the bounding box for large
        (UTM-like) ones, so that ``points`` keep full precision.
    source : str
        The file name (or a label for in-memory clouds).
    format : str
        One of :data:`FORMATS`.
    n_read, n_nonfinite, n_duplicates : int
        Points in the file, and how many were dropped for NaN/inf or as exact
        duplicates of an earlier point.
    """

    points: np.ndarray
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    source: str = "<memory>"
    format: str = "npy"
    n_read: int = 0
    n_nonfinite: int = 0
    n_duplicates: int = 0

    def __post_init__(self) -> None:
        self.points = np.asanyarray(self.points, dtype=np.float64)
        self.offset = np.asanyarray(self.offset, dtype=np.float64).reshape(3)
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"points must be (n, 3), got {self.points.shape}")
        if not self.n_read:
            self.n_read = len(self.points)

    @classmethod
    def from_array(cls, points: np.ndarray, *, source: str = "<memory>") -> PointCloud:
        """Clean an in-memory (n, 3) array exactly as a file would be cleaned."""
        arr = np.asanyarray(points, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise PointCloudError(f"{source}: points must be (n, 3), got {arr.shape}")
        return _finish(arr, source=source, fmt="npy")


def sniff_format(head: bytes, name: str | None = None) -> str | None:
    """Guess a file's format from its first bytes (and its name where needed).

    Parameters
    ----------
    head : bytes
        The first bytes of the file (512 are plenty; LAS needs 105).
    name : str, optional
        The file name; used for formats without a signature (text, KITTI) and
        to tell LAS from LAZ when ``head`` is too short to hold the flag.

    Returns
    -------
    str or None
        One of :data:`FORMATS`, or None when nothing matches (including a file
        whose suffix promises a signature the bytes do not have).
    """
    suffix = Path(name).suffix.lower() if name else ""
    if head.startswith(b"ply"):
        return "ply"
    if head.startswith(b"LASF"):
        if len(head) > 104:
            # bit 7 (and 6) of the point data format id flags compressed LAZ
            return "laz" if head[104] & 0x80 else "las"
        return "laz" if suffix == ".laz" else "las"
    if head.startswith(b"ASTM-E57"):
        return "e57"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    stripped = head.lstrip()
    if stripped.startswith(b"# .PCD") or stripped.startswith(b"VERSION"):
        return "pcd"
    fmt = _SUFFIX_FORMAT.get(suffix)
    if fmt == "xyz" and _looks_like_text(head):
        return "xyz"
    if fmt == "kitti-bin":
        return "kitti-bin"
    return None


def sniff_file(path: str | os.PathLike) -> str:
    """The format of a file from its first bytes (:func:`sniff_format`): the one
    format check of every reader, whole-cloud or chunked (``pipeline.tiling``).

    Raises
    ------
    PointCloudError
        The file is missing, empty, or of no known format (the message says why).
    """
    path = Path(path)
    name = path.name
    if not path.is_file():
        raise PointCloudError(f"{name}: no such file")
    if path.stat().st_size == 0:
        raise PointCloudError(f"{name}: the file is empty")
    with open(path, "rb") as fh:
        head = fh.read(512)
    fmt = sniff_format(head, name)
    if fmt is None:
        raise PointCloudError(f"{name}: {_why_unknown(head, name)}")
    return fmt


def read_points(path: str | os.PathLike) -> PointCloud:
    """Read a point-cloud file into a cleaned :class:`PointCloud`.

    Parameters
    ----------
    path : str or path-like
        A file in one of :data:`FORMATS`.

    Returns
    -------
    PointCloud
        Finite, unique points relative to a float64 offset, with the counts of
        what was dropped.

    Raises
    ------
    PointCloudError
        The file is missing, empty, of an unknown format, truncated or otherwise
        unreadable, or holds no finite point; the message names the file.
    """
    path = Path(path)
    name = path.name
    fmt = sniff_file(path)
    try:
        raw = _READERS[fmt](path)
    except PointCloudError:
        raise
    except MemoryError:
        raise
    except Exception as exc:  # any reader failure is a broken file to the caller
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise PointCloudError(f"{name}: unreadable {fmt} file ({reason})") from exc
    raw = np.asarray(raw, dtype=np.float64)
    if raw.ndim != 2 or raw.shape[1] != 3:
        raise PointCloudError(f"{name}: expected x, y, z columns, got an array of {raw.shape}")
    if len(raw) == 0:
        raise PointCloudError(f"{name}: the file holds no points")
    return _finish(raw, source=name, fmt=fmt)


# --------------------------------------------------------------------------- cleaning


def _finish(raw: np.ndarray, *, source: str, fmt: str) -> PointCloud:
    """Drop non-finite rows and exact duplicates, choose the offset, count drops."""
    n_read = len(raw)
    finite = np.isfinite(raw).all(axis=1)
    pts = raw[finite]
    n_nonfinite = int(n_read - len(pts))
    if len(pts) == 0:
        raise PointCloudError(f"{source}: no finite point among {n_read}")
    pts = pts + 0.0  # -0.0 -> 0.0 so the byte-wise duplicate test sees them equal
    rows = np.ascontiguousarray(pts).view(np.dtype((np.void, 24))).ravel()
    _, first = np.unique(rows, return_index=True)
    first.sort()  # keep file order among the survivors: deterministic downstream
    n_duplicates = int(len(pts) - len(first))
    pts = pts[first]
    lo = pts.min(axis=0)
    offset = np.zeros(3)
    if np.abs(pts).max() > _OFFSET_ABOVE:
        offset = np.floor(lo)
        pts = pts - offset
    return PointCloud(
        points=pts,
        offset=offset,
        source=source,
        format=fmt,
        n_read=n_read,
        n_nonfinite=n_nonfinite,
        n_duplicates=n_duplicates,
    )


def _looks_like_text(head: bytes) -> bool:
    """True for printable ASCII/UTF-8 (a text point list), False for binary."""
    if not head:
        return False
    if b"\x00" in head:
        return False
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        # the 512-byte cut may split a multi-byte character: retry shorter
        try:
            text = head[:-4].decode("utf-8")
        except UnicodeDecodeError:
            return False
    printable = sum(c.isprintable() or c in "\r\n\t" for c in text)
    return printable >= 0.95 * len(text)


def _why_unknown(head: bytes, name: str) -> str:
    """Say why the bytes do not match the suffix (or that the suffix is unknown)."""
    suffix = Path(name).suffix.lower()
    fmt = _SUFFIX_FORMAT.get(suffix)
    kind = "text" if _looks_like_text(head) else "binary data"
    signatures = {
        "ply": "'ply'",
        "las": "'LASF'",
        "laz": "'LASF'",
        "e57": "'ASTM-E57'",
        "npy": "'\\x93NUMPY'",
        "pcd": "a '# .PCD' or 'VERSION' header",
    }
    if fmt in signatures:
        return (
            f"the suffix says {fmt.upper()} but the file does not start with "
            f"{signatures[fmt]} (it looks like {kind}); refusing to guess"
        )
    if fmt == "xyz":
        return "the suffix says text (x y z per line) but the file is binary"
    known = ", ".join(sorted(_SUFFIX_FORMAT))
    return f"unknown point-cloud format (suffix {suffix or 'none'!r}; known: {known})"


# --------------------------------------------------------------------------- readers


def _read_ply(path: Path) -> np.ndarray:
    import trimesh

    geom = trimesh.load(path, file_type="ply", process=False, force=None)
    if isinstance(geom, trimesh.Scene):
        parts = [g.vertices for g in geom.geometry.values() if hasattr(g, "vertices")]
        verts = np.concatenate(parts) if parts else np.zeros((0, 3))
    else:
        verts = getattr(geom, "vertices", None)
        if verts is None:
            raise PointCloudError(f"{path.name}: the PLY file has no vertex element")
    return np.asarray(verts, dtype=np.float64)


def _read_xyz(path: Path) -> np.ndarray:
    """Whitespace/comma/semicolon separated numbers, header and comment lines skipped.

    Parsing the whole body with one ``np.array(str.split())`` is ~10x faster than
    ``np.loadtxt`` on a million lines.
    """
    text = path.read_bytes().decode("utf-8", errors="strict")
    lines = text.splitlines()
    start = 0
    # skip leading header/comment lines (e.g. "x,y,z" or "# exported by ...")
    while start < len(lines) and not _numeric_line(lines[start]):
        start += 1
        if start > 100:
            break
    if start >= len(lines) or not _numeric_line(lines[start]):
        raise PointCloudError(f"{path.name}: no numeric x y z line found in the text file")
    body = [ln for ln in lines[start:] if ln.strip() and not ln.lstrip().startswith(("#", "//"))]
    first = _split(body[0])
    ncols = len(first)
    if ncols < 3:
        raise PointCloudError(f"{path.name}: lines have {ncols} columns; need at least x y z")
    joined = " ".join(body).replace(",", " ").replace(";", " ")
    try:
        values = np.array(joined.split(), dtype=np.float64)
    except ValueError as exc:
        raise PointCloudError(f"{path.name}: non-numeric value in the text body ({exc})") from exc
    if values.size % ncols:
        raise PointCloudError(
            f"{path.name}: lines do not all have {ncols} columns (truncated or ragged file)"
        )
    return values.reshape(-1, ncols)[:, :3]


def _split(line: str) -> list[str]:
    return line.replace(",", " ").replace(";", " ").split()


def _numeric_line(line: str) -> bool:
    parts = _split(line)
    if len(parts) < 3:
        return False
    try:
        [float(p) for p in parts]
    except ValueError:
        return False
    return True


def _read_npy(path: Path) -> np.ndarray:
    arr = np.load(path, allow_pickle=False)
    if arr.dtype.names:
        names = {n.lower(): n for n in arr.dtype.names}
        if not all(k in names for k in "xyz"):
            raise PointCloudError(f"{path.name}: structured array without x, y, z fields")
        return np.stack([arr[names[k]].astype(np.float64).ravel() for k in "xyz"], axis=1)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise PointCloudError(f"{path.name}: expected an (n, 3+) array, got shape {arr.shape}")
    return arr[:, :3]


def _read_pcd(path: Path) -> np.ndarray:
    import pypcd4

    pc = pypcd4.PointCloud.from_path(path)
    fields = pc.fields
    if not all(f in fields for f in ("x", "y", "z")):
        raise PointCloudError(f"{path.name}: PCD fields {list(fields)} lack x, y, z")
    xyz = pc.numpy(("x", "y", "z"))
    expected = int(pc.metadata.points)
    if len(xyz) != expected:
        raise PointCloudError(
            f"{path.name}: PCD header says {expected} points, the data holds {len(xyz)} (truncated?)"
        )
    return xyz


def _read_las(path: Path) -> np.ndarray:
    import laspy

    with laspy.open(path) as reader:
        expected = int(reader.header.point_count)
        las = reader.read()
    n = len(las.points)
    if n != expected:
        raise PointCloudError(
            f"{path.name}: LAS header says {expected} points, the file holds {n} (truncated?)"
        )
    # scaled float64 (X * scale + offset): ~1e-9 relative error, well under a mm in UTM
    return np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)


def _read_e57(path: Path) -> np.ndarray:
    import pye57

    e57 = pye57.E57(str(path))
    try:
        parts = []
        for i in range(e57.scan_count):
            scan = e57.read_scan(i, ignore_missing_fields=True)
            if "cartesianX" not in scan:
                raise PointCloudError(f"{path.name}: E57 scan {i} has no cartesian coordinates")
            parts.append(
                np.stack([scan["cartesianX"], scan["cartesianY"], scan["cartesianZ"]], axis=1)
            )
    finally:
        close = getattr(e57, "close", None)
        if close is not None:
            close()
    if not parts:
        raise PointCloudError(f"{path.name}: the E57 file holds no scan")
    return np.concatenate(parts).astype(np.float64)


def _read_kitti(path: Path) -> np.ndarray:
    data = path.read_bytes()
    if len(data) % 16:
        raise PointCloudError(
            f"{path.name}: {len(data)} bytes is not a whole number of float32 x, y, z, "
            "intensity records (KITTI .bin)"
        )
    return np.frombuffer(data, dtype="<f4").reshape(-1, 4)[:, :3].astype(np.float64)


_READERS: dict[str, Callable[[Path], np.ndarray]] = {
    "ply": _read_ply,
    "xyz": _read_xyz,
    "npy": _read_npy,
    "pcd": _read_pcd,
    "las": _read_las,
    "laz": _read_las,
    "e57": _read_e57,
    "kitti-bin": _read_kitti,
}
