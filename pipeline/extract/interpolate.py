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

    def __init__(
        self,
        udf: np.ndarray,
        origin: np.ndarray,
        *,
        device: torch.device,
        kind: str = "catmull-rom",
    ):
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {sorted(KINDS)}, got {kind!r}")
        self.kind = kind
        udf = np.asarray(udf, dtype=np.float32)
        self.device = device
        self.origin = torch.as_tensor(np.asarray(origin, dtype=np.float32), device=device)
        padded = np.pad(udf, _PAD, mode="edge")
        self.shape = padded.shape
        #: the padded |d| block and its origin as numpy, for the compiled CPU
        #: shrink (:mod:`pipeline.extract.shrink_kernels`), which clamps as ``linear``
        self.table = padded
        self.pad = _PAD
        self.origin_index = np.asarray(origin, dtype=np.float64)
        # linear: |d| itself; cubic: B-spline coefficients of d^2 (interpolating)
        self._lin = torch.as_tensor(padded.ravel(), device=device)
        sq = padded * padded
        if kind == "bspline":
            sq = ndimage.spline_filter(sq.astype(np.float64), order=3, mode="mirror")
        sq = sq.astype(np.float32, copy=False)
        self.table_sq = sq  # the cubic's coefficients as numpy (the compiled projection)
        self._cub = torch.as_tensor(sq.ravel(), device=device)
        a, b, c = self.shape
        self._strides = torch.tensor([b * c, c, 1], dtype=torch.int64, device=device)
        # a stencil is 16 (cubic) or 4 (linear) runs of 4 or 2 sites contiguous
        # along z: the tables are also viewed as overlapping runs, so a gather
        # moves a run per index (a quarter or half of the indices to build)
        o = torch.arange(4, device=device)
        self._off64 = (o[:, None] * b * c + o[None, :] * c).reshape(-1)
        o2 = torch.arange(2, device=device)
        self._off8 = (o2[:, None] * b * c + o2[None, :] * c).reshape(-1)
        self._lin_runs = self._lin.as_strided((self._lin.numel() - 1, 2), (1, 1))
        self._cub_runs = self._cub.as_strided((self._cub.numel() - 3, 4), (1, 1))
        self._cache: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        hi = torch.tensor(self.shape, dtype=torch.float32, device=device) - 1.0
        self._lo = torch.full((3,), float(_PAD), device=device)
        self._hi = hi - _PAD

    def _gather(
        self, table: torch.Tensor, offsets: torch.Tensor, base: torch.Tensor, slot: str | None
    ) -> torch.Tensor:
        """Stencil values (m, len(offsets), run); with ``slot``, re-gathered only where the cell changed.

        Vertices cross cell borders rarely once the cover has moved in, so
        keeping each point's stencil from the previous call saves most gathers.
        """
        cached = self._cache.get(slot) if slot is not None else None
        if cached is None or cached[1].shape != (len(base), len(offsets), table.shape[1]):
            vals = table[base[:, None] + offsets]
            if slot is not None:
                self._cache[slot] = (base.clone(), vals)
            return vals
        key, vals = cached
        changed = torch.nonzero(key != base).squeeze(1)
        if len(changed):
            b = base[changed]
            vals[changed] = table[b[:, None] + offsets]
            key[changed] = b
        return vals

    def _local(self, x: torch.Tensor) -> torch.Tensor:
        p = x - self.origin + _PAD
        return torch.minimum(torch.maximum(p, self._lo), self._hi)

    def linear(
        self, x: torch.Tensor, *, slot: str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Trilinear |d| and its gradient at ``x`` (m, 3): cheap, a tenth of a cell off.

        ``slot`` names a point set that is evaluated again and again (the
        vertices), so that its stencils are cached between calls.
        """
        p = self._local(x)
        f = torch.floor(p)
        t = p - f
        base = (f.long() * self._strides).sum(1)
        v = self._gather(self._lin_runs, self._off8, base, slot).view(-1, 4, 2)
        tx, ty, tz = t[:, 0], t[:, 1:2], t[:, 2:3]
        # the four (x, y) edges of the cell along z, ordered x0y0, x0y1, x1y0, x1y1:
        # value and d/dz there, then along y (at x0, x1), then along x; no stacking
        v0, v1 = v[..., 0], v[..., 1]
        vz = torch.lerp(v0, v1, tz)
        dz = v1 - v0
        a = torch.lerp(vz[:, 0::2], vz[:, 1::2], ty)  # value at x0, x1
        az = torch.lerp(dz[:, 0::2], dz[:, 1::2], ty)  # d/dz at x0, x1
        ay = vz[:, 1::2] - vz[:, 0::2]  # d/dy at x0, x1 (of the z-lerped values)
        u = torch.lerp(a[:, 0], a[:, 1], tx)
        g = torch.empty(len(u), 3, dtype=u.dtype, device=u.device)
        g[:, 0] = a[:, 1] - a[:, 0]
        g[:, 1] = torch.lerp(ay[:, 0], ay[:, 1], tx)
        g[:, 2] = torch.lerp(az[:, 0], az[:, 1], tx)
        return u, g

    def cubic(
        self, x: torch.Tensor, *, slot: str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """sqrt of the cubic interpolant of d^2 and its gradient at ``x`` (m, 3)."""
        p = self._local(x)
        f = torch.floor(p)
        t = p - f
        base = ((f.long() - 1) * self._strides).sum(1)
        c = self._gather(self._cub_runs, self._off64, base, slot).view(-1, 4, 4, 4)
        w, dw = KINDS[self.kind](t)  # (m, 3, 4) each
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


def _catmull_rom_weights(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Catmull-Rom (Keys a = -1/2) weights and derivatives for offsets t in [0, 1).

    Interpolating, local (no prefilter) and exact for quadratics: d^2 of a
    plane is reproduced exactly from the four sites around a point, whatever
    lies beyond them (a second sheet, a medial ridge, a capped far value).
    """
    t2 = t * t
    t3 = t2 * t
    w = torch.stack(
        [
            (-t3 + 2 * t2 - t) / 2,
            (3 * t3 - 5 * t2 + 2) / 2,
            (-3 * t3 + 4 * t2 + t) / 2,
            (t3 - t2) / 2,
        ],
        -1,
    )
    dw = torch.stack(
        [
            (-3 * t2 + 4 * t - 1) / 2,
            (9 * t2 - 10 * t) / 2,
            (-9 * t2 + 8 * t + 1) / 2,
            (3 * t2 - 2 * t) / 2,
        ],
        -1,
    )
    return w, dw


KINDS = {"catmull-rom": _catmull_rom_weights, "bspline": _bspline_weights}
