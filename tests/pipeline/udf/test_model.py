"""The network is batch-independent, order-free in the patch points and sized as reported."""

import numpy as np
import pytest
import torch

from pipeline.udf import (
    K,
    LocalUDFNet,
    ModelConfig,
    count_params,
    flops_per_query,
    normalise_patches,
)
from pipeline.udf.synthetic import generate


@pytest.fixture(scope="module")
def data():
    d = generate(256, seed=3)
    # 2048 distinct patches: the real ones, then jittered copies of them
    rng = np.random.default_rng(4)
    q = np.concatenate([d.queries] * 8)
    p = np.concatenate([d.patches] * 8)
    p[256:] += rng.normal(0, 1e-3, p[256:].shape).astype(np.float32)
    return torch.from_numpy(q), torch.from_numpy(p)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return LocalUDFNet().eval()


def test_k_is_128():
    assert K == 128 == ModelConfig().k


def test_batch_independence(model, data):
    """The same patch gives the same value in batches of 1, 7 and 2048 (LoSF's code does not)."""
    q, p = data
    with torch.no_grad():
        full = model(*normalise_patches(q, p)[:2])
        seven = model(*normalise_patches(q[:7], p[:7])[:2])
        one = torch.stack(
            [model(*normalise_patches(q[i : i + 1], p[i : i + 1])[:2])[0] for i in range(7)]
        )
        # the first 7 patches inside a batch of other (shuffled) patches
        perm = torch.cat(
            [torch.arange(7), 7 + torch.randperm(2041, generator=torch.Generator().manual_seed(1))]
        )
        mixed = model(*normalise_patches(q[perm], p[perm])[:2])[:7]
    scale = full[:7].abs().max().item()
    for other in (seven, one, mixed):
        np.testing.assert_allclose(other.numpy(), full[:7].numpy(), rtol=1e-5, atol=1e-6 * scale)


def test_permutation_invariance(model, data):
    q, p = data
    q, p = q[:64], p[:64]
    g = torch.Generator().manual_seed(2)
    perm = torch.stack([torch.randperm(K, generator=g) for _ in range(64)])
    p2 = torch.take_along_dim(p, perm[..., None], dim=1)
    with torch.no_grad():
        a = model(*normalise_patches(q, p)[:2])
        b = model(*normalise_patches(q, p2)[:2])
    # float32 sums in another order (covariance, eigh): ~1e-5 of the patch size at worst
    np.testing.assert_allclose(b.numpy(), a.numpy(), rtol=1e-5, atol=2e-5)


def test_output_depends_on_the_points(model, data):
    """Guard against a degenerate network that the invariance tests would also pass."""
    q, p = data
    with torch.no_grad():
        a = model(*normalise_patches(q[:64], p[:64])[:2])
        b = model(*normalise_patches(q[:64], p[64:128])[:2])
    assert (a - b).abs().mean() > 1e-4


def test_normalisation_is_similarity_invariant(data):
    q, p = data[0][:16].double(), data[1][:16].double()
    qn, pn, s = normalise_patches(q, p)
    qn2, pn2, s2 = normalise_patches(3.0 * q + 5.0, 3.0 * p + 5.0)
    torch.testing.assert_close(qn2, qn)
    torch.testing.assert_close(pn2, pn)
    torch.testing.assert_close(s2, 3.0 * s)
    allp = torch.cat([qn[:, None], pn], 1)
    torch.testing.assert_close(allp.mean(1), torch.zeros(16, 3, dtype=torch.float64))
    torch.testing.assert_close(allp.norm(dim=-1).amax(1), torch.ones(16, dtype=torch.float64))


def test_softplus_output_non_negative(model, data):
    with torch.no_grad():
        out = model(*normalise_patches(*data)[:2])
    assert out.shape == (2048,)
    assert torch.all(out >= 0)


def test_flops_and_params_match_budget():
    small = ModelConfig()
    assert 1e6 <= flops_per_query(small) <= 3e6  # the 1-3 MFLOP/query budget of the default
    assert count_params(LocalUDFNet(small)) < 2_500_000  # fp32 checkpoint < 10 MB
    # analytic count = linear layers: check it against the layer shapes
    m = LocalUDFNet(small)
    per_point = sum(
        layer.in_features * layer.out_features for layer in (m.point1, m.point2, m.point3)
    )
    assert flops_per_query(small) > 2 * K * per_point


def test_bad_config():
    with pytest.raises(ValueError, match="n_sorted"):
        LocalUDFNet(ModelConfig(n_sorted=200))
    with pytest.raises(ValueError, match="unknown model config"):
        ModelConfig.from_dict({"widht": 3})


def test_geometric_features_exact_on_a_plane_and_rotation_invariant():
    from pipeline.udf.model import N_GEO, geometric_features
    from pipeline.udf.train import random_rotations

    g = torch.Generator().manual_seed(5)
    p = torch.rand(32, K, 3, generator=g, dtype=torch.float64) - 0.5
    p[..., 2] = 0.0  # the plane z = 0
    q = torch.rand(32, 3, generator=g, dtype=torch.float64) - 0.5
    f = geometric_features(q, p)
    assert f.shape == (32, N_GEO)
    torch.testing.assert_close(f[:, 0], q[:, 2].abs())  # PCA plane distance
    torch.testing.assert_close(f[:, 9], q[:, 2].abs(), atol=1e-6, rtol=0)  # quadric fit (flat)
    rot = random_rotations(32, g).double()
    f2 = geometric_features(
        torch.einsum("bij,bj->bi", rot, q), torch.einsum("bij,bkj->bki", rot, p)
    )
    torch.testing.assert_close(f2, f, atol=1e-6, rtol=1e-6)


def test_geo_skip_starts_at_the_quadric_fit():
    """Untrained, the residual model is the quadric estimator (then learns the correction)."""
    from pipeline.udf.model import QUADRIC_FEATURE, geometric_features

    torch.manual_seed(0)
    m = LocalUDFNet().eval()
    d = generate(64, seed=8, family="smooth")
    qn, pn, _ = normalise_patches(torch.from_numpy(d.queries), torch.from_numpy(d.patches))
    with torch.no_grad():
        out = m(qn, pn)
        quad = geometric_features(qn, pn)[:, QUADRIC_FEATURE]
    assert (out - quad).abs().mean() < 0.1 * quad.mean() + 0.05
    with pytest.raises(ValueError, match="geo_skip"):
        LocalUDFNet(ModelConfig(geo_features=False, geo_skip=True))
