"""One radius schedule for every tile of a scan.

The radius schedule s(sigma) is set by percentiles of sigma over the cloud's
queries. Fitted per tile, the percentiles differ from tile to tile, so a site
in the overlap of two tiles gets two radii, two patches and two UDF values, and
the tiles' surfaces drift apart at the seam. The scan's percentiles are instead
estimated once, from the coarse queries of a few tiles spread over the range of
tile populations, stored in the manifest and used by every tile.
"""

from __future__ import annotations

import numpy as np

from pipeline.config import Mode, ReconstructConfig
from pipeline.tiling.tiler import TileManifest

#: Tiles whose sigma is pooled (the cost is their patch-selection stage, once).
SAMPLE_TILES = 4


def scan_sigma_percentiles(
    manifest: TileManifest,
    config: ReconstructConfig | None = None,
    *,
    sample_tiles: int = SAMPLE_TILES,
) -> list[float] | None:
    """The p10/p40/p60/p90 of sigma over sample tiles of a scan (None: no tile has
    a query with enough points, or the mode is not adaptive).

    Parameters
    ----------
    manifest : TileManifest
    config : ReconstructConfig, optional
        The tiles' configuration (``resolution`` is the plan's).
    sample_tiles : int
        Tiles pooled: evenly spaced ranks of the tiles sorted by point count, so
        both the dense middle of a scan and its sparse edges count.
    """
    from pipeline.planning import coarse_sigma
    from pipeline.scale import estimate_scale
    from pipeline.tiling.run import tile_unit_cube

    opts = (config or ReconstructConfig()).replace(resolution=manifest.plan.resolution)
    if opts.mode is not Mode.ADAPTIVE or not manifest.tiles:
        return None
    ranked = sorted(manifest.tiles, key=lambda e: -e.n_points)
    picks = np.unique(np.linspace(0, len(ranked) - 1, min(sample_tiles, len(ranked))).round())
    sigmas = []
    for i in picks.astype(int):
        entry = ranked[i]
        tile = manifest.plan.tile(entry.index)
        unit = tile_unit_cube(tile, manifest.plan)
        local = unit.forward(manifest.points(entry) - tile.grid[0])
        # the tile's own noise, as its reconstruction measures it (pipeline.scale)
        sigmas.append(coarse_sigma(local, opts, estimate_scale(local).noise))
    sigma = np.concatenate(sigmas)
    if len(sigma) == 0:
        return None
    return [float(v) for v in np.percentile(sigma, [10, 40, 60, 90])]


def share_scan_schedule(manifest: TileManifest, config: ReconstructConfig | None = None) -> float:
    """Estimate the scan's schedule and store it in the manifest (saved), as every
    path does right after tiling (local run, Celery fan-out, benchmark); returns
    the seconds it took (also ``manifest.timings["schedule"]``)."""
    import time

    t0 = time.perf_counter()
    manifest.sigma_percentiles = scan_sigma_percentiles(manifest, config)
    manifest.timings["schedule"] = time.perf_counter() - t0
    manifest.save()
    return manifest.timings["schedule"]
