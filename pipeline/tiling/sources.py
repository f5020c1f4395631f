"""Chunked point readers for scans too big to load: LAS/LAZ, NPY and binary PLY.

Each source yields (n, 3) float64 chunks in input coordinates and knows its
bounding box, so the tiler can lay tiles before it reads a point and never
holds more than one chunk. LAS/LAZ use laspy's chunk iterator (the header gives
the box); NPY and binary PLY are memory-mapped (one cheap pass for the box).
Other formats fall back to :func:`pipeline.io.read_points`, which loads the
whole cloud: fine for small files, stated in the source's ``streamed`` flag.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEFAULT_CHUNK = 1_000_000

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


class ScanSourceError(ValueError):
    """A scan file cannot be read in chunks; the message names file and reason."""


@dataclass
class ScanSource:
    """A scan readable chunk by chunk.

    Attributes
    ----------
    path : Path
    format : str
        "las", "laz", "npy", "ply" or the fallback reader's format.
    n_points : int
        Points in the file (before dropping non-finite ones).
    streamed : bool
        False when the fallback loaded the whole cloud into memory.
    """

    path: Path
    format: str
    n_points: int
    streamed: bool
    _array: np.ndarray | None = None  # memory map or loaded cloud (input coords)
    _offset: np.ndarray | None = None  # added to _array rows (fallback reader)

    @classmethod
    def from_array(
        cls,
        points: np.ndarray,
        *,
        offset: np.ndarray | None = None,
        name: str = "points",
        format: str = "array",
    ) -> ScanSource:
        """A cloud already in memory ((n, 3) rows; input = row + ``offset``), e.g.
        the points :func:`pipeline.reconstruct.reconstruct` has read, as a source."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ScanSourceError(f"{name}: expected an (n, >=3) array, got {pts.shape}")
        off = None if offset is None else np.asarray(offset, dtype=np.float64)
        return cls(Path(name), format, len(pts), False, _array=pts, _offset=off)

    def _reads_las(self) -> bool:
        """Whether points come from the LAS/LAZ file itself: not when they are in
        memory already (:meth:`from_array` keeps the file's format as a label, and
        its ``path`` is only a name: ``geola reconstruct /some/dir/scan.laz`` that
        goes to automatic tiles would reopen "scan.laz" in the working folder)."""
        return self._array is None and self.format in ("las", "laz")

    def chunks(self, chunk_size: int = DEFAULT_CHUNK) -> Iterator[np.ndarray]:
        """Yield (n, 3) float64 chunks in input coordinates, non-finite rows kept."""
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        if self._reads_las():
            import laspy

            with laspy.open(self.path) as reader:
                for chunk in reader.chunk_iterator(chunk_size):
                    yield np.stack(
                        [np.asarray(chunk.x), np.asarray(chunk.y), np.asarray(chunk.z)], axis=1
                    ).astype(np.float64, copy=False)
            return
        arr = self._array
        assert arr is not None
        for start in range(0, len(arr), chunk_size):
            block = arr[start : start + chunk_size]
            if block.dtype.names:  # structured PLY vertex records
                out = np.stack([block["x"], block["y"], block["z"]], axis=1).astype(np.float64)
            else:
                out = np.asarray(block[:, :3], dtype=np.float64)
            if self._offset is not None:
                out = out + self._offset
            yield out

    def bounds(self, chunk_size: int = DEFAULT_CHUNK) -> np.ndarray:
        """(2, 3) float64 box of the finite points (LAS: from the header)."""
        if self._reads_las():
            import laspy

            with laspy.open(self.path) as reader:
                h = reader.header
                return np.array([h.mins, h.maxs], dtype=np.float64)
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for c in self.chunks(chunk_size):
            c = c[np.all(np.isfinite(c), axis=1)]
            if len(c):
                lo = np.minimum(lo, c.min(axis=0))
                hi = np.maximum(hi, c.max(axis=0))
        if not np.all(np.isfinite(lo)):
            raise ScanSourceError(f"{self.path.name}: no finite points")
        return np.stack([lo, hi])


def open_scan(path: str | Path) -> ScanSource:
    """Open a scan for chunked reading, choosing the reader by the file's bytes.

    Raises
    ------
    ScanSourceError
        If the file is missing or its layout is not a point array.
    """
    from pipeline.io import PointCloudError, sniff_file

    p = Path(path)
    try:
        fmt = sniff_file(p)  # by bytes, as read_points does: a suffix can lie
    except PointCloudError as exc:
        raise ScanSourceError(str(exc)) from None
    if fmt in ("las", "laz"):
        import laspy

        try:
            with laspy.open(p) as reader:
                n = int(reader.header.point_count)
        except Exception as exc:  # laspy raises several types for bad files
            raise ScanSourceError(f"{p.name}: not a readable LAS/LAZ file ({exc})") from exc
        return ScanSource(path=p, format=fmt, n_points=n, streamed=True)
    if fmt == "npy":
        try:
            arr = np.load(p, mmap_mode="r")
        except ValueError as exc:
            raise ScanSourceError(f"{p.name}: not a plain .npy array ({exc})") from exc
        if arr.ndim != 2 or arr.shape[1] < 3:
            raise ScanSourceError(f"{p.name}: expected an (n, >=3) array, got {arr.shape}")
        return ScanSource(path=p, format="npy", n_points=len(arr), streamed=True, _array=arr)
    if fmt == "ply":
        arr = _memmap_binary_ply(p)
        if arr is not None:
            return ScanSource(path=p, format="ply", n_points=len(arr), streamed=True, _array=arr)
    return _fallback(p)


def _memmap_binary_ply(p: Path) -> np.ndarray | None:
    """Memory-map the vertex element of a binary PLY whose first element is
    ``vertex`` with scalar properties; None for ASCII or other layouts."""
    with open(p, "rb") as f:
        head = f.read(65536)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise ScanSourceError(f"{p.name}: not a PLY file (no 'ply' magic or no end_header)")
    nl = head.find(b"\n", end)
    header = head[:end].decode("ascii", errors="replace").splitlines()
    data_start = nl + 1
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for line in header:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property" and elements:
            if parts[1] == "list":
                elements[-1][2].append(("__list__", ""))
            else:
                elements[-1][2].append((parts[2], parts[1]))
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        return None
    if not elements or elements[0][0] != "vertex":
        return None
    name, count, props = elements[0]
    if any(n == "__list__" for n, _ in props) or not {"x", "y", "z"} <= {n for n, _ in props}:
        return None
    order = "<" if fmt == "binary_little_endian" else ">"
    try:
        dtype = np.dtype([(n, order + _PLY_TYPES[t]) for n, t in props])
    except KeyError as exc:
        raise ScanSourceError(f"{p.name}: unknown PLY property type {exc}") from exc
    if p.stat().st_size < data_start + count * dtype.itemsize:
        raise ScanSourceError(f"{p.name}: truncated ({count} vertices declared)")
    return np.memmap(p, dtype=dtype, mode="r", offset=data_start, shape=(count,))


def _fallback(p: Path) -> ScanSource:
    from pipeline.io import read_points

    cloud = read_points(p)
    return ScanSource(
        path=p,
        format=cloud.format,
        n_points=len(cloud.points),
        streamed=False,
        _array=cloud.points,
        _offset=np.asarray(cloud.offset, dtype=np.float64),
    )
