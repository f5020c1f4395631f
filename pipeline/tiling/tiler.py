"""Streaming tiler: bin a scan's points into overlapping tiles on disk.

Reads the scan chunk by chunk (:mod:`pipeline.tiling.sources`), sends each
point to every tile whose grid box holds it (:meth:`TilingPlan.assign`), and
appends it to that tile's file through a bounded buffer. Peak memory is one
chunk plus the buffer, whatever the scan's size. The output directory holds
one ``<tile>.npy`` ((n, 3) float64, relative to the plan's offset) per
non-empty tile and ``manifest.json``, which carries the plan (with the float64
offset that maps tiles back to input coordinates) and per-tile counts.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pipeline.config import ReconstructConfig
from pipeline.tiling.plan import TilingPlan, plan_tiles
from pipeline.tiling.sources import DEFAULT_CHUNK, ScanSource, open_scan

MANIFEST = "manifest.json"
# Voxel = this many median nearest-neighbour spacings: a patch disk of radius
# r0 (~4.4 voxels at 256) then holds about pi (4.4 * 1.5)^2 ~ 130 points, the
# network's K = 128.
SPACING_TO_VOXEL = 1.5


@dataclass
class TileEntry:
    """One non-empty tile in a manifest."""

    name: str
    index: tuple[int, int, int]
    n_points: int
    file: str

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "index": list(self.index),
            "n_points": self.n_points,
            "file": self.file,
        }


@dataclass
class TileManifest:
    """What the tiler wrote: the plan, per-tile files and counts."""

    directory: Path
    plan: TilingPlan
    source: str
    format: str
    n_read: int
    n_nonfinite: int
    tiles: list[TileEntry]
    timings: dict[str, float] = field(default_factory=dict)
    streamed: bool = True
    #: The scan-wide radius schedule every tile uses (pipeline.tiling.schedule).
    sigma_percentiles: list[float] | None = None

    def points(self, entry: TileEntry | str, *, mmap: bool = False) -> np.ndarray:
        """(n, 3) float64 points of one tile, relative to ``plan.offset``."""
        e = self.entry(entry) if isinstance(entry, str) else entry
        return np.load(self.directory / e.file, mmap_mode="r" if mmap else None)

    def entry(self, name: str) -> TileEntry:
        for e in self.tiles:
            if e.name == name:
                return e
        raise KeyError(f"no tile named {name!r} in {self.directory / MANIFEST}")

    def to_json(self) -> dict:
        return {
            "version": 1,
            "source": self.source,
            "format": self.format,
            "streamed": self.streamed,
            "n_read": self.n_read,
            "n_nonfinite": self.n_nonfinite,
            "plan": self.plan.to_json(),
            "timings": self.timings,
            "tiles": [e.to_json() for e in self.tiles],
            "sigma_percentiles": self.sigma_percentiles,
        }

    def save(self) -> Path:
        path = self.directory / MANIFEST
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=1))
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, directory: str | Path) -> TileManifest:
        d = Path(directory)
        data = json.loads((d / MANIFEST).read_text())
        return cls(
            directory=d,
            plan=TilingPlan.from_json(data["plan"]),
            source=data["source"],
            format=data["format"],
            n_read=int(data["n_read"]),
            n_nonfinite=int(data["n_nonfinite"]),
            tiles=[
                TileEntry(e["name"], tuple(e["index"]), int(e["n_points"]), e["file"])
                for e in data["tiles"]
            ],
            timings=dict(data.get("timings", {})),
            streamed=bool(data.get("streamed", True)),
            sigma_percentiles=data.get("sigma_percentiles"),
        )


def estimate_voxel(source: ScanSource, *, sample: int = 200_000) -> float:
    """Voxel size from point spacing: ``SPACING_TO_VOXEL`` x the median
    nearest-neighbour distance in the first chunk of up to ``sample`` points.

    The first chunk of a LiDAR file is a contiguous strip of the scan, so its
    spacing is the scan's; a shuffled file would overestimate it.
    """
    chunk = next(iter(source.chunks(sample)), None)
    if chunk is None:
        raise ValueError(f"{source.path.name}: no points to estimate a voxel size from")
    chunk = chunk[np.all(np.isfinite(chunk), axis=1)]
    chunk = np.unique(chunk, axis=0)
    if len(chunk) < 2:
        raise ValueError(f"{source.path.name}: fewer than two distinct points")
    d, _ = cKDTree(chunk - chunk[0]).query(chunk - chunk[0], k=2)
    spacing = float(np.median(d[:, 1]))
    return SPACING_TO_VOXEL * spacing


class _TileWriter:
    """Appends rows to per-tile raw files through one bounded buffer, opening a
    file only while flushing (a scan may have thousands of tiles)."""

    def __init__(self, directory: Path, max_bytes: int) -> None:
        self.directory = directory
        self.max_bytes = max_bytes
        self.buffers: dict[int, list[np.ndarray]] = {}
        self.buffered = 0
        self.counts: dict[int, int] = {}

    def raw(self, tile: int) -> Path:
        return self.directory / f".tile_{tile}.raw"

    def add(self, tile_ids: np.ndarray, rows: np.ndarray) -> None:
        order = np.argsort(tile_ids, kind="stable")
        tid = tile_ids[order]
        rows = rows[order]
        cuts = np.flatnonzero(np.diff(tid)) + 1
        starts = np.concatenate([[0], cuts])
        ends = np.concatenate([cuts, [len(tid)]])
        for s, e in zip(starts.tolist(), ends.tolist(), strict=True):  # one per tile
            t = int(tid[s])
            self.buffers.setdefault(t, []).append(rows[s:e])
            self.counts[t] = self.counts.get(t, 0) + (e - s)
            self.buffered += rows[s:e].nbytes
        if self.buffered > self.max_bytes:
            self.flush()

    def flush(self) -> None:
        for t, parts in self.buffers.items():
            with open(self.raw(t), "ab") as f:
                for a in parts:
                    f.write(np.ascontiguousarray(a, dtype="<f8").tobytes())
        self.buffers.clear()
        self.buffered = 0


def tile_scan(
    source: str | Path | ScanSource,
    out_dir: str | Path,
    *,
    voxel: float | None = None,
    config: ReconstructConfig | None = None,
    overlap_voxels: int | None = None,
    chunk_size: int = DEFAULT_CHUNK,
    buffer_bytes: int = 128 * 2**20,
    min_points: int = 1,
    progress: Callable[[float], None] | None = None,
) -> TileManifest:
    """Cut a scan into overlapping tiles written to ``out_dir``.

    Parameters
    ----------
    source : path or ScanSource
        The scan (LAS/LAZ/NPY/binary PLY stream; other formats are loaded whole).
    out_dir : path
        Created if absent; must not already hold a manifest.
    voxel : float, optional
        Target site spacing in input units; None estimates it from point
        spacing (:func:`estimate_voxel`).
    config : ReconstructConfig, optional
        The tiles' configuration: ``resolution`` is one tile's grid, the
        largest patch radius sets the overlap (default: the defaults).
    overlap_voxels
        See :func:`pipeline.tiling.plan.plan_tiles`.
    chunk_size : int
        Points read per chunk.
    buffer_bytes : int
        Bound on buffered tile rows before they are appended to disk.
    min_points : int
        Tiles with fewer points are left out of the manifest (and deleted).
    progress : callable, optional
        Called with the fraction of points read; may raise to abort.

    Returns
    -------
    TileManifest
        Also saved as ``out_dir/manifest.json``.
    """
    t0 = time.perf_counter()
    src = source if isinstance(source, ScanSource) else open_scan(source)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if (out / MANIFEST).exists():
        raise FileExistsError(f"{out / MANIFEST} exists: tile into an empty directory")
    if voxel is None:
        voxel = estimate_voxel(src)
    bounds = src.bounds(chunk_size)
    plan = plan_tiles(bounds, voxel=voxel, config=config, overlap_voxels=overlap_voxels)
    t_plan = time.perf_counter()
    writer = _TileWriter(out, buffer_bytes)
    n_read = 0
    n_nonfinite = 0
    try:
        for chunk in src.chunks(chunk_size):
            n_read += len(chunk)
            finite = np.all(np.isfinite(chunk), axis=1)
            n_nonfinite += int((~finite).sum())
            rel = chunk[finite] - plan.offset
            pid, tid = plan.assign(rel)
            writer.add(tid, rel[pid])
            if progress is not None:
                progress(min(1.0, n_read / max(src.n_points, 1)))
        writer.flush()
    except BaseException:
        for t in writer.counts:
            writer.raw(t).unlink(missing_ok=True)
        raise
    t_bin = time.perf_counter()
    entries = []
    for t in sorted(writer.counts):
        n = writer.counts[t]
        raw = writer.raw(t)
        tile = plan.tile(plan.unravel(t))
        if n < min_points:
            raw.unlink(missing_ok=True)
            continue
        name = f"{tile.name}.npy"
        _raw_to_npy(raw, out / name, n)
        entries.append(TileEntry(tile.name, tile.index, n, name))
    manifest = TileManifest(
        directory=out,
        plan=plan,
        source=src.path.name,
        format=src.format,
        n_read=n_read,
        n_nonfinite=n_nonfinite,
        tiles=entries,
        streamed=src.streamed,
        timings={
            "plan": t_plan - t0,
            "bin": t_bin - t_plan,
            "write": time.perf_counter() - t_bin,
            "total": time.perf_counter() - t0,
        },
    )
    manifest.save()
    return manifest


def _raw_to_npy(raw: Path, target: Path, n: int) -> None:
    """Prefix a raw little-endian float64 (n, 3) file with an .npy header,
    streaming the bytes (no tile is ever loaded)."""
    with open(target, "wb") as f:
        np.lib.format.write_array_header_1_0(
            f, {"descr": "<f8", "fortran_order": False, "shape": (n, 3)}
        )
        with open(raw, "rb") as r:
            shutil.copyfileobj(r, f, length=16 * 2**20)
    raw.unlink()
    if target.stat().st_size < n * 24:
        raise OSError(f"{target}: short write ({n} points expected)")
