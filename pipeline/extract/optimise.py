"""Shrinking the double cover onto the UDF's zero set (VectorAdam on vertex positions)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from pipeline.extract.topology import face_edges


class Field(Protocol):
    """What the optimiser needs from a UDF: value and gradient in grid-index units."""

    def linear(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...

    def cubic(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...


@dataclass(frozen=True)
class ShrinkSchedule:
    """Knobs of the shrinking stage, in grid-index units (h = 1).

    The energy is mean UDF at vertices + mean UDF at face centroids (from
    ``centroids_from``) + ``laplacian`` * mean(w_v |L x_v|^2), with L the
    uniform Laplacian and w_v = sqrt(max A / A_v) (small triangles are smoothed
    more). Steps are VectorAdam's (one second moment per vertex, so a vertex
    moves along its gradient direction, not per coordinate), with a linear
    warm-up to ``lr`` and a cosine decay to ``lr * final_lr``. The cheap
    trilinear field moves the cover most of the way; the cubic B-spline of d^2
    takes over at ``cubic_from`` for accuracy. A last stage of
    ``normal_iterations`` drops the Laplacian and penalises tangential motion of
    the face centroids, so faces settle along their normals only.
    """

    iterations: int = 100
    warmup: int = 10
    lr: float = 0.1
    final_lr: float = 0.02
    laplacian: float = 8.6
    cubic_from: int = 70
    centroids_from: int = 70
    normal_iterations: int = 20
    normal_lr: float = 0.01
    normal_weight: float = 0.5
    beta1: float = 0.9
    beta2: float = 0.99

    def __post_init__(self) -> None:
        for name in ("iterations", "warmup", "cubic_from", "centroids_from", "normal_iterations"):
            if getattr(self, name) < 0:
                raise ValueError(f"ShrinkSchedule.{name} must be >= 0, got {getattr(self, name)}")
        if self.lr <= 0 or self.normal_lr < 0:
            raise ValueError("ShrinkSchedule learning rates must be positive")


def shrink_cover(
    vertices: np.ndarray,
    faces: np.ndarray,
    field: Field,
    *,
    schedule: ShrinkSchedule | None = None,
    device: torch.device,
    progress: Callable[[float], None] | None = None,
) -> np.ndarray:
    """Move the cover's vertices onto the zero set of ``field``.

    Parameters
    ----------
    vertices : (v, 3) float
        Cover vertices in grid-index coordinates.
    faces : (f, 3) int
    field : Field
        Gives (u, grad u) for (m, 3) float32 tensors of index coordinates.
    schedule : ShrinkSchedule, optional
    device : torch.device
    progress : callable, optional
        Called with the fraction done (0..1); may raise to abort.

    Returns
    -------
    (v, 3) float64
        Optimised positions, grid-index coordinates.
    """
    s = schedule or ShrinkSchedule()
    nv, nf = len(vertices), len(faces)
    x = torch.as_tensor(vertices, dtype=torch.float32, device=device).clone()
    fc = torch.as_tensor(faces, dtype=torch.int64, device=device)
    edges, _, _ = face_edges(faces)
    src = torch.as_tensor(np.r_[edges[:, 0], edges[:, 1]], device=device)
    dst = torch.as_tensor(np.r_[edges[:, 1], edges[:, 0]], device=device)
    deg = torch.zeros(nv, device=device).index_add_(0, src, torch.ones(len(src), device=device))
    inv_deg = 1.0 / deg.clamp(min=1)[:, None]
    flat_faces = fc.reshape(-1)
    w = _laplacian_weights(x, fc)[:, None]
    ratio = nv / (3.0 * nf)  # gradients are scaled by V (Adam is scale-free)

    def neighbour_mean(z: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(z).index_add_(0, src, z[dst]) * inv_deg

    def scatter_faces(gf: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(x).index_add_(0, flat_faces, gf.repeat_interleave(3, dim=0))

    m1 = torch.zeros_like(x)
    m2 = torch.zeros(nv, 1, device=device)
    total = s.iterations + s.normal_iterations
    step = 0

    def adam(g: torch.Tensor, lr: float) -> None:
        nonlocal step
        step += 1
        m1.mul_(s.beta1).add_(g, alpha=1 - s.beta1)
        m2.mul_(s.beta2).add_((g * g).sum(1, keepdim=True), alpha=1 - s.beta2)
        mh = m1 / (1 - s.beta1**step)
        vh = m2 / (1 - s.beta2**step)
        x.sub_(lr * mh / (vh.sqrt() + 1e-12))

    for it in range(s.iterations):
        evaluate = field.cubic if it >= s.cubic_from else field.linear
        _, g = evaluate(x)
        if it >= s.centroids_from:
            _, gc = evaluate(x[fc].mean(1))
            g = g + ratio * scatter_faces(gc)
        lx = x - neighbour_mean(x)
        y = w * lx
        g = g + (2.0 * s.laplacian) * (y - neighbour_mean(y))
        adam(g, _lr(it, s))
        if progress is not None:
            progress((it + 1) / total)

    if s.normal_iterations:
        c0 = x[fc].mean(1)
        e1 = x[fc[:, 1]] - x[fc[:, 0]]
        e2 = x[fc[:, 2]] - x[fc[:, 0]]
        n0 = torch.nn.functional.normalize(torch.linalg.cross(e1, e2), dim=1, eps=1e-12)
        # fresh moments: the Laplacian's gradients no longer apply
        m1.zero_()
        m2.zero_()
        step = 0
        for it in range(s.normal_iterations):
            _, g = field.cubic(x)
            c = x[fc].mean(1)
            _, gc = field.cubic(c)
            t = torch.linalg.cross(c - c0, n0)
            tn = t.norm(dim=1, keepdim=True).clamp(min=1e-9)
            gt = torch.linalg.cross(n0, t) / tn
            g = g + ratio * scatter_faces(gc + s.normal_weight * gt)
            lr = s.normal_lr * 0.5 * (1 + math.cos(math.pi * it / s.normal_iterations))
            adam(g, lr)
            if progress is not None:
                progress((s.iterations + it + 1) / total)
    return x.double().cpu().numpy()


def _lr(it: int, s: ShrinkSchedule) -> float:
    """Linear warm-up, then cosine decay from ``lr`` to ``lr * final_lr``."""
    if it < s.warmup:
        return s.lr * (it + 1) / s.warmup
    span = max(s.iterations - s.warmup, 1)
    cos = 0.5 * (1 + math.cos(math.pi * (it - s.warmup) / span))
    return s.lr * (s.final_lr + (1 - s.final_lr) * cos)


def _laplacian_weights(x: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """w_v = sqrt(max A / A_v), A_v a third of the area of v's faces, capped at 100."""
    e1 = x[faces[:, 1]] - x[faces[:, 0]]
    e2 = x[faces[:, 2]] - x[faces[:, 0]]
    area = 0.5 * torch.linalg.cross(e1, e2).norm(dim=1)
    av = torch.zeros(len(x), device=x.device).index_add_(
        0, faces.reshape(-1), (area / 3).repeat_interleave(3)
    )
    av = av.clamp(min=1e-6)
    return torch.sqrt(av.max() / av).clamp(max=100.0)
