"""The scan-wide radius schedule: estimated once from sample tiles, kept in the manifest."""

from __future__ import annotations

import numpy as np

from pipeline.config import ReconstructConfig
from pipeline.planning import coarse_sigma
from pipeline.scale import estimate_scale
from pipeline.tiling.run import tile_unit_cube
from pipeline.tiling.schedule import scan_sigma_percentiles
from pipeline.tiling.tiler import TileManifest, tile_scan
from tests.pipeline.tiling.surfaces import cylinder


def test_scan_percentiles_pool_the_sample_tiles(tmp_path):
    pts, _ = cylinder(60_000, seed=3)
    np.save(tmp_path / "tube.npy", pts)
    manifest = tile_scan(
        tmp_path / "tube.npy",
        tmp_path / "tiles",
        voxel=0.02,
        config=ReconstructConfig.from_flat(resolution=96),
    )
    assert len(manifest.tiles) > 2
    opts = ReconstructConfig()
    p = scan_sigma_percentiles(manifest, opts, sample_tiles=len(manifest.tiles))
    assert p is not None and len(p) == 4 and p == sorted(p) and p[3] > 0
    # the same numbers as pooling every tile's coarse sigma by hand
    sig = []
    for e in manifest.tiles:
        tile = manifest.plan.tile(e.index)
        unit = tile_unit_cube(tile, manifest.plan)
        local = unit.forward(manifest.points(e) - tile.grid[0])
        noise = estimate_scale(local).noise  # each tile's own noise, as its run measures it
        sig.append(coarse_sigma(local, ReconstructConfig.from_flat(resolution=96), noise))
    np.testing.assert_allclose(p, np.percentile(np.concatenate(sig), [10, 40, 60, 90]))
    manifest.sigma_percentiles = p
    manifest.save()
    assert TileManifest.load(tmp_path / "tiles").sigma_percentiles == p
    assert scan_sigma_percentiles(manifest, ReconstructConfig.from_flat(mode="baseline")) is None
