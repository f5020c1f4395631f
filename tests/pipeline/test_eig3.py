"""pipeline.eig3.eigh3 against LAPACK (numpy.linalg.eigh)."""

import numpy as np

from pipeline.eig3 import eigh3


def test_eigh3_matches_lapack_including_degenerate_matrices() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 12, 3)) * np.array([1.0, 0.3, 0.01])
    cov = np.einsum("mki,mkj->mij", x, x) / 12
    special = np.stack([np.eye(3), np.zeros((3, 3)), np.outer([1.0, 2, 3], [1.0, 2, 3])])
    cov = np.concatenate([cov, special])
    w, v = eigh3(cov)
    ref_w, ref_v = np.linalg.eigh(cov)
    assert np.allclose(w, ref_w, atol=1e-12)
    # A v = w v for every column, orthonormal columns (signs free)
    assert np.allclose(np.einsum("mij,mjc->mic", cov, v), v * w[:, None, :], atol=1e-10)
    assert np.allclose(np.einsum("mic,mid->mcd", v, v), np.eye(3), atol=1e-10)
    # the well-separated smallest axis is LAPACK's up to sign
    sep = (ref_w[:, 1] - ref_w[:, 0]) > 1e-6 * ref_w[:, 2].clip(min=1e-300)
    dots = np.abs(np.einsum("mi,mi->m", v[:, :, 0], ref_v[:, :, 0]))
    assert np.allclose(dots[sep], 1.0, atol=1e-8)
