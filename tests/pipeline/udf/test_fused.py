"""The fused inference path (FusedUDF) computes the module's function: against a plain
reference forward on random and synthetic patches, in fp32 and bf16, batch-free."""

import math

import numpy as np
import pytest
import torch

from pipeline.udf import K, LocalUDFNet, ModelConfig, load_predictor, normalise_patches
from pipeline.udf.infer import bf16_is_fast
from pipeline.udf.model import FusedUDF, geometric_features
from pipeline.udf.synthetic import generate


def reference_udf(model: LocalUDFNet, q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """The forward written out layer by layer from the module's weights, with no
    folding or blocking: the specification the fused path must meet."""
    qn, pn, scale = normalise_patches(q, p)
    vec = pn - qn[:, None, :]
    dist = vec.norm(dim=-1)
    relu = torch.relu
    h = relu(model.point1(torch.cat([pn, vec, dist[..., None]], -1)))
    h = relu(model.point2(h))
    h = relu(model.point3(h) + model.point3_global(h.amax(1))[:, None, :])
    g = h.amax(1)
    geo = geometric_features(qn, pn, compiled=False)  # the torch reference
    t = relu(model.query2(relu(model.query1(torch.cat([qn, g, geo], -1)))))
    keys = model.att_k(h)  # (b, k, w): the unfolded keys
    scores = (keys @ model.att_q(t)[:, :, None])[..., 0] / math.sqrt(h.shape[-1])
    a = model.att_v((torch.softmax(scores, 1)[..., None] * h).sum(1))
    near = dist.sort(dim=1).values[:, : model.config.n_sorted]
    z = model.head(torch.cat([a, g, t, near, geo], -1)) + model.skip(geo)
    return model.out(z[:, 0]) * scale


@pytest.fixture(scope="module")
def shipped():
    return load_predictor(device="cpu", precision="fp32").model


@pytest.fixture(scope="module")
def patches():
    d = generate(192, seed=11)
    g = torch.Generator().manual_seed(12)
    # random (unstructured) patches at random world scales and offsets
    pr = torch.rand(64, K, 3, generator=g) * 4 - 2
    qr = torch.rand(64, 3, generator=g) * 4 - 2
    q = torch.cat([torch.from_numpy(d.queries), qr])
    p = torch.cat([torch.from_numpy(d.patches), pr])
    s = 10 ** (torch.rand(len(q), 1, generator=g) * 4 - 2)
    o = torch.rand(len(q), 3, generator=g) * 100
    return q * s + o, p * s[:, :, None] + o[:, None, :]


@pytest.mark.parametrize("random_weights", [False, True])
def test_fused_fp32_matches_reference(shipped, patches, random_weights):
    torch.manual_seed(0)
    model = LocalUDFNet().eval() if random_weights else shipped
    q, p = patches
    with torch.inference_mode():
        ref = reference_udf(model, q, p)
        mod = normalise_patches(q, p)
        mod = model(*mod[:2]) * mod[2]
        fused = FusedUDF(model, block=5)(q, p)
    scale = ref.abs().mean().item()
    torch.testing.assert_close(mod, ref, rtol=1e-4, atol=1e-5 * scale)
    torch.testing.assert_close(fused, ref, rtol=1e-4, atol=1e-5 * scale)


#: oneDNN runs bf16 only on CPUs with AVX512-BF16/AMX (an AVX2-only CPU refuses it)
needs_bf16 = pytest.mark.skipif(
    not bf16_is_fast(torch.device("cpu")), reason="this CPU has no bf16 units (oneDNN)"
)


@needs_bf16
def test_fused_bf16_close_to_reference(shipped, patches):
    q, p = patches
    with torch.inference_mode():
        ref = reference_udf(shipped, q, p)
        bf = FusedUDF(shipped, dtype=torch.bfloat16, block=7)(q, p)
    rel = (bf - ref).abs() / ref.abs().clamp_min(ref.abs().mean() * 0.1)
    assert rel.mean() < 0.01 and rel.max() < 0.1


@pytest.mark.parametrize("dtype", [torch.float32, pytest.param(torch.bfloat16, marks=needs_bf16)])
def test_fused_batch_independent(shipped, patches, dtype):
    """A patch's value does not depend on its block, chunk or neighbours."""
    q, p = patches
    f1, f64 = FusedUDF(shipped, dtype=dtype, block=1), FusedUDF(shipped, dtype=dtype, block=64)
    perm = torch.randperm(len(q), generator=torch.Generator().manual_seed(3))
    with torch.inference_mode():
        full = f64(q, p)
        one = torch.cat([f1(q[i : i + 1], p[i : i + 1]) for i in range(9)])
        mixed = f64(q[perm], p[perm])[torch.argsort(perm)]
    scale = full.abs().max().item()
    torch.testing.assert_close(one, full[:9], rtol=1e-5, atol=1e-6 * scale)
    torch.testing.assert_close(mixed, full, rtol=1e-5, atol=1e-6 * scale)


def test_predictor_paths_agree(patches):
    q, p = (t.numpy() for t in patches)
    ref = load_predictor(device="cpu", fused=False, precision="fp32").predict(q, p)
    fp32 = load_predictor(device="cpu", precision="fp32", chunk=50).predict(q, p)
    np.testing.assert_allclose(fp32, ref, rtol=1e-4, atol=1e-5 * np.abs(ref).mean())
    auto = load_predictor(device="cpu")
    assert auto.precision in ("fp32", "bf16") and auto.info["fused"]
    with pytest.raises(ValueError, match="precision"):
        load_predictor(device="cpu", precision="fp16")
    with pytest.raises(ValueError, match="block"):
        FusedUDF(LocalUDFNet(ModelConfig()), block=0)


def test_worker_threads_do_not_change_values(patches):
    """Several torch threads run chunks in worker threads: same values as one thread."""
    q, p = (t.numpy() for t in patches)
    pred = load_predictor(device="cpu", chunk=37)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = pred.predict(q, p)
        torch.set_num_threads(2)
        assert pred._workers() == 2
        two = pred.predict(q, p)
    finally:
        torch.set_num_threads(old)
    np.testing.assert_allclose(two, one, rtol=1e-5, atol=1e-7)  # other chunk splits: ulps


def _as_sets(p: torch.Tensor, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """K-slot patches made of few distinct points (each repeated a random number of
    times, as padding does), and the same patches as weighted sets (distinct points,
    copies, trailing weight-0 copies of slot 0)."""
    g = torch.Generator().manual_seed(seed)
    b = p.shape[0]
    n = torch.randint(12, 60, (b,), generator=g)
    s = int(n.max())
    sets = torch.empty(b, s, 3)
    weights = torch.zeros(b, s)
    expanded = torch.empty_like(p)
    for i in range(b):  # test set-up only
        pts = p[i, : n[i]]
        cut = torch.sort(torch.randperm(K - 1, generator=g)[: n[i] - 1] + 1).values
        copies = torch.diff(torch.cat([torch.tensor([0]), cut, torch.tensor([K])]))
        expanded[i] = torch.repeat_interleave(pts, copies, dim=0)[torch.randperm(K, generator=g)]
        sets[i, : n[i]], sets[i, n[i] :] = pts, pts[0]
        weights[i, : n[i]] = copies.float()
    return expanded, sets, weights


def test_weighted_sets_match_their_expanded_patches(shipped):
    """A patch given as a weighted set (distinct points and their copies) has the value
    of the K-slot patch it expands to: in the module's forward, the fused path
    and the predictor (which sorts rows by size and cuts chunks to them).
    Synthetic patches near the origin, as the pipeline's unit cube gives them (far
    from it, fp32 centroids round differently for any two summation orders)."""
    d = generate(256, seed=13)
    q, p = torch.from_numpy(d.queries), torch.from_numpy(d.patches)
    expanded, sets, weights = _as_sets(p, seed=5)
    with torch.no_grad():
        qa, pa, sa = normalise_patches(q, expanded)
        qb, pb, sb = normalise_patches(q, sets, weights=weights)
        torch.testing.assert_close(sb, sa, rtol=1e-5, atol=0)
        ref = shipped(qa, pa) * sa
        torch.testing.assert_close(
            shipped(qb, pb, weights) * sb, ref, rtol=2e-4, atol=2e-5 * sa.max()
        )
        fused = FusedUDF(shipped)(q, sets, weights)
        torch.testing.assert_close(fused, ref, rtol=2e-4, atol=2e-5 * sa.max())
    pred = load_predictor(device="cpu", precision="fp32")
    u_sets = pred.predict(q.numpy(), sets.numpy(), weights=weights.numpy())
    u_full = pred.predict(q.numpy(), expanded.numpy())
    np.testing.assert_allclose(u_sets, u_full, rtol=2e-4, atol=2e-5 * float(sa.max()))


def test_sorted_nearest_counts_copies():
    from pipeline.udf.model import sorted_nearest

    dist = torch.tensor([[0.3, 0.1, 0.2, 0.1]])
    weights = torch.tensor([[2.0, 1.0, 3.0, 0.0]])  # the last slot: a weight-0 copy
    got = sorted_nearest(dist, 5, weights)
    torch.testing.assert_close(got, torch.tensor([[0.1, 0.2, 0.2, 0.2, 0.3]]))
