"""Surface variation: 0 on a plane, the analytic value on a sphere cap."""

import numpy as np
from scipy.spatial import cKDTree

from pipeline.curvature import neighbourhood_variation, surface_variation
from pipeline.queries import gather_neighbours


def test_plane_is_zero():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1, 1, (2000, 2)), np.zeros(2000)]
    rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    pts = pts @ rot.T + [0.3, -0.2, 0.1]
    tree = cKDTree(pts)
    nb = gather_neighbours(tree, pts[:100], radius=0.2, k=256)
    sigma = neighbourhood_variation(pts, nb, radius=0.2)
    np.testing.assert_allclose(sigma, 0.0, atol=1e-12)


def _cap_sigma(R: float, r: float) -> float:
    """sigma of uniform area samples on a sphere (radius R) within distance r of a
    point on it: cos(theta) is uniform on [c0, 1] with c0 = 1 - r^2 / (2 R^2)."""
    c0 = 1 - r**2 / (2 * R**2)
    eu2 = (1 - c0**3) / (3 * (1 - c0))
    lam_t = R**2 * (1 - eu2) / 2  # x and y
    lam_n = R**2 * (1 - c0) ** 2 / 12  # z
    return lam_n / (lam_n + 2 * lam_t)


def test_sphere_cap_matches_analytic():
    rng = np.random.default_rng(1)
    R, r = 0.4, 0.12
    pts = rng.normal(size=(400_000, 3))
    pts = R * pts / np.linalg.norm(pts, axis=1, keepdims=True)
    q = np.array([[0, 0, R], [R, 0, 0], [0, -R, 0]])
    idx = cKDTree(pts).query_ball_point(q, r)
    sig = [surface_variation(pts[i][None])[0] for i in idx]
    np.testing.assert_allclose(sig, _cap_sigma(R, r), rtol=0.05)
    nb = gather_neighbours(cKDTree(pts), q, radius=r, k=20000)
    np.testing.assert_allclose(neighbourhood_variation(pts, nb, radius=r), sig, rtol=1e-6)
    assert 0.002 < _cap_sigma(R, r) < 0.05  # a non-trivial value


def test_masked_points_are_ignored_and_degenerate_is_zero():
    rng = np.random.default_rng(2)
    p = rng.normal(size=(1, 50, 3))
    junk = p.copy()
    junk[0, 40:] = 1e3
    mask = np.arange(50)[None] < 40
    np.testing.assert_allclose(surface_variation(junk, mask), surface_variation(p[:, :40]))
    assert surface_variation(np.zeros((1, 5, 3)))[0] == 0.0
    assert surface_variation(p[:, :2])[0] == 0.0
    iso = np.concatenate([np.eye(3), -np.eye(3)])[None]
    np.testing.assert_allclose(surface_variation(iso), 1 / 3)


def test_robust_sigma_ignores_strays_and_keeps_curvature_and_noise():
    """A few strays over a flat sheet read as curvature to the plain PCA (the paper's
    sigma), not to the refit; a curved cap and Gaussian noise keep their sigma."""
    rng = np.random.default_rng(3)
    sheet = np.c_[rng.uniform(-1, 1, (4000, 2)), np.zeros(4000)]
    strays = np.c_[rng.uniform(-0.8, 0.8, (40, 2)), rng.uniform(0.05, 0.15, 40)]
    pts = np.concatenate([sheet, strays])
    q = strays[:, :2]
    q = np.c_[q, np.zeros(len(q))]  # queries on the sheet, beside each stray
    nb = gather_neighbours(cKDTree(pts), q, radius=0.2, k=512)
    plain = neighbourhood_variation(pts, nb, radius=0.2)
    robust = neighbourhood_variation(pts, nb, radius=0.2, robust=True)
    assert np.median(plain) > 0.005  # one stray among ~120 points: a p10-p40 "curvature"
    assert robust.max() < 1e-6  # the sheet's own sigma

    R, r = 1.0, 0.3  # a sphere cap: real curvature is kept
    v = rng.normal(size=(40000, 3))
    cap = v / np.linalg.norm(v, axis=1, keepdims=True) * R
    cq = cap[cap[:, 2] > 0.99][:20]
    nb = gather_neighbours(cKDTree(cap), cq, radius=r, k=20000)
    np.testing.assert_allclose(
        neighbourhood_variation(cap, nb, radius=r, robust=True),
        neighbourhood_variation(cap, nb, radius=r),
        rtol=0.15,
    )

    noisy = sheet + np.c_[np.zeros((4000, 2)), rng.normal(0, 0.01, 4000)]  # noise stays
    nq = noisy[:50]
    nb = gather_neighbours(cKDTree(noisy), nq, radius=0.2, k=512)
    a = neighbourhood_variation(noisy, nb, radius=0.2)
    b = neighbourhood_variation(noisy, nb, radius=0.2, robust=True)
    assert 0.8 * a.mean() < b.mean() <= a.mean()


def test_denoised_sigma_takes_the_noise_off_and_keeps_curvature():
    """Isotropic noise adds its variance to every eigenvalue: on a noisy plane the
    paper's sigma is about noise^2 / (noise^2 + r^2 / 2) and the denoised one about
    0; on a curved cap with the same noise the denoised sigma is the clean cap's."""
    rng = np.random.default_rng(4)
    eps, r = 0.01, 0.1
    sheet = np.c_[rng.uniform(-1, 1, (200_000, 2)), np.zeros(200_000)]
    noisy = sheet + rng.normal(0, eps, sheet.shape)
    q = np.c_[rng.uniform(-0.5, 0.5, (40, 2)), np.zeros(40)]
    nb = gather_neighbours(cKDTree(noisy), q, radius=r, k=4000)
    paper = neighbourhood_variation(noisy, nb, radius=r)
    clean = neighbourhood_variation(noisy, nb, radius=r, noise=eps)
    # the points within r of a site on the sheet form a disc of radius ~r: in-plane
    # variance r^2 / 4 per axis
    np.testing.assert_allclose(paper.mean(), eps**2 / (eps**2 + r**2 / 2), rtol=0.15)
    assert clean.mean() < 0.1 * paper.mean()

    R, rc = 0.4, 0.12  # a sphere cap, clean and noisy
    v = rng.normal(size=(400_000, 3))
    cap = R * v / np.linalg.norm(v, axis=1, keepdims=True)
    cq = np.array([[0, 0, R], [R, 0, 0], [0, -R, 0]])
    noisy_cap = cap + rng.normal(0, 0.005, cap.shape)
    nb = gather_neighbours(cKDTree(noisy_cap), cq, radius=rc, k=20000)
    den = neighbourhood_variation(noisy_cap, nb, radius=rc, noise=0.005)
    raw = neighbourhood_variation(noisy_cap, nb, radius=rc)
    np.testing.assert_allclose(den, _cap_sigma(R, rc), rtol=0.15)
    assert np.all(raw > 1.2 * _cap_sigma(R, rc))  # the paper's sigma reads the noise


def test_tangential_offset_is_one_sidedness_not_distance():
    """A query over the middle of a sampled disc has its points' centroid over
    it (offset ~0, also when it is off the plane); at the disc's rim a half
    disc's (4 / 3 pi = 0.42 radius); past the rim more."""
    from pipeline.curvature import tangential_offset

    rng = np.random.default_rng(0)
    a = rng.uniform(0, 2 * np.pi, 20_000)
    rad = 0.5 * np.sqrt(rng.uniform(0, 1, 20_000))
    pts = np.c_[rad * np.cos(a), rad * np.sin(a), np.zeros(20_000)]
    q = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.03], [0.5, 0.0, 0.0], [0.55, 0.0, 0.01]])
    r = 0.1
    nb = gather_neighbours(cKDTree(pts), q, radius=r, k=4096)
    off = tangential_offset(pts, nb, q, radius=np.full(4, r))
    assert off[0] < 0.1 and off[1] < 0.1  # sampling: ~0.03 at 800 points
    assert abs(off[2] - 4 / (3 * np.pi)) < 0.05
    assert off[3] > 0.6
