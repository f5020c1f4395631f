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
#: Fewest usable points a cloud may have (the patch needs > 5 neighbours somewhere).
#: Here, not in ``pipeline.reconstruct``, so the API's upload check can use it
#: without importing torch (200 MB and seconds in the API process).
MIN_POINTS = 10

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


#: Bytes per PLY scalar type (both spellings of the spec).
_PLY_SIZES = {
    **dict.fromkeys(("char", "int8", "uchar", "uint8"), 1),
    **dict.fromkeys(("short", "int16", "ushort", "uint16"), 2),
    **dict.fromkeys(("int", "int32", "uint", "uint32", "float", "float32"), 4),
    **dict.fromkeys(("double", "float64"), 8),
}
#: A header larger than this is not a header (no reader reads past it).
_MAX_HEADER = 1 << 20


def _header_lines(path: Path, last: bytes) -> tuple[list[str], int]:
    """The header lines of a PLY/PCD file up to the line starting with ``last``,
    and the byte offset of the body; a header that never ends is an error."""
    lines: list[str] = []
    with open(path, "rb") as fh:
        while True:
            line = fh.readline(_MAX_HEADER)
            if not line or fh.tell() > _MAX_HEADER:
                raise PointCloudError(
                    f"{path.name}: the header has no {last.decode()!r} line (truncated header?)"
                )
            text = line.decode("ascii", errors="replace").strip()
            lines.append(text)
            if text.lower().startswith(last.decode().lower()):
                return lines, fh.tell()


def _check_ply_header(path: Path) -> int:
    """The vertex count of a PLY header, after checking the body can hold it.

    ASCII: one line per element record, so the body needs at least as many
    lines as the elements' counts add up to. Binary: every record of the vertex
    element (and of the elements before it) has a fixed or least size, so the
    body needs at least their sum. A file short of that is truncated; refusing it
    here also keeps a lying count from allocating anything.
    """
    lines, start = _header_lines(path, b"end_header")
    fmt = "ascii"
    elements: list[list] = []  # [name, count, least record bytes]
    for ln in lines:
        parts = ln.split()
        if not parts:
            continue
        if parts[0] == "format" and len(parts) > 1:
            fmt = parts[1]
        elif parts[0] == "element" and len(parts) == 3:
            try:
                elements.append([parts[1], int(parts[2]), 0])
            except ValueError:
                raise PointCloudError(f"{path.name}: bad PLY element line {ln!r}") from None
        elif parts[0] == "property" and elements and len(parts) >= 3:
            kind = parts[2] if parts[1] == "list" else parts[1]  # a list's count type
            size = _PLY_SIZES.get(kind)
            if size is None:
                raise PointCloudError(f"{path.name}: unknown PLY property type {kind!r}")
            elements[-1][2] += size
    vertex = next((e for e in elements if e[0] == "vertex"), None)
    if vertex is None:
        raise PointCloudError(f"{path.name}: the PLY header has no vertex element")
    if vertex[1] < 0 or any(e[1] < 0 for e in elements):
        raise PointCloudError(f"{path.name}: negative element count in the PLY header")
    body = path.stat().st_size - start
    if fmt == "ascii":
        needed = sum(e[1] for e in elements)
        with open(path, "rb") as fh:
            fh.seek(start)
            data = fh.read()
        have = data.count(b"\n") + (0 if data.endswith(b"\n") or not data else 1)
        if have < needed:
            raise PointCloudError(
                f"{path.name}: truncated PLY: the header says {vertex[1]} vertices "
                f"({needed} records in all), the body has {have} lines"
            )
    else:
        upto = elements[: elements.index(vertex) + 1]
        needed = sum(e[1] * e[2] for e in elements)
        if needed > body:
            least_v = sum(e[1] * e[2] for e in upto)
            raise PointCloudError(
                f"{path.name}: truncated PLY: the header says {vertex[1]} vertices of "
                f"{vertex[2]} bytes ({needed} bytes at least in all, {least_v} up to the "
                f"vertices), the body has {body} bytes"
            )
    return vertex[1]


def _read_ply(path: Path) -> np.ndarray:
    import trimesh

    expected = _check_ply_header(path)
    geom = trimesh.load(path, file_type="ply", process=False, force=None)
    if isinstance(geom, trimesh.Scene):
        parts = [g.vertices for g in geom.geometry.values() if hasattr(g, "vertices")]
        verts = np.concatenate(parts) if parts else np.zeros((0, 3))
    else:
        verts = getattr(geom, "vertices", None)
        if verts is None:
            raise PointCloudError(f"{path.name}: the PLY file has no vertex element")
    if len(verts) != expected:
        raise PointCloudError(
            f"{path.name}: PLY header says {expected} vertices, the body holds {len(verts)}"
        )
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
    fmt = np.lib.format
    with open(path, "rb") as fh:
        version = fmt.read_magic(fh)
        # v3 differs from v2 only by a UTF-8 header, which no numeric dtype needs
        read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
        shape, _, dtype = read(fh)
        start = fh.tell()
    if dtype.hasobject:
        raise PointCloudError(f"{path.name}: the NPY file holds Python objects (refused)")
    needed = int(np.prod(shape, dtype=object)) * dtype.itemsize
    body = path.stat().st_size - start
    if needed > body:
        raise PointCloudError(
            f"{path.name}: truncated NPY: the header says shape {shape} of {dtype} "
            f"({needed} bytes), the file holds {body} bytes after its header"
        )
    arr = np.load(path, allow_pickle=False)
    if arr.dtype.names:
        names = {n.lower(): n for n in arr.dtype.names}
        if not all(k in names for k in "xyz"):
            raise PointCloudError(f"{path.name}: structured array without x, y, z fields")
        return np.stack([arr[names[k]].astype(np.float64).ravel() for k in "xyz"], axis=1)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise PointCloudError(f"{path.name}: expected an (n, 3+) array, got shape {arr.shape}")
    return arr[:, :3]


#: PCD TYPE/SIZE -> numpy kind.
_PCD_KINDS = {"F": "f", "I": "i", "U": "u"}
#: LZF never expands a run by more than about 88x (a 3-byte back reference of
#: at most 264 bytes): a binary_compressed header claiming more is a lie.
_LZF_MAX_RATIO = 100


@dataclass(frozen=True)
class _PcdHeader:
    fields: list[str]
    dtype: np.dtype  # one record, fields in file order (COUNT > 1 as sub-arrays)
    points: int
    data: str  # ascii, binary or binary_compressed
    start: int  # byte offset of the body

    @property
    def columns(self) -> int:
        """Values per ASCII line: the COUNTs added up."""
        return sum(int(np.prod(self.dtype[f].shape or (1,))) for f in self.fields)


def _pcd_header(path: Path) -> _PcdHeader:
    """Parse and check a PCD header (PCL's rules: WIDTH x HEIGHT = POINTS)."""
    lines, start = _header_lines(path, b"DATA")
    head: dict[str, list[str]] = {}
    for ln in lines:
        parts = ln.split()
        if parts and not parts[0].startswith("#"):
            head[parts[0].upper()] = parts[1:]
    name = path.name
    fields = head.get("FIELDS", [])
    n = len(fields)
    sizes, types = head.get("SIZE", []), head.get("TYPE", [])
    counts = head.get("COUNT", ["1"] * n)
    if not n or not len(sizes) == len(types) == len(counts) == n:
        raise PointCloudError(
            f"{name}: PCD header FIELDS/SIZE/TYPE/COUNT disagree "
            f"({n} fields, {len(sizes)} sizes, {len(types)} types, {len(counts)} counts)"
        )
    if not all(f in fields for f in ("x", "y", "z")):
        raise PointCloudError(f"{name}: PCD fields {fields} lack x, y, z")
    try:
        width, height = int(head["WIDTH"][0]), int(head.get("HEIGHT", ["1"])[0])
        points = int(head["POINTS"][0]) if "POINTS" in head else width * height
        dtype = np.dtype(
            [
                (f, f"<{_PCD_KINDS[t.upper()]}{int(s)}", (int(c),) if int(c) > 1 else ())
                for f, s, t, c in zip(fields, sizes, types, counts, strict=True)
            ]
        )
    except (KeyError, IndexError, ValueError, TypeError) as exc:
        raise PointCloudError(f"{name}: bad PCD header ({exc})") from None
    if points < 0 or width * height != points:
        raise PointCloudError(
            f"{name}: PCD header says WIDTH x HEIGHT = {width} x {height} but POINTS {points}"
        )
    data = (head.get("DATA") or ["?"])[0].lower()
    if data not in ("ascii", "binary", "binary_compressed"):
        raise PointCloudError(f"{name}: unknown PCD DATA {data!r}")
    return _PcdHeader(fields, dtype, points, data, start)


def _read_pcd(path: Path) -> np.ndarray:
    """ASCII (values split on any run of spaces/tabs, as PCL does), binary, and
    binary_compressed PCD; the body is checked against the header's POINTS
    before anything is allocated for it."""
    h = _pcd_header(path)
    name = path.name
    body = path.stat().st_size - h.start
    if h.data == "ascii":
        cols = h.columns
        if h.points * cols * 2 > body + 1:  # each value takes at least "0 "
            raise PointCloudError(
                f"{name}: truncated PCD: the header says {h.points} points of {cols} values, "
                f"the body has {body} bytes"
            )
        with open(path, "rb") as fh:
            fh.seek(h.start)
            text = fh.read().decode("ascii", errors="strict")
        rows = [ln for ln in text.splitlines() if ln.strip()]
        if len(rows) != h.points:
            raise PointCloudError(
                f"{name}: PCD header says {h.points} points, the data holds {len(rows)} "
                "rows (truncated?)"
            )
        values = " ".join(rows).split()
        if len(values) != h.points * cols:
            raise PointCloudError(f"{name}: PCD rows do not all have {cols} values")
        try:
            table = np.array(values, dtype=np.float64).reshape(h.points, cols)
        except ValueError as exc:
            raise PointCloudError(f"{name}: non-numeric value in the PCD body ({exc})") from None
        offsets = np.cumsum([0] + [int(np.prod(h.dtype[f].shape or (1,))) for f in h.fields])
        return np.stack([table[:, offsets[h.fields.index(k)]] for k in "xyz"], axis=1)
    needed = h.points * h.dtype.itemsize
    if h.data == "binary":
        if needed > body:
            raise PointCloudError(
                f"{name}: truncated PCD: the header says {h.points} points of "
                f"{h.dtype.itemsize} bytes ({needed}), the body has {body} bytes"
            )
        with open(path, "rb") as fh:
            fh.seek(h.start)
            rec = np.frombuffer(fh.read(needed), dtype=h.dtype, count=h.points)
        return np.stack([rec[k].astype(np.float64) for k in "xyz"], axis=1)
    import struct

    import pypcd4

    with open(path, "rb") as fh:
        fh.seek(h.start)
        sizes = fh.read(8)
    if len(sizes) < 8:
        raise PointCloudError(f"{name}: truncated PCD: no compressed-size record")
    packed, unpacked = struct.unpack("<II", sizes)
    if unpacked != needed or packed > body - 8 or unpacked > _LZF_MAX_RATIO * max(packed, 1):
        raise PointCloudError(
            f"{name}: bad binary_compressed PCD: the header says {h.points} points "
            f"({needed} bytes), the body claims {packed} compressed -> {unpacked} bytes "
            f"and has {body - 8}"
        )
    pc = pypcd4.PointCloud.from_path(path)
    return pc.numpy(("x", "y", "z"))


#: A LAZ file holds at least this many bytes per this many points' raw records
#: (LAZ reaches 5-20x on real data; a header claiming far more is a lie).
_LAZ_MAX_RATIO = 256


def _read_las(path: Path) -> np.ndarray:
    """LAS/LAZ: the header's point count is checked against the file size before
    the points are read, and the coordinates are the header's integer records
    scaled: ``X * scale + offset`` per axis (what the header says, in float64)."""
    import laspy

    name = path.name
    with laspy.open(path) as reader:
        hdr = reader.header
        expected = int(hdr.point_count)
        record = int(hdr.point_format.size)
        body = path.stat().st_size - int(hdr.offset_to_point_data)
        compressed = bool(getattr(hdr, "are_points_compressed", False)) or path.suffix == ".laz"
        limit = body * _LAZ_MAX_RATIO if compressed else body
        if expected * record > limit:
            raise PointCloudError(
                f"{name}: {'LAZ' if compressed else 'LAS'} header says {expected} points of "
                f"{record} bytes ({expected * record} bytes), the file holds {max(body, 0)} "
                "bytes of point data (truncated or a bad header)"
            )
        las = reader.read()
    n = len(las.points)
    if n != expected:
        raise PointCloudError(
            f"{name}: LAS header says {expected} points, the file holds {n} (truncated?)"
        )
    scales, offsets = np.asarray(hdr.scales, np.float64), np.asarray(hdr.offsets, np.float64)
    raw = np.stack([np.asarray(las.X), np.asarray(las.Y), np.asarray(las.Z)], axis=1)
    return raw.astype(np.float64) * scales + offsets


def _read_e57(path: Path) -> np.ndarray:
    import pye57

    e57 = pye57.E57(str(path))
    try:
        claimed = sum(int(e57.get_header(i).point_count) for i in range(e57.scan_count))
        if claimed > 8 * path.stat().st_size:  # under a bit per point: not a real file
            raise PointCloudError(
                f"{path.name}: E57 header says {claimed} points, the file has only "
                f"{path.stat().st_size} bytes (truncated or a bad header)"
            )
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
