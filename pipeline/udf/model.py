"""The local-patch UDF network: query-to-points attention over a PointNet-style patch encoding."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from .config import ModelConfig


def normalise_patches(
    queries: Tensor, patches: Tensor, *, weights: Tensor | None = None, eps: float = 1e-12
) -> tuple[Tensor, Tensor, Tensor]:
    """Centre and scale each patch as LoSF does, independently of every other patch.

    The centroid is taken over ``{q} + points`` and the scale is the largest distance
    of any of them to it, so the network sees patches of unit size whatever the
    world radius; the UDF it predicts is multiplied back by ``scale``.

    Parameters
    ----------
    queries : (m, 3) float
    patches : (m, k, 3) float
    weights : (m, s) float, optional
        A patch given as a weighted set (:func:`pipeline.patches.build_sets`): slot
        j stands for ``weights[:, j]`` copies of its point, the weights of a row sum
        to K, and a slot of weight 0 repeats a point of the row. The result is the
        one of the K-slot patch the set expands to.

    Returns
    -------
    qn : (m, 3) float
    pn : (m, k, 3) float
    scale : (m,) float
    """
    if weights is None:
        n = patches.shape[1]
        total = patches.sum(dim=1)
    else:
        n = weights[:1].sum()
        total = torch.einsum("mk,mki->mi", weights, patches)
    centre = (queries + total) / (n + 1)  # no (m, k+1, 3) copy
    qc = queries - centre
    pc = patches - centre[:, None, :]
    scale = torch.maximum(qc.norm(dim=-1), pc.norm(dim=-1).amax(dim=1)).clamp_min(eps)
    inv = (1.0 / scale)[:, None]
    return qc * inv, pc * inv[:, :, None], scale


def sorted_nearest(dist: Tensor, n: int, weights: Tensor | None = None) -> Tensor:
    """The ``n`` smallest query-to-point distances of each patch, ascending; of a
    weighted set (see :func:`normalise_patches`), those of the patch it expands to."""
    if weights is None:
        return torch.topk(dist, n, dim=1, largest=False, sorted=True).values
    d, order = torch.sort(dist, dim=1)
    ends = torch.cumsum(torch.gather(weights, 1, order), dim=1)
    rank = torch.arange(n, dtype=ends.dtype, device=ends.device).expand(len(d), n).contiguous()
    pick = torch.searchsorted(ends, rank, right=True).clamp_max_(d.shape[1] - 1)
    return torch.gather(d, 1, pick)


N_GEO = 12  # geometric features per patch (see geometric_features)
QUADRIC_FEATURE = 9  # index of the quadric-fit distance among them


@torch.no_grad()
def geometric_features(
    qn: Tensor,
    pn: Tensor,
    *,
    weights: Tensor | None = None,
    local_sigma: float = 0.3,
    compiled: bool = True,
) -> Tensor:
    """Rotation-invariant fits of the patch, fed to the network as plain (detached) inputs.

    A PointNet has to rediscover least-squares normals from scratch, and on clean,
    nearly flat patches (most of a real scan) the plane fit is already within a
    few percent of r. These scalars let the network start from it and learn
    where it fails (creases, boundaries, two sheets, noise):

    0. distance from q to the PCA plane of the patch; 1. q's in-plane offset
    from the centroid; 2-4. normalised PCA eigenvalues; 5. distance to the
    plane of a Gaussian-weighted (sigma = ``local_sigma``) PCA around q;
    6-8. its eigenvalues; 9. first-order distance to the least-squares quadric
    height field in the PCA frame; 10. that fit's mean residual; 11. the
    Gaussian weight mass around q over K (local density).

    All are invariant to point order and to the sign of the eigenvectors, and
    are computed per patch. No gradient flows through the eigen-solver.

    Parameters
    ----------
    qn : (b, 3) float
    pn : (b, k, 3) float
    weights : (b, s) float, optional
        A weighted set (see :func:`normalise_patches`): every sum over the points
        counts each slot ``weights`` times.
    compiled : bool
        On a CPU (float32), compute them by :mod:`pipeline.udf.geo_kernels`
        (one compiled loop over the patches, float64 inside: ~10x less time);
        False runs the torch code below (the reference, any device).

    Returns
    -------
    (b, 12) float
    """
    if compiled and pn.device.type == "cpu" and pn.dtype != torch.float64:
        return _compiled_features(qn, pn, weights, local_sigma)
    with torch.autocast(pn.device.type, enabled=False):  # eigh and solve need fp32
        dt = torch.float64 if pn.dtype == torch.float64 else torch.float32
        m = None if weights is None else weights.to(dt)
        return _geometric_features(qn.to(dt), pn.to(dt), m, local_sigma)


def _compiled_features(
    qn: Tensor, pn: Tensor, weights: Tensor | None, local_sigma: float
) -> Tensor:
    """:func:`geometric_features` by :mod:`pipeline.udf.geo_kernels` (CPU, float64
    inside, float32 out)."""
    from pipeline.udf import geo_kernels

    p = np.ascontiguousarray(pn.detach().float().numpy())
    q = np.ascontiguousarray(qn.detach().float().numpy())
    if weights is None:
        m = np.ones(p.shape[:2], dtype=np.float32)
        k = float(p.shape[1])
    else:
        m = np.ascontiguousarray(weights.detach().float().numpy())
        k = float(m[:1].sum()) if len(m) else 1.0
    return torch.from_numpy(geo_kernels.geometric_features(q, p, m, k, float(local_sigma)))


def _geometric_features(qn: Tensor, pn: Tensor, m: Tensor | None, local_sigma: float) -> Tensor:
    eps = 1e-12
    b, k, _ = pn.shape
    if m is None:
        m = torch.ones(b, k, dtype=pn.dtype, device=pn.device)
    else:
        k = m[:1].sum()  # the K of the expanded patch
    c = torch.einsum("bk,bki->bi", m, pn) / k
    x = pn - c[:, None, :]
    cov = torch.einsum("bk,bki,bkj->bij", m, x, x) / k
    ev, vec = torch.linalg.eigh(cov)  # ascending; column 0 = normal
    n = vec[..., 0]
    dq = qn - c
    hq = (dq * n).sum(-1)
    tang = (dq - hq[:, None] * n).norm(dim=-1)
    lam = ev.clamp_min(0)
    ratios = lam / (lam.sum(-1, keepdim=True) + eps)
    d2 = ((pn - qn[:, None, :]) ** 2).sum(-1)
    w = torch.exp(-d2 / (2 * local_sigma**2)) * m
    ws = w.sum(1) + eps
    cw = (w[..., None] * pn).sum(1) / ws[:, None]
    xw = pn - cw[:, None, :]
    covw = torch.einsum("bk,bki,bkj->bij", w, xw, xw) / ws[:, None, None]
    evw, vecw = torch.linalg.eigh(covw)
    planew = ((qn - cw) * vecw[..., 0]).sum(-1).abs()
    lamw = evw.clamp_min(0)
    ratiosw = lamw / (lamw.sum(-1, keepdim=True) + eps)
    loc = torch.einsum("bki,bij->bkj", x, vec)  # (h, v, u) in the PCA frame
    h, v, u = loc.unbind(-1)
    a = torch.stack([u * u, u * v, v * v, u, v, torch.ones_like(u)], dim=-1)
    am = a * m[..., None]
    ata = torch.einsum("bki,bkj->bij", am, a) + 1e-5 * torch.eye(
        6, dtype=pn.dtype, device=pn.device
    )
    coef = torch.linalg.solve(ata, torch.einsum("bki,bk->bi", am, h)[..., None])[..., 0]
    resid = ((torch.einsum("bki,bi->bk", a, coef) - h).abs() * m).sum(1) / k
    ql = dq[:, None, :] @ vec
    hq_l, vq, uq = ql[:, 0].unbind(-1)
    ca, cb, cc, cd, ce, cf = coef.unbind(-1)
    f = ca * uq * uq + cb * uq * vq + cc * vq * vq + cd * uq + ce * vq + cf
    fu = 2 * ca * uq + cb * vq + cd
    fv = cb * uq + 2 * cc * vq + ce
    quad = (hq_l - f).abs() / torch.sqrt(1 + fu * fu + fv * fv)
    feats = torch.stack(
        [hq.abs(), tang, *ratios.unbind(-1), planew, *ratiosw.unbind(-1), quad, resid, ws / k], -1
    )
    return torch.nan_to_num(feats, nan=0.0, posinf=10.0, neginf=0.0)


class LocalUDFNet(nn.Module):
    """Unsigned distance from a query to the surface sampled by its K patch points.

    Every operation acts on one patch at a time (no statistic crosses the batch) and
    only symmetric functions of the points reach the output (max pooling, a softmax
    attention from the query token over the point tokens, and the *sorted* nearest
    query-to-point distances), so the prediction is batch-independent and
    invariant to the order of the patch points, unlike the public LoSF code.

    Per point: the normalised position p, the vector p - q and its length go
    through a shared 3-layer MLP; the third layer also sees the patch's max-pooled
    feature (PointNet segmentation style). The query token is an MLP of q and the
    pooled feature; a single-head attention from it over the point tokens pools
    what matters near q. The head sees the attention output, the pooled feature,
    the query token and the ``n_sorted`` smallest distances, and ends in Softplus.
    With ``geo_features`` the query token and the head also see
    :func:`geometric_features` (plane and quadric fits, detached); with
    ``geo_skip`` a linear skip from them, initialised to the quadric-fit distance,
    is added before the (sharp, ``out_beta``) Softplus, so the network starts as
    the geometric estimator and learns where and how much to correct it.
    The attention keys and values are folded into the pooled vector
    (``s_i = (W_k^T W_q t) . h_i``, ``v = W_v sum_i a_i h_i``), so they cost O(w) per
    point instead of O(w^2).
    """

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or ModelConfig()
        w = cfg.width
        if cfg.n_sorted > cfg.k:
            raise ValueError(f"n_sorted ({cfg.n_sorted}) must be <= k ({cfg.k})")
        self.act = nn.ReLU()
        self.point1 = nn.Linear(7, w)
        self.point2 = nn.Linear(w, w)
        self.point3 = nn.Linear(w, w)
        self.point3_global = nn.Linear(w, w, bias=False)
        self.n_geo = N_GEO if cfg.geo_features else 0
        self.query1 = nn.Linear(3 + w + self.n_geo, w)
        self.query2 = nn.Linear(w, w)
        self.att_q = nn.Linear(w, w)
        self.att_k = nn.Linear(w, w, bias=False)  # a key bias would cancel in the softmax
        self.att_v = nn.Linear(w, w)
        self.head = nn.Sequential(
            nn.Linear(3 * w + cfg.n_sorted + self.n_geo, cfg.head),
            nn.ReLU(),
            nn.Linear(cfg.head, cfg.head // 2),
            nn.ReLU(),
            nn.Linear(cfg.head // 2, 1),
        )
        if cfg.geo_skip and not cfg.geo_features:
            raise ValueError("geo_skip needs geo_features")
        self.skip = nn.Linear(N_GEO, 1) if cfg.geo_skip else None
        if self.skip is not None:  # start from the quadric-fit distance, learn the correction
            with torch.no_grad():
                self.skip.weight.zero_()
                self.skip.weight[0, QUADRIC_FEATURE] = 1.0
                self.skip.bias.zero_()
                self.head[-1].weight.mul_(0.1)
                self.head[-1].bias.zero_()
        self.out = nn.Softplus(beta=cfg.out_beta)

    def forward(self, qn: Tensor, pn: Tensor, weights: Tensor | None = None) -> Tensor:
        """UDF in normalised units.

        Parameters
        ----------
        qn : (b, 3) float
            Normalised queries (see :func:`normalise_patches`).
        pn : (b, k, 3) float
            Normalised patch points.
        weights : (b, s) float, optional
            ``pn`` is a weighted set (see :func:`normalise_patches`): the value is the
            one of the K-slot patch it expands to. Max pools see each point once
            whatever its weight, the attention weighs a point by its copies, and
            the sorted distances and the fits count the copies.

        Returns
        -------
        (b,) float
        """
        act = self.act
        relu_ = torch.relu_  # in place: the activations are memory-bound on CPU
        vec = pn - qn[:, None, :]
        dist = vec.norm(dim=-1)  # (b, k)
        x = torch.cat([pn, vec, dist[..., None]], dim=-1)
        h = relu_(self.point1(x))
        h = relu_(self.point2(h))
        g = h.amax(dim=1)
        h = self.point3(h)
        h += self.point3_global(g)[:, None, :]
        h = relu_(h)
        g = h.amax(dim=1)  # (b, w)
        geo = [geometric_features(qn, pn, weights=weights)] if self.n_geo else []
        t = act(self.query1(torch.cat([qn, g, *geo], dim=-1)))
        t = act(self.query2(t))
        key = self.att_q(t) @ self.att_k.weight  # (b, w): W_k^T W_q t
        scores = torch.bmm(h, key[:, :, None])[..., 0] / math.sqrt(h.shape[-1])
        if weights is not None:  # softmax over the copies: exp(s + log m)
            scores = scores + torch.log(weights)
        att = torch.softmax(scores, dim=1)
        pooled = torch.bmm(att[:, None, :], h)[:, 0]
        a = self.att_v(pooled)
        near = sorted_nearest(dist, self.config.n_sorted, weights)
        z = self.head(torch.cat([a, g, t, near, *geo], dim=-1))
        if self.skip is not None:
            z = z + self.skip(geo[0])
        return self.out(z[:, 0])


def count_params(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def flops_per_query(config: ModelConfig, slots: float | None = None) -> int:
    """Multiply-adds x 2 of one forward pass (linear layers and attention; activations ignored).

    Counted from the layer shapes of :class:`LocalUDFNet`, so it stays right when
    the config changes. ``slots``: point slots the per-point part runs on (a
    weighted set's, on average; default K, the K-slot patch).
    """
    w, k, ns, hd = config.width, config.k, config.n_sorted, config.head
    k = k if slots is None else slots
    ng = N_GEO if config.geo_features else 0
    per_point = 7 * w + w * w + w * w + 2 * w  # three layers + score and weighted sum
    if ng:
        per_point += 9 + 12 + 36 + 12  # covariances, quadric normal equations and residual
    per_patch = (
        w * w  # point3_global
        + (3 + w + ng) * w
        + w * w  # query MLP
        + 2 * w * w  # att_q, folded att_k
        + w * w  # att_v
        + (3 * w + ns + ng) * hd
        + hd * (hd // 2)
        + hd // 2
        + (ng if config.geo_skip else 0)
    )
    return int(round(2 * (k * per_point + per_patch)))


class FusedUDF:
    """Inference-only evaluation of a :class:`LocalUDFNet`, world units in and out.

    Computes the same function as ``normalise_patches`` + ``LocalUDFNet.forward``
    + scaling back (checked against it in ``tests/pipeline/udf/test_fused.py``),
    arranged for the CPU:

    * the per-point MLP, which is ~94 % of the FLOPs, runs over blocks of ``block``
      patches, so its (block * K, width) activations stay in cache (one chunk of
      8192 patches makes 268 MB tensors: every bias copy, ReLU and max-pool was a
      trip to memory and the matmuls ran at a third of the floor);
    * linear maps that meet without a non-linearity are multiplied out once:
      ``att_k``/``att_q`` and the 1/sqrt(w) scale into one (w, w) map, ``att_v``
      into the head's first layer;
    * with ``dtype=torch.bfloat16`` the per-point layers 2-3 and the attention
      products run in bfloat16 (AMX/AVX512-BF16 units), accumulating in fp32; the
      normalisation, the first layer (on coordinates), the geometric fits, the
      query token and the head stay fp32.

    The weights are copied at construction: rebuild it after changing the model.
    """

    def __init__(self, model: LocalUDFNet, *, dtype: torch.dtype = torch.float32, block: int = 32):
        if block < 1:
            raise ValueError(f"block must be >= 1, got {block}")
        self.model = model
        self.dtype = dtype
        self.block = block
        self.k = model.config.k
        self.n_sorted = model.config.n_sorted
        with torch.no_grad():
            w = model.config.width
            mlp = dtype

            def t(x: Tensor, dt: torch.dtype = torch.float32) -> Tensor:
                return x.detach().to(dt).t().contiguous()

            # the first layer stays fp32 (its inputs are coordinates: bf16 would round
            # them to 1/256 of the patch size, and it is 4 % of the FLOPs)
            self.w1 = model.point1.weight.detach().float().contiguous()  # (out, in)
            self.b1 = model.point1.bias.detach().float()
            self.w2 = model.point2.weight.detach().to(mlp).contiguous()
            self.b2 = model.point2.bias.detach().to(mlp)
            self.w3t, self.b3 = t(model.point3.weight, mlp), model.point3.bias.detach().float()
            self.w3g = t(model.point3_global.weight)
            self.q1w, self.q1b = t(model.query1.weight), model.query1.bias.detach().float()
            self.q2w, self.q2b = t(model.query2.weight), model.query2.bias.detach().float()
            wk = model.att_k.weight.detach().float()
            s = 1.0 / math.sqrt(w)
            self.kw = (model.att_q.weight.detach().float().t() @ wk * s).contiguous()
            self.kb = model.att_q.bias.detach().float() @ wk * s
            h1 = model.head[0]
            hw = h1.weight.detach().float()
            wv, bv = model.att_v.weight.detach().float(), model.att_v.bias.detach().float()
            self.h1w = torch.cat([hw[:, :w] @ wv, hw[:, w:]], dim=1).t().contiguous()
            self.h1b = h1.bias.detach().float() + hw[:, :w] @ bv
            self.h2w, self.h2b = t(model.head[2].weight), model.head[2].bias.detach().float()
            self.h3w, self.h3b = t(model.head[4].weight), model.head[4].bias.detach().float()
            skip = model.skip
            self.skw = None if skip is None else t(skip.weight)
            self.skb = None if skip is None else skip.bias.detach().float()
            self.beta = float(model.out.beta)
            self.threshold = float(model.out.threshold)

    def __call__(self, queries: Tensor, patches: Tensor, weights: Tensor | None = None) -> Tensor:
        """UDF in world units (:meth:`evaluate` without the slot count)."""
        return self.evaluate(queries, patches, weights)[0]

    def evaluate(
        self, queries: Tensor, patches: Tensor, weights: Tensor | None = None
    ) -> tuple[Tensor, int]:
        """UDF in world units, and the point slots the per-point MLP ran on.

        Parameters
        ----------
        queries : (b, 3) float32
        patches : (b, k, 3) float32
        weights : (b, s) float32, optional
            ``patches`` is a weighted set of s <= K slots (see
            :func:`normalise_patches`; weight-0 slots at the end of a row). The
            per-point MLP then runs on each row's used slots only, in blocks of
            rows of similar size: a patch of 20 points padded with 108 copies
            of its centroid costs 21 slots instead of 128.

        Returns
        -------
        udf : (b,) float32
        slots : int
            b x K for K-slot patches; for weighted sets the blocks' widths x rows.
        """
        b, k, _ = patches.shape
        qn, pn, scale = normalise_patches(queries, patches, weights=weights)
        vec = pn - qn[:, None, :]
        dist = vec.norm(dim=-1)
        x = torch.cat([pn, vec, dist[..., None]], dim=-1)
        near = sorted_nearest(dist, self.n_sorted, weights)
        geo = geometric_features(qn, pn, weights=weights) if self.model.n_geo else qn[:, :0]
        tok = torch.empty(b, 3 * self.w1.shape[0], dtype=torch.float32, device=queries.device)
        pooled, g_out, t_out = tok.chunk(3, dim=1)
        slots = b * k
        if weights is None:
            flat = x.view(b * k, 7)
            for s0 in range(0, b, self.block):
                s1 = min(s0 + self.block, b)
                self._block(
                    flat[s0 * k : s1 * k], None, qn[s0:s1], geo[s0:s1],
                    pooled[s0:s1], g_out[s0:s1], t_out[s0:s1],
                )  # fmt: skip
        else:
            slots = self._sets(x, weights, qn, geo, pooled, g_out, t_out)
        z = torch.relu_(torch.addmm(self.h1b, torch.cat([tok, near, geo], dim=1), self.h1w))
        z = torch.relu_(torch.addmm(self.h2b, z, self.h2w))
        z = torch.addmm(self.h3b, z, self.h3w)
        if self.skw is not None:
            z = torch.addmm(z, geo, self.skw).add_(self.skb)
        return torch.nn.functional.softplus(z[:, 0], self.beta, self.threshold) * scale, slots

    def _sets(
        self,
        x: Tensor,
        weights: Tensor,
        qn: Tensor,
        geo: Tensor,
        pooled: Tensor,
        g_out: Tensor,
        t_out: Tensor,
    ) -> int:
        """The per-point part of weighted sets: rows grouped by used slots (rounded up
        to 8), each block of about ``block`` x K point rows cut to that width."""
        b, s, _ = x.shape
        used = weights > 0
        size = torch.where(used, torch.arange(1, s + 1, device=x.device), 0).amax(dim=1)
        # widths rounded up to a multiple of 8 slots: few distinct block shapes
        width = ((size.clamp_min(1) + 7) // 8 * 8).clamp_max(s)
        order = torch.argsort(width, stable=True)
        widths, counts = torch.unique_consecutive(width[order], return_counts=True)
        logw = torch.log(weights)
        rows = self.block * self.k  # point rows per block, as in the K-slot path
        start = 0
        for wd, n in zip(widths.tolist(), counts.tolist(), strict=True):
            per = max(1, rows // wd)
            for s0 in range(start, start + n, per):
                idx = order[s0 : min(s0 + per, start + n)]
                out = [x.new_empty(len(idx), pooled.shape[1]) for _ in range(3)]
                self._block(x[idx, :wd].reshape(-1, 7), logw[idx, :wd], qn[idx], geo[idx], *out)
                pooled[idx], g_out[idx], t_out[idx] = out
            start += n
        return int((widths * counts).sum())

    def _block(
        self,
        x: Tensor,
        logw: Tensor | None,
        qn: Tensor,
        geo: Tensor,
        pooled: Tensor,
        g_out: Tensor,
        t_out: Tensor,
    ) -> None:
        s = qn.shape[0]
        h = _linear_relu(x, self.w1, self.b1).to(self.dtype)
        h = _linear_relu(h, self.w2, self.b2)
        g = _amax_nonneg(h.view(s, -1, h.shape[1])).float()
        c3 = torch.addmm(self.b3, g, self.w3g).to(self.dtype)
        h = torch.mm(h, self.w3t).view(s, -1, h.shape[1]).add_(c3[:, None, :]).relu_()
        g = _amax_nonneg(h).float()
        t = torch.relu_(torch.addmm(self.q1b, torch.cat([qn, g, geo], dim=1), self.q1w))
        t = torch.relu_(torch.addmm(self.q2b, t, self.q2w))
        key = torch.addmm(self.kb, t, self.kw).to(self.dtype)
        scores = torch.bmm(h, key[:, :, None])[..., 0].float()
        if logw is not None:  # softmax over the copies of each point
            scores = scores.add_(logw)
        att = torch.softmax(scores, dim=1)
        pooled.copy_(torch.bmm(att.to(self.dtype)[:, None, :], h)[:, 0])
        g_out.copy_(g)
        t_out.copy_(t)


_INT_VIEW = {torch.float32: torch.int32, torch.bfloat16: torch.int16}
_LINEAR_POINTWISE = getattr(torch.ops.mkldnn, "_linear_pointwise", None)


def _amax_nonneg(h: Tensor) -> Tensor:
    """``h.amax(1)`` of a non-negative (post-ReLU) tensor, through its bit pattern: the
    integer order of non-negative IEEE floats is their order, and the integer
    reduction is vectorised where the bfloat16 one is not."""
    it = _INT_VIEW.get(h.dtype)
    if it is None or h.device.type != "cpu":
        return h.amax(1)
    return h.view(it).amax(1).view(h.dtype)


def _linear_relu(x: Tensor, w: Tensor, b: Tensor) -> Tensor:
    """``relu(x @ w.T + b)`` (w is (out, in)): one oneDNN kernel on CPU where torch has it."""
    if _LINEAR_POINTWISE is not None and x.device.type == "cpu":
        return _LINEAR_POINTWISE(x, w, b, "relu", [], "")
    return torch.relu_(torch.addmm(b, x, w.t()))
