"""The local-patch UDF network: query-to-points attention over a PointNet-style patch encoding."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .config import ModelConfig


def normalise_patches(
    queries: Tensor, patches: Tensor, *, eps: float = 1e-12
) -> tuple[Tensor, Tensor, Tensor]:
    """Centre and scale each patch as LoSF does, independently of every other patch.

    The centroid is taken over ``{q} + points`` and the scale is the largest distance
    of any of them to it, so the network sees patches of unit size whatever the
    world radius; the UDF it predicts is multiplied back by ``scale``.

    Parameters
    ----------
    queries : (m, 3) float
    patches : (m, k, 3) float

    Returns
    -------
    qn : (m, 3) float
    pn : (m, k, 3) float
    scale : (m,) float
    """
    allp = torch.cat([queries[:, None, :], patches], dim=1)
    centre = allp.mean(dim=1, keepdim=True)
    scale = (allp - centre).norm(dim=-1).amax(dim=1).clamp_min(eps)
    inv = (1.0 / scale)[:, None, None]
    return (queries[:, None, :] - centre)[:, 0] * inv[:, 0], (patches - centre) * inv, scale


N_GEO = 12  # geometric features per patch (see geometric_features)
QUADRIC_FEATURE = 9  # index of the quadric-fit distance among them


@torch.no_grad()
def geometric_features(qn: Tensor, pn: Tensor, *, local_sigma: float = 0.3) -> Tensor:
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

    Returns
    -------
    (b, 12) float
    """
    with torch.autocast(pn.device.type, enabled=False):  # eigh and solve need fp32
        dt = torch.float64 if pn.dtype == torch.float64 else torch.float32
        return _geometric_features(qn.to(dt), pn.to(dt), local_sigma)


def _geometric_features(qn: Tensor, pn: Tensor, local_sigma: float) -> Tensor:
    eps = 1e-12
    b, k, _ = pn.shape
    c = pn.mean(dim=1)
    x = pn - c[:, None, :]
    cov = torch.einsum("bki,bkj->bij", x, x) / k
    ev, vec = torch.linalg.eigh(cov)  # ascending; column 0 = normal
    n = vec[..., 0]
    dq = qn - c
    hq = (dq * n).sum(-1)
    tang = (dq - hq[:, None] * n).norm(dim=-1)
    lam = ev.clamp_min(0)
    ratios = lam / (lam.sum(-1, keepdim=True) + eps)
    d2 = ((pn - qn[:, None, :]) ** 2).sum(-1)
    w = torch.exp(-d2 / (2 * local_sigma**2))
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
    ata = torch.einsum("bki,bkj->bij", a, a) + 1e-5 * torch.eye(6, dtype=pn.dtype, device=pn.device)
    coef = torch.linalg.solve(ata, torch.einsum("bki,bk->bi", a, h)[..., None])[..., 0]
    resid = (torch.einsum("bki,bi->bk", a, coef) - h).abs().mean(1)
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

    def forward(self, qn: Tensor, pn: Tensor) -> Tensor:
        """UDF in normalised units.

        Parameters
        ----------
        qn : (b, 3) float
            Normalised queries (see :func:`normalise_patches`).
        pn : (b, k, 3) float
            Normalised patch points.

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
        geo = [geometric_features(qn, pn)] if self.n_geo else []
        t = act(self.query1(torch.cat([qn, g, *geo], dim=-1)))
        t = act(self.query2(t))
        key = self.att_q(t) @ self.att_k.weight  # (b, w): W_k^T W_q t
        scores = torch.bmm(h, key[:, :, None])[..., 0] / math.sqrt(h.shape[-1])
        att = torch.softmax(scores, dim=1)
        pooled = torch.bmm(att[:, None, :], h)[:, 0]
        a = self.att_v(pooled)
        near = torch.topk(dist, self.config.n_sorted, dim=1, largest=False, sorted=True).values
        z = self.head(torch.cat([a, g, t, near, *geo], dim=-1))
        if self.skip is not None:
            z = z + self.skip(geo[0])
        return self.out(z[:, 0])


def count_params(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def flops_per_query(config: ModelConfig) -> int:
    """Multiply-adds x 2 of one forward pass (linear layers and attention; activations ignored).

    Counted from the layer shapes of :class:`LocalUDFNet`, so it stays right when
    the config changes.
    """
    w, k, ns, hd = config.width, config.k, config.n_sorted, config.head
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
    return 2 * (k * per_point + per_patch)
