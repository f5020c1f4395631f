"""The data's scale: spacing, noise, the auto grid, and data-scaled query selection."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.config import ReconstructConfig
from pipeline.queries import Grid, near_surface_neighbours, point_scales
from pipeline.scale import (
    DETAIL_MAX,
    MIN_AUTO_RESOLUTION,
    NOISE_RATIO,
    SMOOTH_NOISE_RATIO,
    STRAYS_NOISE_RATIO,
    DataScale,
    estimate_scale,
    surface_detail,
)


def _plane(n: int, seed: int = 0, noise: float = 0.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.5, 0.5, (n, 2))
    return np.c_[xy, noise * rng.standard_normal(n)]


def test_noise_estimate_follows_the_noise_not_the_density():
    clean = estimate_scale(_plane(50_000))
    noisy = estimate_scale(_plane(50_000, noise=0.0025))
    sparse = estimate_scale(_plane(10_000))
    assert clean.noise < 1e-6
    assert noisy.noise == pytest.approx(0.0025, rel=0.35)
    assert sparse.spacing == pytest.approx(clean.spacing * np.sqrt(5), rel=0.15)
    assert sparse.noise < 1e-6


def test_auto_grid_is_coarser_for_sparse_and_noisy_data_and_says_why():
    dense, why = DataScale(spacing=0.005, noise=0.0).resolution(256)
    assert dense == 256 and "maximum" in why
    sparse, why_s = DataScale(spacing=0.02, noise=0.0).resolution(256)
    noisy, why_n = DataScale(spacing=0.005, noise=0.0025).resolution(256)
    assert MIN_AUTO_RESOLUTION <= sparse < 256 and "spacing" in why_s
    assert noisy < 256 and "noise" in why_n
    assert sparse % 2 == 0 and noisy % 2 == 0
    # the voxel asked for is what the chosen grid gives (within one step)
    h = 0.02 / 2.0
    g = Grid.for_resolution(sparse)
    assert g.h == pytest.approx(h, rel=0.05)
    assert DataScale(spacing=1.0, noise=0.0).resolution(256)[0] == MIN_AUTO_RESOLUTION


def test_noise_voxel_is_finer_where_strays_were_dropped():
    """Where the noise sets the grid the voxel is NOISE_RATIO x noise, and
    STRAYS_NOISE_RATIO x noise where the outlier step dropped strays: the same
    noise gives a finer grid on such a cloud."""
    plain = DataScale(spacing=0.002, noise=0.0016)
    strays = DataScale(spacing=0.002, noise=0.0016, strays=True)
    assert plain.voxel() == (pytest.approx(NOISE_RATIO * 0.0016), "noise")
    assert strays.voxel() == (pytest.approx(STRAYS_NOISE_RATIO * 0.0016), "noise")
    assert STRAYS_NOISE_RATIO < NOISE_RATIO
    assert strays.resolution(256)[0] > plain.resolution(256)[0]
    # where the spacing sets the grid at 2.5 x noise, 3 x noise does not take over
    sparse = DataScale(spacing=0.02, noise=0.0036)  # 2.5 n = 0.009 < 0.01 < 3 n
    assert sparse.voxel() == (pytest.approx(0.01), "spacing")


def test_smooth_noisy_surfaces_take_the_coarser_noise_voxel():
    """A measured detail below DETAIL_MAX gives SMOOTH_NOISE_RATIO x noise; above
    it, or not measured, NOISE_RATIO; strays and the spacing keep their rules."""
    n = 0.0016
    assert DataScale(0.002, n, detail=0.05).voxel() == (
        pytest.approx(SMOOTH_NOISE_RATIO * n),
        "noise",
    )
    assert DataScale(0.002, n, detail=DETAIL_MAX + 0.1).voxel()[0] == pytest.approx(NOISE_RATIO * n)
    assert DataScale(0.002, n).voxel()[0] == pytest.approx(NOISE_RATIO * n)
    assert DataScale(0.002, n, strays=True, detail=0.0).voxel()[0] == pytest.approx(
        STRAYS_NOISE_RATIO * n
    )
    assert DataScale(0.02, 0.0036, detail=0.0).voxel() == (pytest.approx(0.01), "spacing")
    smooth, why = DataScale(0.002, n, detail=0.05).resolution(256)
    assert smooth < DataScale(0.002, n, detail=0.5).resolution(256)[0] and "detail 0.05" in why


def _corrugated(n: int, amplitude: float, wavelength: float, noise: float) -> np.ndarray:
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.5, 0.5, (n, 2))
    z = amplitude * np.sin(2 * np.pi * xy[:, 0] / wavelength)
    return np.c_[xy, z + noise * rng.standard_normal(n)]


def test_surface_detail_counts_curvature_not_noise():
    """A noisy plane has no detail (the noise's variance is taken off sigma), a
    surface corrugated at the patch scale has a large share of it."""
    noise, radius = 0.002, 0.03
    flat = _plane(50_000, noise=noise)
    wavy = _corrugated(50_000, amplitude=0.03, wavelength=0.1, noise=noise)
    d_flat = surface_detail(flat, cKDTree(flat), noise=noise, radius=radius)
    d_wavy = surface_detail(wavy, cKDTree(wavy), noise=noise, radius=radius)
    assert d_flat < 0.05
    assert d_wavy > DETAIL_MAX
    # without the noise taken off, the noise reads as detail over a small patch
    assert surface_detail(flat, cKDTree(flat), noise=0.0, radius=0.4 * radius) > DETAIL_MAX
    assert surface_detail(flat, cKDTree(flat), noise=noise, radius=0.4 * radius) < 0.05


def test_data_scale_keeps_the_thin_half_of_a_density_step():
    """Half a plane at 1/67 of the other half's density (about 5 points within r0): with the fixed r0 most
    of the thin half's sites have too few points and are dropped; with the data
    scale the band is kept there too."""
    rng = np.random.default_rng(1)
    dense = np.c_[rng.uniform(-0.5, 0.0, (40_000, 1)), rng.uniform(-0.5, 0.5, (40_000, 1))]
    thin = np.c_[rng.uniform(0.0, 0.5, (600, 1)), rng.uniform(-0.5, 0.5, (600, 1))]
    pts = np.c_[np.r_[dense, thin], np.zeros(40_600)]
    grid = Grid.for_resolution(128)
    cfg = ReconstructConfig.from_flat(resolution=128)
    tree = cKDTree(pts)

    def thin_sites(point_scale):
        found = list(
            near_surface_neighbours(
                pts, tree, grid, step=2, radius=cfg.r0, point_scale=point_scale, min_neighbours=5
            )
        )
        sites = np.concatenate([f[0] for f in found])
        xyz = grid.xyz(sites)
        on = np.abs(xyz[:, 2]) < grid.h
        return int(((xyz[:, 0] > 0.05) & on).sum()), int(((xyz[:, 0] < -0.05) & on).sum())

    scale = point_scales(pts, tree, k=16, factor=1.0, cap=3 * cfg.r0)
    fixed_thin, fixed_dense = thin_sites(None)
    scaled_thin, scaled_dense = thin_sites(scale)
    assert scaled_dense == fixed_dense  # where the data is dense nothing changes
    assert scaled_thin >= 0.95 * scaled_dense  # the thin half is covered like the dense one
    assert fixed_thin < 0.5 * scaled_thin  # and it was not before
