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
        self.query1 = nn.Linear(3 + w, w)
        self.query2 = nn.Linear(w, w)
        self.att_q = nn.Linear(w, w)
        self.att_k = nn.Linear(w, w, bias=False)  # a key bias would cancel in the softmax
        self.att_v = nn.Linear(w, w)
        self.head = nn.Sequential(
            nn.Linear(3 * w + cfg.n_sorted, cfg.head),
            nn.ReLU(),
            nn.Linear(cfg.head, cfg.head // 2),
            nn.ReLU(),
            nn.Linear(cfg.head // 2, 1),
        )
        self.out = nn.Softplus()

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
        vec = pn - qn[:, None, :]
        dist = vec.norm(dim=-1)  # (b, k)
        x = torch.cat([pn, vec, dist[..., None]], dim=-1)
        h = act(self.point1(x))
        h = act(self.point2(h))
        g = h.amax(dim=1)
        h = act(self.point3(h) + self.point3_global(g)[:, None, :])
        g = h.amax(dim=1)  # (b, w)
        t = act(self.query1(torch.cat([qn, g], dim=-1)))
        t = act(self.query2(t))
        key = self.att_q(t) @ self.att_k.weight  # (b, w): W_k^T W_q t
        scores = torch.einsum("bkw,bw->bk", h, key) / math.sqrt(h.shape[-1])
        att = torch.softmax(scores, dim=1)
        pooled = torch.einsum("bk,bkw->bw", att, h)
        a = self.att_v(pooled)
        near = torch.topk(dist, self.config.n_sorted, dim=1, largest=False, sorted=True).values
        z = self.head(torch.cat([a, g, t, near], dim=-1))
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
    per_point = 7 * w + w * w + w * w + 2 * w  # three layers + score and weighted sum
    per_patch = (
        w * w  # point3_global
        + (3 + w) * w
        + w * w  # query MLP
        + 2 * w * w  # att_q, folded att_k
        + w * w  # att_v
        + (3 * w + ns) * hd
        + hd * (hd // 2)
        + hd // 2
    )
    return 2 * (k * per_point + per_patch)
