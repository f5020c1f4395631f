"""Tiled reconstruction on one machine: tile the scan, reconstruct each tile
(sequentially or in a process pool), merge into one mesh.

The Celery fan-out (``worker/tiled.py``) uses the same three steps:
:func:`pipeline.tiling.tile_scan`, :func:`reconstruct_tile` per tile and
:func:`merge_tile_results`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from pipeline.config import ReconstructConfig
from pipeline.queries import grid_margin
from pipeline.tiling.merge import MergedMesh, TileMesh, merge_tiles
from pipeline.tiling.plan import Tile, TilingPlan, tile_config
from pipeline.tiling.schedule import share_scan_schedule
from pipeline.tiling.tiler import TileManifest, tile_scan

ProgressCallback = Callable[[str, float], None]  # (stage, overall fraction 0..1)


class TileReconstructor(Protocol):
    """Reconstructs one tile; must be picklable for the process pool.

    Gets the tile's points (n, 3) float64 relative to ``plan.offset``; returns
    vertices (v, 3) float64 in the same frame and faces (f, 3) int64, plus a
    JSON-ready report.
    """

    def __call__(
        self, points: np.ndarray, tile: Tile, plan: TilingPlan
    ) -> tuple[np.ndarray, np.ndarray, dict]: ...


class TileError(RuntimeError):
    """A tile failed after its retries; the message names the tile and the reason."""

    def __init__(self, tile: str, reason: str) -> None:
        super().__init__(f"tile {tile} failed: {reason}")
        self.tile = tile
        self.reason = reason


@dataclass
class PipelineTile:
    """The default reconstructor: :func:`pipeline.reconstruct.reconstruct` on
    one tile at the plan's resolution, with the tile's grid box as the grid.

    The pipeline fits its unit cube to the cloud's bounding box; a tile needs
    its grid to be exactly the tile's lattice-aligned grid box instead, so that
    neighbouring tiles sample the same sites and their seams weld: the tile's
    cube goes in as ``reconstruct(..., unit=...)``. A tile with too few points
    or no surface yields an empty mesh (no surface there), not a failure.
    """

    config: ReconstructConfig | None = None
    #: The scan's radius-schedule percentiles (manifest), shared by all tiles.
    sigma_percentiles: list[float] | None = None

    def __call__(self, points: np.ndarray, tile: Tile, plan: TilingPlan):
        import pipeline.reconstruct as rec
        from pipeline.io import PointCloud, PointCloudError

        opts = tile_config(self.config).replace(resolution=plan.resolution)
        if self.sigma_percentiles is not None:
            opts = opts.replace(sigma_percentiles=tuple(self.sigma_percentiles))
        unit = tile_unit_cube(tile, plan)
        cloud = PointCloud(
            points=np.asarray(points, dtype=np.float64) - tile.grid[0],
            offset=np.asarray(plan.offset + tile.grid[0], dtype=np.float64),
            source=tile.name,
            format="npy",
            n_read=len(points),
            n_nonfinite=0,
            n_duplicates=0,
        )
        try:
            res = rec.reconstruct(cloud, opts, unit=unit)
        except (rec.ReconstructionError, PointCloudError) as exc:
            empty = {"empty": f"{type(exc).__name__}: {exc}"}
            return np.empty((0, 3)), np.empty((0, 3), np.int64), empty
        verts = np.asarray(res.vertices, dtype=np.float64) - plan.offset
        return verts, np.asarray(res.faces, dtype=np.int64), dict(res.report)


def tile_unit_cube(tile: Tile, plan: TilingPlan) -> Any:
    """The pipeline transform whose grid is exactly the tile's grid box, in the
    tile cloud's frame (points relative to the grid box minimum)."""
    from pipeline.normalise import UnitCube

    extent = (plan.resolution - 2) * plan.voxel  # = tile grid edge
    scale = (1.0 + 2.0 * grid_margin(plan.resolution)) / extent
    return UnitCube(centre=np.full(3, extent / 2.0), scale=float(scale))


@dataclass
class TileResult:
    """One reconstructed tile as stored on disk (``<tile>.mesh.npz``)."""

    name: str
    n_points: int
    seconds: float
    attempts: int
    path: Path
    report: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "n_points": self.n_points,
            "seconds": self.seconds,
            "attempts": self.attempts,
            "mesh": self.path.name,
            "report": self.report,
        }


@dataclass
class TiledResult:
    """Merged mesh in input coordinates and the job's report."""

    vertices: np.ndarray  # (v, 3) float64
    faces: np.ndarray  # (f, 3) int64
    report: dict


def reconstruct_tile(
    tiles_dir: str | Path,
    name: str,
    *,
    reconstructor: TileReconstructor | None = None,
    out_dir: str | Path | None = None,
    retries: int = 1,
) -> TileResult:
    """Reconstruct one tile of a manifest and store its mesh as an ``.npz``
    (vertices relative to the plan's offset, faces, report JSON).

    Idempotent: the output is written to a temporary name and renamed, so a
    task that runs twice (Celery acks_late) leaves one complete file.

    Raises
    ------
    TileError
        After ``1 + retries`` failed attempts, naming the tile and the last error.
    """
    manifest = TileManifest.load(tiles_dir)
    entry = manifest.entry(name)
    tile = manifest.plan.tile(entry.index)
    recon = reconstructor if reconstructor is not None else PipelineTile()
    if isinstance(recon, PipelineTile) and recon.sigma_percentiles is None:
        recon = dataclasses.replace(recon, sigma_percentiles=manifest.sigma_percentiles)
    out = Path(out_dir) if out_dir is not None else Path(tiles_dir)
    out.mkdir(parents=True, exist_ok=True)
    points = manifest.points(entry)
    last: BaseException | None = None
    for attempt in range(1, retries + 2):
        t0 = time.perf_counter()
        try:
            v, f, report = recon(points, tile, manifest.plan)
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:  # retried, then reported by name
            last = exc
            continue
        seconds = time.perf_counter() - t0
        path = out / f"{name}.mesh.npz"
        tmp = out / f".{name}.{os.getpid()}.tmp.npz"
        np.savez(
            tmp,
            vertices=np.asarray(v, np.float64),
            faces=np.asarray(f, np.int64),
            report=np.array(json.dumps(report, default=_json_default)),
        )
        os.replace(tmp, path)
        return TileResult(name, entry.n_points, seconds, attempt, path, report)
    raise TileError(name, f"{type(last).__name__}: {last}")


def load_tile_mesh(manifest: TileManifest, result_path: str | Path) -> TileMesh:
    """Read a ``.mesh.npz`` written by :func:`reconstruct_tile`."""
    p = Path(result_path)
    name = p.name.split(".mesh.npz")[0]
    with np.load(p) as z:
        v, f = z["vertices"], z["faces"]
    return TileMesh(tile=manifest.plan.tile(manifest.entry(name).index), vertices=v, faces=f)


def merge_tile_results(
    manifest: TileManifest, results: list[TileResult], *, tol: float | None = None
) -> MergedMesh:
    """Load the tile meshes and merge them (:func:`merge_tiles`)."""
    parts = [load_tile_mesh(manifest, r.path) for r in results]
    merged = merge_tiles(manifest.plan, parts, tol=tol)
    return merged


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _pool_init(threads: int) -> None:
    os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:  # the reconstructor may not need torch
        pass


def reconstruct_tiled(
    path: str | Path,
    *,
    voxel: float | None = None,
    config: ReconstructConfig | None = None,
    workers: int = 1,
    work_dir: str | Path | None = None,
    tile_meshes: str | Path | None = None,
    reconstructor: TileReconstructor | None = None,
    retries: int = 1,
    chunk_size: int = 1_000_000,
    progress: ProgressCallback | None = None,
) -> TiledResult:
    """Reconstruct a large scan tile by tile and merge the tiles.

    Parameters
    ----------
    path : path
        The scan (LAS/LAZ/NPY/binary PLY are streamed; see
        :mod:`pipeline.tiling.sources`).
    voxel : float, optional
        Target site spacing in input units (metres); None: from point spacing.
    config : ReconstructConfig, optional
        Every tile's configuration: ``resolution`` is one tile's grid and the
        largest patch radius (r0, s_max) sets the tiles' overlap.
    workers : int
        1: sequential in this process; N > 1: a pool of N processes (spawned,
        so no CUDA state is forked), each with ``cpu_count // N`` threads.
    work_dir : path, optional
        Where tiles and tile meshes go; default a temporary directory, removed
        afterwards.
    tile_meshes : path, optional
        Also write one PLY per tile (input coordinates, welded seams) plus
        ``tiles.json`` here, for outputs too big for one file.
    reconstructor : TileReconstructor, optional
        Default :class:`PipelineTile` with ``config``.
    retries : int
        Extra attempts per failed tile before the job fails.
    progress : callable(stage, fraction), optional
        Stages "tile", "reconstruct" (tiles done / total), "merge". It may raise
        to cancel: no further tiles start and the exception propagates.

    Returns
    -------
    TiledResult
        ``report`` keys: timings {tile, reconstruct, merge, total}, plan,
        tiles (per tile: name, n_points, seconds, attempts, report), merge
        (see :class:`MergedMesh`), counts {points_read, points_dropped_nonfinite,
        tile_points, tiles, vertices, faces}, workers.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    t0 = time.perf_counter()
    own_dir = work_dir is None
    wd = Path(tempfile.mkdtemp(prefix="geola-tiles-")) if own_dir else Path(work_dir)
    report_progress = progress or (lambda _s, _f: None)
    try:
        manifest = tile_scan(
            path,
            wd / "tiles",
            voxel=voxel,
            config=config,
            chunk_size=chunk_size,
            progress=lambda f: report_progress("tile", 0.1 * f),
        )
        recon = reconstructor if reconstructor is not None else PipelineTile(config)
        if isinstance(recon, PipelineTile):
            share_scan_schedule(manifest, config)
        t_tile = time.perf_counter()
        names = [e.name for e in manifest.tiles]
        results = _run_tiles(
            manifest,
            names,
            recon,
            wd / "meshes",
            workers,
            retries,
            lambda done: report_progress("reconstruct", 0.1 + 0.85 * done / max(len(names), 1)),
        )
        t_rec = time.perf_counter()
        report_progress("merge", 0.95)
        merged = merge_tile_results(manifest, results)
        if tile_meshes is not None:
            write_tile_meshes(manifest, merged, tile_meshes)
        t_end = time.perf_counter()
        report_progress("merge", 1.0)
        timings = {"tile": t_tile - t0, "reconstruct": t_rec - t_tile, "merge": t_end - t_rec}
        report = tiled_report(manifest, results, merged, timings=timings, workers=workers)
        return TiledResult(merged.vertices, merged.faces, report)
    finally:
        if own_dir:
            shutil.rmtree(wd, ignore_errors=True)


def tiled_report(
    manifest: TileManifest,
    results: list[TileResult],
    merged: MergedMesh,
    *,
    timings: dict[str, float],
    workers: int | str,
) -> dict[str, Any]:
    """The report of a tiled run, the one schema of the local run and the Celery
    fan-out: ``timings`` {tile, reconstruct, merge, total, tiler}, ``plan``,
    ``workers``, ``tiles`` (per tile: name, n_points, seconds, attempts,
    report), ``merge`` (:class:`MergedMesh` info) and ``counts``."""
    from pipeline.jsonutil import jsonable

    t = {k: float(v) for k, v in timings.items()}
    t.setdefault("total", sum(t.values()))
    return jsonable(
        {
            "timings": {**t, "tiler": manifest.timings},
            "plan": manifest.plan.to_json(),
            "workers": workers,
            "tiles": [r.to_json() for r in results],
            "merge": merged.info,
            "counts": {
                "points_read": manifest.n_read,
                "points_dropped_nonfinite": manifest.n_nonfinite,
                "tile_points": int(sum(e.n_points for e in manifest.tiles)),
                "tiles": len(results),
                "vertices": int(len(merged.vertices)),
                "faces": int(len(merged.faces)),
            },
        }
    )


def _run_tiles(
    manifest: TileManifest,
    names: list[str],
    recon: TileReconstructor,
    out_dir: Path,
    workers: int,
    retries: int,
    on_done: Callable[[int], None],
) -> list[TileResult]:
    results: dict[str, TileResult] = {}
    if workers == 1:
        for name in names:
            results[name] = reconstruct_tile(
                manifest.directory, name, reconstructor=recon, out_dir=out_dir, retries=retries
            )
            on_done(len(results))
        return [results[n] for n in names]
    threads = max(1, (os.cpu_count() or 1) // workers)
    with ProcessPoolExecutor(
        max_workers=workers,
        mp_context=get_context("spawn"),
        initializer=_pool_init,
        initargs=(threads,),
    ) as pool:
        pending: dict[Future, str] = {
            pool.submit(
                reconstruct_tile,
                manifest.directory,
                n,
                reconstructor=recon,
                out_dir=out_dir,
                retries=retries,
            ): n
            for n in names
        }
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    name = pending.pop(fut)
                    results[name] = fut.result()  # a TileError propagates
                on_done(len(results))
        except BaseException:
            for fut in pending:
                fut.cancel()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return [results[n] for n in names]


def write_tile_meshes(manifest: TileManifest, merged: MergedMesh, out_dir: str | Path) -> Path:
    """Write the merged mesh split by owning tile: one binary PLY per tile
    (float64 vertices in input coordinates; seam vertices identical in both
    neighbours) and ``tiles.json`` listing files, counts and the plan."""
    import trimesh

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if merged.face_tile is None:
        raise ValueError("merged mesh carries no face_tile ownership")
    owner = np.asarray(merged.face_tile)
    entries = []
    for t in np.unique(owner):
        f = merged.faces[owner == t]
        used, inv = np.unique(f.ravel(), return_inverse=True)
        name = manifest.plan.tile(manifest.plan.unravel(int(t))).name
        mesh = trimesh.Trimesh(merged.vertices[used], inv.reshape(-1, 3), process=False)
        file = f"{name}.ply"
        mesh.export(out / file)
        entries.append({"name": name, "file": file, "vertices": len(used), "faces": len(f)})
    index = {
        "plan": manifest.plan.to_json(),
        "tiles": entries,
        "note": "vertices in input coordinates (float64); tiles share seam vertices",
    }
    path = out / "tiles.json"
    path.write_text(json.dumps(index, indent=1))
    return path
