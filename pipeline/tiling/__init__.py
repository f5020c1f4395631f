"""Tiled reconstruction of large scans: plan, stream into tiles, reconstruct, merge."""

from pipeline.tiling.plan import Tile, TilingPlan, overlap_voxels_for, plan_tiles
from pipeline.tiling.sources import ScanSource, ScanSourceError, open_scan
from pipeline.tiling.tiler import TileEntry, TileManifest, estimate_voxel, tile_scan

__all__ = [
    "ScanSource",
    "ScanSourceError",
    "Tile",
    "TileEntry",
    "TileManifest",
    "TilingPlan",
    "estimate_voxel",
    "open_scan",
    "overlap_voxels_for",
    "plan_tiles",
    "tile_scan",
]
