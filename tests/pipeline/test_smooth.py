"""Field smoothing before extraction: width from the noise, far values capped."""

import numpy as np

from pipeline.smooth import CAP_VOXELS, MAX_SIGMA, smooth_field, smoothing_sigma


def test_width_follows_the_noise_and_is_bounded():
    assert smoothing_sigma(1.6, 0.0, 0.005) == 0.0  # clean: no blur
    assert smoothing_sigma(0.0, 0.002, 0.005) == 0.0  # off
    assert np.isclose(smoothing_sigma(1.6, 0.001, 0.005), 0.32)
    assert smoothing_sigma(1.6, 0.01, 0.005) == MAX_SIGMA


def test_rough_plane_field_is_smoothed_and_its_zero_stays_put():
    """|z| plus voxel-scale noise: the blur lowers the roughness, keeps the
    minimum on the plane, and a far value beside the band does not leak in."""
    rng = np.random.default_rng(0)
    n, h = 48, 1.0 / 47
    z = (np.arange(n) - 23.3) * h
    exact = np.broadcast_to(np.abs(z)[None, None, :], (n, n, n)).astype(np.float32)
    rough = exact + rng.normal(0, 0.3 * h, exact.shape).astype(np.float32)
    far = rough.copy()
    far[..., 30:] = 10.0  # outside the evaluated band
    out = smooth_field(far, 0.7, h)
    inner = (slice(5, -5), slice(5, -5), slice(20, 28))  # within the cap of the plane
    err_before = np.abs(rough - exact)[inner].mean()
    err_after = np.abs(out - exact)[inner].mean()
    assert err_after < 0.6 * err_before
    zmin = np.argmin(out[5:-5, 5:-5, :].mean((0, 1)))
    assert zmin == 23  # the plane at 23.3 voxels
    assert out.max() <= CAP_VOXELS * h + 1e-6  # far values capped, no blow-up near the band
    assert smooth_field(rough, 0.0, h) is rough
