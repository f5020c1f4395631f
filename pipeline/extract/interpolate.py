"""Smooth interpolation of a UDF grid (value and gradient) on torch, in grid-index units.

Trilinear interpolation of |d| cannot put a minimum inside a cell: the
zero set it defines sits on the grid sites, a tenth of a cell or more away from
the true surface. The square d^2 is smooth across the surface (locally a
quadratic), so a cubic B-spline of d^2 reproduces it almost exactly and
sqrt(spline) is accurate to a few thousandths of a cell. Both interpolants are
written as explicit gathers with analytic gradients (no autograd), which is
several times faster than ``grid_sample`` + autograd on a CPU.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import ndimage

# padding (in sites) around the stored block so 4x4x4 stencils never leave it
_PAD = 2
# floor added under the square root: keeps sqrt(d^2) differentiable at the surface
_EPS2 = 1e-6


class GridField:
    """UDF on a grid block, evaluated by cubic B-spline of d^2 or trilinear |d|.

    Parameters
    ----------
    udf : (a, b, c) float
        UDF values in grid-index units (world distance / h) on the sites of a
        block of the full grid; far values must already be capped.
    origin : (3,) int
        Index of the block's site (0, 0, 0) in the full grid.
    device : torch.device
        Where the coefficients live and the evaluation runs.

    Notes
    -----
    Points are given in full-grid index coordinates; they are clamped to the
    block. Both ``cubic`` and ``linear`` return ``(u, grad u)`` as float32.
    """

    def __init__(self, udf: np.ndarray, origin: np.ndarray, *, device: torch.device):
        udf = np.asarray(udf, dtype=np.float64)
        self.device = device
        self.origin = torch.as_tensor(np.asarray(origin, dtype=np.float32), device=device)
        padded = np.pad(udf, _PAD, mode="edge")
        self.shape = padded.shape
        # linear: |d| itself; cubic: B-spline coefficients of d^2 (interpolating)
        self._lin = torch.as_tensor(padded.astype(np.float32).ravel(), device=device)
        coef = ndimage.spline_filter(padded * padded, order=3, mode="mirror", output=np.float64)
        self._cub = torch.as_tensor(coef.astype(np.float32).ravel(), device=device)
        a, b, c = self.shape
        self._strides = torch.tensor([b * c, c, 1], dtype=torch.int64, device=device)
        o = torch.arange(4, device=device)
        self._off64 = (o[:, None, None] * b * c + o[None, :, None] * c + o[None, None, :]).reshape(
            -1
        )
        o2 = torch.arange(2, device=device)
        self._off8 = (
            o2[:, None, None] * b * c + o2[None, :, None] * c + o2[None, None, :]
        ).reshape(-1)
        hi = torch.tensor(self.shape, dtype=torch.float32, device=device) - 1.0
        self._lo = torch.full((3,), float(_PAD), device=device)
        self._hi = hi - _PAD

    def _local(self, x: torch.Tensor) -> torch.Tensor:
        p = x - self.origin + _PAD
        return torch.minimum(torch.maximum(p, self._lo), self._hi)

    def linear(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Trilinear |d| and its gradient at ``x`` (m, 3): cheap, a tenth of a cell off."""
        p = self._local(x)
        f = torch.clamp(torch.floor(p), max=self._hi - 1)
        t = p - f
        base = (f.long() * self._strides).sum(1)
        v = self._lin[base[:, None] + self._off8].view(-1, 2, 2, 2)
        tx, ty, tz = t[:, 0, None], t[:, 1, None], t[:, 2, None]
        wz = torch.cat([1 - tz, tz], 1)
        vz = (v * wz[:, None, None, :]).sum(-1)  # (m, 2, 2)
        dz = v[..., 1] - v[..., 0]
        wy = torch.cat([1 - ty, ty], 1)
        vyz = (vz * wy[:, None, :]).sum(-1)  # (m, 2)
        dy = vz[:, :, 1] - vz[:, :, 0]
        dzy = (dz * wy[:, None, :]).sum(-1)
        wx = torch.cat([1 - tx, tx], 1)
        u = (vyz * wx).sum(-1)
        g = torch.stack([vyz[:, 1] - vyz[:, 0], (dy * wx).sum(-1), (dzy * wx).sum(-1)], 1)
        return u, g

    def cubic(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """sqrt of the cubic B-spline of d^2 and its gradient at ``x`` (m, 3)."""
        p = self._local(x)
        f = torch.floor(p)
        t = p - f
        base = ((f.long() - 1) * self._strides).sum(1)
        c = self._cub[base[:, None] + self._off64].view(-1, 4, 4, 4)
        w, dw = _bspline_weights(t)  # (m, 3, 4) each
        wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
        dwx, dwy, dwz = dw[:, 0], dw[:, 1], dw[:, 2]
        cz = torch.einsum("mabc,mc->mab", c, wz)
        dcz = torch.einsum("mabc,mc->mab", c, dwz)
        cyz = torch.einsum("mab,mb->ma", cz, wy)
        cdy = torch.einsum("mab,mb->ma", cz, dwy)
        cdz = torch.einsum("mab,mb->ma", dcz, wy)
        s = (cyz * wx).sum(-1)
        gs = torch.stack([(cyz * dwx).sum(-1), (cdy * wx).sum(-1), (cdz * wx).sum(-1)], 1)
        u = torch.sqrt(torch.clamp(s, min=0.0) + _EPS2)
        return u, gs / (2.0 * u[:, None])


def _bspline_weights(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Uniform cubic B-spline weights and their derivatives for offsets t in [0, 1)."""
    t2 = t * t
    t3 = t2 * t
    s = 1.0 - t
    w = torch.stack(
        [s * s * s / 6, (3 * t3 - 6 * t2 + 4) / 6, (-3 * t3 + 3 * t2 + 3 * t + 1) / 6, t3 / 6], -1
    )
    dw = torch.stack([-0.5 * s * s, 1.5 * t2 - 2 * t, -1.5 * t2 + t + 0.5, 0.5 * t2], -1)
    return w, dw
