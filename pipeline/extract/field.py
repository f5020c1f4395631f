"""Preparing the UDF for extraction: far-value capping and a user-given field."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch


def cap_far_values(vol: np.ndarray, *, cap: float, inplace: bool = False) -> np.ndarray:
    """Cap a UDF grid (grid-index units) at ``cap``, repairing far-marked sites near the surface.

    Sites above ``cap`` are either truly far or "not evaluated" markers (e.g. 10)
    that may sit right next to the evaluated band. Left as they are, a marker
    two cells from the surface would pull the interpolated d^2 there far off. A
    UDF is 1-Lipschitz, so min(neighbour + 1) over the six axis neighbours is an
    upper bound of the true distance: far sites are relaxed with it, outwards
    from the sites below ``cap - 1`` (only those can lower a far site below the
    cap), for ``ceil(cap)`` sweeps, and everything is then capped. Evaluated
    sites are left exact; the work is proportional to the band, not the volume.

    Parameters
    ----------
    vol : (n, n, n) float
        UDF / h.
    cap : float
        Largest value kept (a few cells above the cover's iso-value).
    inplace : bool
        Work in ``vol`` itself when it is a C-contiguous float32 array.

    Returns
    -------
    (n, n, n) float32
    """
    u = np.array(vol, dtype=np.float32, order="C", copy=None if inplace else True)
    shape = u.shape
    flat = u.reshape(-1)
    far0 = flat > cap  # the marked or truly far sites: the only ones that may change
    frontier = np.flatnonzero(flat < cap - 1.0)
    steps = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    for _ in range(int(math.ceil(cap))):
        if len(frontier) == 0 or not far0.any():
            break
        nb, ok = _neighbours(frontier, shape, steps)
        cand = np.unique(nb[ok & far0[np.where(ok, nb, 0)]])
        if len(cand) == 0:
            break
        cn, cok = _neighbours(cand, shape, steps)
        best = np.where(cok, flat[np.where(cok, cn, 0)] + 1.0, np.inf).min(1)
        better = best < flat[cand]
        cand, best = cand[better], best[better]
        flat[cand] = best
        frontier = cand[best < cap - 1.0]
    np.minimum(flat, cap, out=flat)
    return u


def _neighbours(
    idx: np.ndarray, shape: tuple[int, ...], steps: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices of the six axis neighbours of flat sites ``idx``, with an in-grid mask.

    Returns
    -------
    nb : (m, 6) int64
    ok : (m, 6) bool
    """
    ijk = np.stack(np.unravel_index(idx, shape), 1)
    nb = np.empty((len(idx), 6), dtype=np.int64)
    ok = np.empty((len(idx), 6), dtype=bool)
    for axis in range(3):
        nb[:, 2 * axis] = idx - steps[axis]
        ok[:, 2 * axis] = ijk[:, axis] > 0
        nb[:, 2 * axis + 1] = idx + steps[axis]
        ok[:, 2 * axis + 1] = ijk[:, axis] < shape[axis] - 1
    return nb, ok


class CallableField:
    """A UDF given as a differentiable torch callable on world points (e.g. the network).

    Presents the optimiser's ``Field`` interface in grid-index units: positions
    x map to world points lo + x h, and u / h with its autograd gradient comes
    back. The same callable serves both the coarse and the fine stages.
    """

    def __init__(
        self,
        fn: Callable[[torch.Tensor], torch.Tensor],
        *,
        lo: np.ndarray,
        h: float,
        device: torch.device,
    ):
        if not callable(fn):
            raise ValueError(f"field must be callable, got {type(fn).__name__}")
        self.fn = fn
        self.lo = torch.as_tensor(lo, dtype=torch.float32, device=device)
        self.h = float(h)

    def cubic(
        self, x: torch.Tensor, *, slot: str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """u / h and grad u at index coordinates ``x``; ``slot`` is unused."""
        with torch.enable_grad():
            xw = (self.lo + x.detach() * self.h).requires_grad_(True)
            u = self.fn(xw)
            if not isinstance(u, torch.Tensor) or u.shape != (len(x),):
                raise ValueError(
                    f"field must return a ({len(x)},) tensor, got "
                    f"{getattr(u, 'shape', type(u).__name__)}"
                )
            (g,) = torch.autograd.grad(u.sum(), xw)
        return u.detach() / self.h, g.detach()

    linear = cubic
