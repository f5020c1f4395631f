"""Tile layout of a large scan: voxel size -> tile cores, overlaps and grid boxes.

One tile is one reconstruction grid at the target voxel size, with the
pipeline's convention (:mod:`pipeline.queries`): ``resolution`` R gives R - 1
sites per axis, i.e. R - 2 voxels, over the unit cube plus a margin of
0.02 * 256 / R on each side. The grids of all tiles lie on one global lattice (origin
``origin``, step ``voxel``), so two tiles sample the same sites where they
overlap and their meshes agree there; the merge then only has to weld.

Layout along each axis (``c`` core, ``o`` overlap, ``m`` margin, in voxels h)::

    grid of tile i:    [origin + (i c - o - m) h, origin + ((i + 1) c + o + m) h]
    points of tile i:  [origin + (i c - o) h,     origin + ((i + 1) c + o) h)
    core of tile i:    [origin + i c h,           origin + (i + 1) c h)
    resolution - 2 = c + 2 (o + m)

A point belongs to every tile whose points box holds it (half-open, like the
cores), so each site near a core face sees all of its patch neighbours. The
margin keeps the tile's surface off the grid's faces, as the pipeline's own
margin around the unit cube does: the extractor's double cover must close
inside the grid (a surface running out through a grid face breaks the cut).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field

import numpy as np

from pipeline.config import ReconstructConfig
from pipeline.queries import Grid


@dataclass(frozen=True)
class Tile:
    """One tile: integer index, its core, points and grid boxes (input
    coordinates relative to the plan's ``offset``)."""

    index: tuple[int, int, int]
    core: np.ndarray = field(repr=False)  # (2, 3) float64
    points: np.ndarray = field(repr=False)  # (2, 3) float64, core + overlap
    grid: np.ndarray = field(repr=False)  # (2, 3) float64, points + margin

    @property
    def name(self) -> str:
        """File-name-safe id, e.g. ``t003_001_000``."""
        i, j, k = self.index
        return f"t{i:03d}_{j:03d}_{k:03d}"


@dataclass(frozen=True)
class TilingPlan:
    """The tile layout of one scan.

    Coordinates are relative to ``offset`` (float64, input = relative + offset),
    so tile boxes stay small numbers whatever the scan's georeference.

    Attributes
    ----------
    voxel : float
        Site spacing in input units (metres for LiDAR).
    resolution : int
        The pipeline's ``resolution`` (R - 1 sites, R - 2 voxels per axis).
    overlap_voxels : int
        Points overlap on each side of a core, in voxels.
    margin_voxels : int
        Empty grid margin beyond the points box, in voxels.
    offset : (3,) float64
        Origin of the global lattice in input coordinates.
    shape : (3,) int
        Number of tiles along x, y, z.
    """

    voxel: float
    resolution: int
    overlap_voxels: int
    offset: np.ndarray
    shape: tuple[int, int, int]
    margin_voxels: int = 5

    @property
    def core_voxels(self) -> int:
        """Core edge length in voxels (``resolution - 2 - 2 (overlap + margin)``)."""
        return self.resolution - 2 - 2 * (self.overlap_voxels + self.margin_voxels)

    @property
    def core_size(self) -> float:
        """Core edge length in input units."""
        return self.core_voxels * self.voxel

    @property
    def overlap(self) -> float:
        """Overlap in input units."""
        return self.overlap_voxels * self.voxel

    @property
    def n_tiles(self) -> int:
        return int(np.prod(self.shape))

    def tile(self, index: tuple[int, int, int]) -> Tile:
        """The tile at integer ``index`` (i, j, k)."""
        idx = np.asarray(index, dtype=np.int64)
        if idx.shape != (3,) or np.any(idx < 0) or np.any(idx >= np.asarray(self.shape)):
            raise ValueError(f"tile index {index} outside the plan's shape {self.shape}")
        c = self.core_size
        # (i + 1) c, not i c + c: the neighbour's lower face is the same float
        core = np.stack([idx * c, (idx + 1) * c]).astype(np.float64)
        sign = np.array([[-1.0], [1.0]])
        points = core + sign * self.overlap
        grid = core + sign * (self.overlap_voxels + self.margin_voxels) * self.voxel
        return Tile(index=tuple(int(v) for v in idx), core=core, points=points, grid=grid)

    def tiles(self) -> Iterator[Tile]:
        """All tiles in C order (x slowest)."""
        for flat in range(self.n_tiles):
            yield self.tile(self.unravel(flat))

    def unravel(self, flat: int) -> tuple[int, int, int]:
        i, j, k = np.unravel_index(int(flat), self.shape)
        return int(i), int(j), int(k)

    def flat_index(self, index: tuple[int, int, int]) -> int:
        return int(np.ravel_multi_index(index, self.shape))

    def assign(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every (point, tile) membership: a point goes to each tile whose points
        box holds it (half-open ``[lo, hi)``).

        Parameters
        ----------
        points : (n, 3) float
            Coordinates relative to ``offset``.

        Returns
        -------
        point_ids : (m,) int64
            Row of ``points`` for each membership (n <= m <= 8 n).
        tile_ids : (m,) int64
            Flat tile index (C order over ``shape``) of each membership.
        """
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must be (n, 3), got {pts.shape}")
        return _assign(pts, self.core_size, self.overlap, np.asarray(self.shape, np.int64))

    def to_json(self) -> dict:
        """JSON-ready description (the offset as a list of float64 values)."""
        d = asdict(self)
        d["offset"] = [float(v) for v in self.offset]
        d["shape"] = [int(v) for v in self.shape]
        d["core_voxels"] = self.core_voxels
        return d

    @classmethod
    def from_json(cls, d: dict) -> TilingPlan:
        return cls(
            voxel=float(d["voxel"]),
            resolution=int(d["resolution"]),
            overlap_voxels=int(d["overlap_voxels"]),
            margin_voxels=int(d.get("margin_voxels", 5)),
            offset=np.asarray(d["offset"], dtype=np.float64),
            shape=tuple(int(v) for v in d["shape"]),
        )


def _assign(
    pts: np.ndarray, core: float, overlap: float, shape: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    # Along one axis, u lies in the grid of tile i iff i c - o <= u < (i+1) c + o,
    # i.e. floor((u - o) / c) <= i <= floor((u + o) / c) (up to the half-open
    # upper end); with 2 o < c that is one or two tiles per axis, so the
    # memberships are the valid corners of a 2x2x2 block of candidates.
    lo = np.floor((pts - overlap) / core).astype(np.int64)
    lo = np.maximum(lo, 0)
    point_ids = []
    tile_ids = []
    n = len(pts)
    rows = np.arange(n, dtype=np.int64)
    for corner in np.ndindex(2, 2, 2):
        cand = lo + np.asarray(corner, dtype=np.int64)
        glo = cand * core - overlap
        ghi = (cand + 1) * core + overlap
        ok = np.all((pts >= glo) & (pts < ghi) & (cand < shape), axis=1)
        if not ok.any():
            continue
        c = cand[ok]
        point_ids.append(rows[ok])
        tile_ids.append((c[:, 0] * shape[1] + c[:, 1]) * shape[2] + c[:, 2])
    if not point_ids:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    return np.concatenate(point_ids), np.concatenate(tile_ids)


def tile_config(config: ReconstructConfig | None = None) -> ReconstructConfig:
    """The configuration every tile of a scan runs with, the plan's overlap
    included: a tile's grid is its lattice box, so no coarser retry (it would
    break the seams), and the data-scaled radius at most r0 s_max, so the
    overlap stays what the paper's radii need (a 3 r0 cap would double it), or
    at most ``tile_scale_cap`` r0 where that is set (the automatic tiles of an
    auto grid: :mod:`pipeline.tiling.auto`)."""
    cfg = config if config is not None else ReconstructConfig()
    s = cfg.sampling
    cap = cfg.radius.max_factor if s.tile_scale_cap is None else s.tile_scale_cap
    return cfg.replace(retry_coarser=False, scale_cap=min(s.scale_cap, cap))


def overlap_voxels_for(config: ReconstructConfig, *, extra_voxels: int = 2) -> int:
    """Points overlap (voxels per side) so that every site of a core sees all
    of its patch neighbours: twice the largest patch radius of ``config``
    (:attr:`ReconstructConfig.max_patch_radius`, so a changed r0 or s_max moves
    the overlap with it), converted from unit-cube units to voxels, plus
    ``extra_voxels`` for the extractor's smoothing near the seam.
    """
    cfg = tile_config(config)
    radius = cfg.max_patch_radius
    return int(math.ceil(2.0 * radius / grid_voxel_normalised(cfg.resolution))) + int(extra_voxels)


def grid_voxel_normalised(resolution: int) -> float:
    """Site spacing of the pipeline's grid in unit-cube units."""
    return Grid.for_resolution(resolution).h


def plan_tiles(
    bounds: np.ndarray,
    *,
    voxel: float,
    config: ReconstructConfig | None = None,
    overlap_voxels: int | None = None,
    margin_voxels: int = 5,
) -> TilingPlan:
    """Lay tiles over a scan's bounding box.

    Parameters
    ----------
    bounds : (2, 3) float
        Scan bounding box in input coordinates.
    voxel : float
        Target site spacing in input units (e.g. 0.01 for 1 cm).
    config : ReconstructConfig, optional
        The tiles' configuration (default: the defaults): its ``resolution`` is
        one tile's grid (R - 1 sites per axis) and its largest patch radius sets
        the overlap.
    overlap_voxels : int, optional
        Points overlap per side; default from :func:`overlap_voxels_for`.
    margin_voxels : int
        Empty grid margin beyond the points box (the pipeline's own margin
        around the unit cube is about 5 voxels at every resolution).

    Returns
    -------
    TilingPlan
        The lattice origin (``offset``) is the box minimum snapped down to a
        multiple of ``voxel``, so plans of scans in the same frame share sites.
    """
    b = np.asarray(bounds, dtype=np.float64)
    if b.shape != (2, 3) or not np.all(np.isfinite(b)) or np.any(b[1] < b[0]):
        raise ValueError(f"bounds must be a finite (2, 3) [min, max] box, got {b!r}")
    if not (voxel > 0 and math.isfinite(voxel)):
        raise ValueError(f"voxel must be a positive number, got {voxel!r}")
    cfg = tile_config(config)
    resolution = cfg.resolution
    ov = overlap_voxels_for(cfg) if overlap_voxels is None else int(overlap_voxels)
    core_vox = resolution - 2 - 2 * (ov + int(margin_voxels))
    if ov < 0 or margin_voxels < 0 or core_vox <= 2 * ov:
        raise ValueError(
            f"overlap of {ov} + margin of {margin_voxels} voxels leaves a core of "
            f"{core_vox} voxels at resolution "
            f"{resolution}; the core must exceed twice the overlap (raise resolution)"
        )
    offset = np.floor(b[0] / voxel) * voxel
    core = core_vox * voxel
    extent = b[1] - offset
    # strictly more than the extent so the box maximum falls inside a half-open core
    shape = tuple(int(max(1, math.floor(e / core) + 1)) for e in extent)
    return TilingPlan(
        voxel=float(voxel),
        resolution=int(resolution),
        overlap_voxels=ov,
        offset=offset,
        shape=shape,
        margin_voxels=int(margin_voxels),
    )
