"""Tiles chosen by the data: an auto-grid run whose scan supports a finer voxel
than one grid can give (issue 13).

With ``resolution = "auto"`` the grid follows the scan's spacing and noise
(:mod:`pipeline.scale`), at most ``max_resolution``. A large or dense scan
supports far more: a KITTI sweep a 1,556 grid, Autzen 1,058, against the 256
cap, and the 256 grid's voxel then sets the trim distance and the mesh's
detail (precision@2 0.52 against ball pivoting's 0.77 on KITTI). Past the cap
the scan goes to the tiled path (:func:`pipeline.tiling.run.reconstruct_tiled`)
instead of coarsening the whole grid, with tiles of ``max_resolution`` on one
lattice of the data's voxel, but bounded:

- only when the voxel gets at least :data:`TILE_GAIN` times finer than the one
  grid's (a few per cent finer is not worth the seams and the overlaps: on
  the dev scans pdal_sample_c supports 302 and laspy_fullwave 262, and they
  stay on one grid);
- at most ``sampling.max_auto_tiles`` occupied tiles: a KITTI sweep's median
  spacing is set by the dense rings near the sensor (the far rings are ten
  times sparser), and its voxel would need hundreds of tiles;
- at most ``sampling.max_auto_cost`` times the lattice cells one grid's
  points occupy (:func:`occupied_voxels`: the work follows them).

The voxel is the finest, from the data's up in steps of :data:`VOXEL_STEP`,
within both caps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.config import ReconstructConfig
from pipeline.tiling.plan import overlap_voxels_for, plan_tiles, tile_config

__all__ = [
    "AutoTiling",
    "TILE_GAIN",
    "VOXEL_STEP",
    "auto_tile_config",
    "choose_tiling",
    "occupied_tiles",
    "occupied_voxels",
]

#: Tile only when the voxel becomes at least this much finer than one grid's.
TILE_GAIN = 1.5
#: The voxel grows by this factor per step until its plan fits the tile cap.
VOXEL_STEP = 1.05
#: plan_tiles' default empty margin around a tile's points box, in voxels.
MARGIN_VOXELS = 5


@dataclass(frozen=True)
class AutoTiling:
    """The tiled run an auto grid chose (lengths in the scan's units)."""

    voxel: float  #: the tiles' lattice step
    n_tiles: int  #: tiles that hold points
    shape: tuple[int, int, int]  #: the plan's tiles per axis
    data_voxel: float  #: the finest voxel the data supports
    grid_voxel: float  #: one max_resolution grid's voxel over the whole cloud
    resolution: int  #: one tile's grid
    reason: str
    cost: float = 1.0  #: occupied voxels over one grid's (max_auto_cost)
    config: ReconstructConfig | None = None  #: what the tiles run (auto_tile_config)

    def as_dict(self) -> dict[str, Any]:
        return {
            "voxel": self.voxel,
            "tiles": self.n_tiles,
            "shape": list(self.shape),
            "data_voxel": self.data_voxel,
            "grid_voxel": self.grid_voxel,
            "tile_resolution": self.resolution,
            "cost": self.cost,
        }


def occupied_voxels(points: np.ndarray, voxel: float) -> int:
    """Cells of a ``voxel`` lattice that hold a point: the surface's size in
    voxels, which the work of a run follows (sparse rings: the points', not the
    area's). Automatic tiles: measured run time 2.9x one grid at 1.96x these
    (Autzen, 3 tiles), 3.6x at 1.85x (KITTI, 6 tiles), 8.7x at 3.1x (Autzen, 6)."""
    cell = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
    dims = cell.max(axis=0) + 1
    return int(len(np.unique((cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2])))


def occupied_tiles(points: np.ndarray, voxel: float, config: ReconstructConfig) -> tuple[int, Any]:
    """Tiles of the plan at ``voxel`` over ``points`` (input units) that hold a
    point, and the plan (the same one :func:`pipeline.tiling.tile_scan` lays)."""
    bounds = np.stack([points.min(axis=0), points.max(axis=0)])
    plan = plan_tiles(bounds, voxel=voxel, config=config)
    if plan.n_tiles == 1:
        return 1, plan
    _, tid = plan.assign(points - plan.offset)
    return int(len(np.unique(tid))), plan


def auto_tile_config(config: ReconstructConfig) -> ReconstructConfig:
    """The tiles' configuration: one ``max_resolution`` grid each, and the
    data-scaled radius capped as on one grid (``scale_cap`` r0, not the
    explicit tiles' s_max), with the overlap widened to match: a sparse part
    (a sweep's far rings) keeps the patches one grid would give it (KITTI:
    with the s_max cap 5.6 % of the points ended more than 2 spacings from the
    mesh, nearly all of them where the local spacing is over 4 times the median)."""
    s = config.sampling
    cap = s.scale_cap if s.tile_scale_cap is None else s.tile_scale_cap
    return config.replace(resolution=s.max_resolution, tile_scale_cap=cap)


def choose_tiling(
    points: np.ndarray, *, data_voxel: float, grid_voxel: float, config: ReconstructConfig
) -> AutoTiling | None:
    """The tiled run for a cloud (``points`` in input units) whose data supports
    ``data_voxel`` where one ``max_resolution`` grid gives ``grid_voxel``, or
    None when one grid is the choice (auto tiling off, too small a gain, or no
    voxel worth tiling fits ``max_auto_tiles``)."""
    cap = config.sampling.max_auto_tiles
    if cap < 1 or not (data_voxel > 0) or data_voxel * TILE_GAIN > grid_voxel:
        return None
    pts = np.asarray(points, dtype=np.float64)
    tcfg = tile_config(auto_tile_config(config))
    resolution = tcfg.resolution
    overlap = overlap_voxels_for(tcfg)
    if resolution - 2 - 2 * (overlap + MARGIN_VOXELS) <= 2 * overlap:
        return None  # a tile of this grid is all overlap (plan_tiles refuses it)
    max_cost = config.sampling.max_auto_cost
    one_grid = occupied_voxels(pts, grid_voxel)
    voxel = data_voxel
    while voxel * TILE_GAIN <= grid_voxel:
        n, plan = occupied_tiles(pts, voxel, tcfg)
        cost = occupied_voxels(pts, voxel) / one_grid if n <= cap else math.inf
        if n <= cap and cost <= max_cost:
            capped = voxel > data_voxel
            reason = (
                f"tiled: the data supports voxel {data_voxel:.4g}, max_resolution "
                f"{resolution} gives {grid_voxel:.4g} over the cloud; "
                + (
                    f"voxel {voxel:.4g}, the finest within max_auto_tiles {cap} and "
                    f"max_auto_cost {max_cost:g}: "
                    if capped
                    else f"voxel {voxel:.4g}: "
                )
                + f"{n} tiles of {resolution}, {cost:.2f}x one grid's occupied voxels"
            )
            return AutoTiling(
                voxel=float(voxel),
                n_tiles=n,
                shape=tuple(int(s) for s in plan.shape),
                data_voxel=float(data_voxel),
                grid_voxel=float(grid_voxel),
                resolution=int(resolution),
                reason=reason,
                cost=float(cost),
                config=auto_tile_config(config),
            )
        voxel *= VOXEL_STEP
    return None
