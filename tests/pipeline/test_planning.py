"""The query plan's radius: never below the radius that averages the data's noise."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.config import ReconstructConfig
from pipeline.planning import plan_queries
from pipeline.queries import Grid


def _noisy_sheet(n: int = 6000, noise: float = 0.004) -> np.ndarray:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.4, 0.4, (n, 2))
    z = 0.15 * np.sin(6 * xy[:, 0]) + rng.normal(0, noise, n)  # curved: sigma varies
    return np.c_[xy, z]


@pytest.mark.parametrize("mode", ["adaptive", "baseline"])
def test_radius_never_below_the_noise_floor(mode):
    pts = _noisy_sheet()
    # the paper's sigma: the noise passed here is a made-up one, larger than the sheet's
    cfg = ReconstructConfig.from_flat(
        mode=mode, resolution=96, outliers="off", noise_ratio=0.1, sigma_rule="paper"
    )
    grid, tree = Grid.for_resolution(cfg.resolution), cKDTree(pts)
    noise = 1.2 * cfg.r0 * cfg.radius.noise_ratio  # a floor of 1.2 r0: inside s(sigma)'s range
    off = plan_queries(pts, tree, grid, cfg.replace(noise_ratio=0.0), noise=noise)
    on = plan_queries(pts, tree, grid, cfg, noise=noise)
    floor = on.stages["noise_floor"]
    assert floor == pytest.approx(
        min(noise / cfg.radius.noise_ratio, cfg.r0 * cfg.radius.max_factor)
    )
    r_off = np.concatenate([c[2] for c in off.chunks()])
    r_on = np.concatenate([c[2] for c in on.chunks()])
    assert off.stages["noise_floor"] == 0.0
    assert r_on.min() >= floor - 1e-12
    assert (r_off < floor).any()  # the floor changed something
    np.testing.assert_array_equal(r_on, np.maximum(r_off, floor))


def _coarse_duplicates(
    cfg: ReconstructConfig, pts: np.ndarray, noise: float, strays: bool = False
) -> np.ndarray:
    grid = Grid.for_resolution(cfg.resolution)
    plan = plan_queries(pts, cKDTree(pts), grid, cfg, noise=noise, strays=strays)
    n = plan.stages["coarse_queries"]
    dup = np.concatenate([c[3] for c in plan.chunks()])[:n]
    assert plan.stages["duplicated_queries"] == int(dup.sum())
    return dup


def test_noisy_padding_rules():
    """On noisy data the padding rule is selectable: the paper's (duplicate where
    sigma > p60, ~40 % of the coarse queries), the centroid everywhere, duplicate
    where the denoised sigma passes the refinement threshold (a few, on this gently
    curved sheet), or the centroid only where the outlier step found strays; on
    clean data every rule is the paper's."""
    pts = _noisy_sheet()
    base = dict(mode="adaptive", resolution=96, outliers="off")
    noise = 0.004  # >= 0.2 voxel at 96: noisy
    paper = _coarse_duplicates(
        ReconstructConfig.from_flat(**base, noisy_padding="paper"), pts, noise
    )
    assert 0.3 < paper.mean() < 0.5
    # the default ('strays') is the paper's rule until the outlier step finds strays
    default = ReconstructConfig.from_flat(**base)
    np.testing.assert_array_equal(_coarse_duplicates(default, pts, noise), paper)
    assert not _coarse_duplicates(default, pts, noise, strays=True).any()
    centroid = _coarse_duplicates(
        ReconstructConfig.from_flat(**base, noisy_padding="centroid"), pts, noise
    )
    assert not centroid.any()
    denoised = _coarse_duplicates(
        ReconstructConfig.from_flat(**base, noisy_padding="denoised"), pts, noise
    )
    assert denoised.mean() < 0.1
    strays = ReconstructConfig.from_flat(**base, noisy_padding="strays")
    assert not _coarse_duplicates(strays, pts, noise, strays=True).any()
    np.testing.assert_array_equal(_coarse_duplicates(strays, pts, noise, strays=False), paper)
    clean = _coarse_duplicates(
        ReconstructConfig.from_flat(**base, noisy_padding="centroid"), pts, noise=0.0
    )
    np.testing.assert_array_equal(
        clean, _coarse_duplicates(ReconstructConfig.from_flat(**base), pts, noise=0.0)
    )
    assert clean.any()


def test_curved_patches_shrink_only_on_sparse_clouds():
    """With ``shrink_only_sparse`` the paper's s < 1 on curved patches applies
    where the cloud is as sparse as its grid; on a denser cloud (here without the
    edge rule) no patch radius falls below r0. Off it is the paper's rule everywhere."""
    pts = _noisy_sheet(noise=0.0)
    cfg = ReconstructConfig.from_flat(
        resolution=96, outliers="off", scale_k=0, shrink_only_sparse=True, edge_offset=None
    )
    grid, tree = Grid.for_resolution(cfg.resolution), cKDTree(pts)
    r0 = cfg.r0

    def radii(c: ReconstructConfig, spacing: float) -> tuple[np.ndarray, dict]:
        plan = plan_queries(pts, tree, grid, c, spacing=spacing)
        return np.concatenate([ch[2] for ch in plan.chunks()]), plan.stages

    dense, st_dense = radii(cfg, 0.5 * grid.h)
    sparse, st_sparse = radii(cfg, 2.0 * grid.h)
    paper, st_paper = radii(
        ReconstructConfig().replace(
            resolution=96, outliers="off", scale_k=0, shrink_only_sparse=False
        ),
        0.5 * grid.h,
    )
    assert dense.min() >= r0 * (1 - 1e-9) and not st_dense["curved_shrink"]
    assert sparse.min() < 0.9 * r0 and st_sparse["curved_shrink"]
    assert paper.min() < 0.9 * r0 and st_paper["curved_shrink"]
    np.testing.assert_array_equal(sparse, paper)  # the same schedule, the paper's
    assert dense.max() == pytest.approx(paper.max())  # flat patches still grow


def test_without_the_shrink_the_edge_of_the_scan_keeps_it():
    """With ``shrink_only_sparse`` and ``edge_offset``, the dense cloud's curved
    queries whose points lie to one side (the sheet's rim) keep the paper's
    shrink; the others keep r0 or more."""
    pts = _noisy_sheet(noise=0.0)
    cfg = ReconstructConfig.from_flat(
        resolution=96, outliers="off", scale_k=0, shrink_only_sparse=True, edge_offset=0.5
    )
    grid, tree = Grid.for_resolution(cfg.resolution), cKDTree(pts)
    plan = plan_queries(pts, tree, grid, cfg, spacing=0.5 * grid.h)
    chunks = list(plan.chunks())
    xyz = grid.xyz(np.concatenate([c[0] for c in chunks]))
    radius = np.concatenate([c[2] for c in chunks])
    shrunk = radius < cfg.r0 * (1 - 1e-9)
    assert plan.stages["edge_shrunk_queries"] > 0 and shrunk.any()
    # the shrunk ones (and their refinement children) are at the rim
    rim = np.abs(xyz[:, :2]).max(axis=1) > 0.4 - 1.5 * cfg.r0
    assert rim[shrunk].all()


def test_short_lists_keep_the_widest_reach():
    """Children gathered only to their own radius, their short lists again to the
    widest reach: every patch (patches._selection's prefix of each list) is the one
    a gather of all of them to the widest radius gives."""
    from pipeline.patches import _selection
    from pipeline.planning import _short_lists_reach
    from pipeline.queries import Neighbours, gather_neighbours

    rng = np.random.default_rng(5)
    pts = rng.uniform(-0.5, 0.5, (4000, 3)) * [1, 1, 0.05]
    tree = cKDTree(pts)
    xyz = rng.uniform(-0.55, 0.55, (500, 3)) * [1, 1, 0.2]
    radius = rng.choice([0.02, 0.03, 0.2], 500, p=[0.6, 0.38, 0.02])
    need = 6
    order = np.argsort(radius, kind="stable")  # as planned: chunks of alike radii
    xyz, radius = xyz[order], radius[order]
    wide = gather_neighbours(tree, xyz, radius=float(radius.max()), k=64)
    parts = []
    for s in range(0, 500, 100):
        sl = slice(s, s + 100)
        nb = gather_neighbours(tree, xyz[sl], radius=float(radius[sl].max()), k=64)
        parts.append(_short_lists_reach(tree, xyz[sl], nb, radius[sl], float(radius.max()), need))
    own = Neighbours.concat(parts, sentinel=len(pts))
    for nb in (wide, own):
        nb.counts = _selection(nb, radius, False, need)[0]
    np.testing.assert_array_equal(wide.counts, own.counts)
    assert (wide.count_within(radius) < need).sum() > 50  # many short lists
    plain = Neighbours.concat(
        [gather_neighbours(tree, xyz[s : s + 100], radius=float(radius[s : s + 100].max()), k=64)
         for s in range(0, 500, 100)],
        sentinel=len(pts),
    )  # fmt: skip
    assert (_selection(plain, radius, False, need)[0] != wide.counts).any()  # the step matters
    for i in range(500):
        c = wide.counts[i]
        np.testing.assert_array_equal(wide.index[i, :c], own.index[i, :c])
