"""``fine_support``: the adaptive field stops at the fine sites the baseline's does."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pipeline.config import ReconstructConfig
from pipeline.io import PointCloud
from pipeline.planning import _point_scale, plan_queries
from pipeline.queries import Grid, near_surface_neighbours
from pipeline.reconstruct import FAR, _stop_unsupported, reconstruct


def _cloud(rng: np.random.Generator) -> np.ndarray:
    """A dense sheet, a thin strip of sparse points beside it and a loose haze."""
    sheet = np.c_[rng.uniform(-0.35, 0.35, (6000, 2)), np.zeros(6000)]
    strip = np.c_[rng.uniform(0.37, 0.45, 80), rng.uniform(-0.35, 0.35, 80), np.zeros(80)]
    haze = rng.uniform(-0.45, 0.45, (150, 3)) * [1, 1, 0.3] + [0, 0, 0.1]
    return np.r_[sheet, strip, haze]


def test_the_adaptive_field_is_finite_only_where_the_baseline_selects():
    """After the step, the near-zero sites left finite are exactly the baseline's
    selected fine sites among them (the same rule, the same data scale)."""
    pts = _cloud(np.random.default_rng(0))
    cfg = ReconstructConfig.from_flat(resolution=48)
    tree, grid = cKDTree(pts), Grid.for_resolution(48)
    plan = plan_queries(pts, tree, grid, cfg)
    udf = np.zeros((grid.n,) * 3, dtype=np.float32)  # every site "near zero"
    dropped = _stop_unsupported(udf, plan, grid)
    baseline = np.concatenate(
        [
            s
            for s, _, _ in near_surface_neighbours(
                pts, tree, grid, step=1, radius=cfg.r0,
                min_neighbours=cfg.sampling.min_neighbours,
                point_scale=_point_scale(pts, tree, cfg),
            )
        ]
    )  # fmt: skip
    np.testing.assert_array_equal(np.flatnonzero(udf.reshape(-1) < FAR), baseline)
    assert dropped == udf.size - len(baseline) > 0


def test_only_clouds_with_strays_stop_by_default():
    """The default ('strays') asks the rule only where the outlier step dropped
    points; 'always' asks it on any cloud, 'off' never; the report counts the sites."""
    rng = np.random.default_rng(1)
    u = rng.uniform(0, 2 * np.pi, 8000)
    z = rng.uniform(-0.3, 0.3, 8000)
    clean = np.c_[0.3 * np.cos(u), 0.3 * np.sin(u), z]  # an open cylinder
    strays = np.r_[clean, rng.uniform(-0.5, 0.5, (300, 3))]

    def stage(points, **opts):
        res = reconstruct(
            PointCloud.from_array(points), ReconstructConfig.from_flat(resolution=48, **opts)
        )
        return res.report["counts"]["points_dropped_outliers"], res.report["stages"].get("unsupported_sites")  # fmt: skip

    dropped, n = stage(strays)
    assert dropped > 0 and n is not None and n > 0
    assert stage(clean) == (0, None)
    assert stage(clean, fine_support="always")[1] is not None
    assert stage(strays, fine_support="off")[1] is None
    assert stage(strays, mode="baseline")[1] is None
