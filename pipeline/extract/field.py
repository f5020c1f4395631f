"""Preparing the UDF for extraction: far-value capping, devices, a user-given field."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch


def resolve_device(device: str) -> torch.device:
    """Map "auto" to CUDA when present, else CPU; check explicit names.

    Raises
    ------
    ValueError
        An unknown name, or "cuda" when no CUDA device is present.
    """
    if not isinstance(device, str):
        raise ValueError(
            f"device must be a string ('auto', 'cpu', 'cuda', 'cuda:N'), got {device!r}"
        )
    name = device.strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r} requested but CUDA is not available")
        return torch.device(name)
    raise ValueError(f"unknown device {device!r}: use 'auto', 'cpu', 'cuda' or 'cuda:N'")


def cap_far_values(vol: np.ndarray, *, cap: float) -> np.ndarray:
    """Cap a UDF grid (grid-index units) at ``cap``, repairing far-marked sites near the surface.

    Sites above ``cap`` are either truly far or "not evaluated" markers (e.g. 10)
    that may sit right next to the evaluated band. Left as they are, a marker
    two cells from the surface would pull the B-spline of d^2 there far off. A
    UDF is 1-Lipschitz, so min(neighbour + 1) over the six axis neighbours is an
    upper bound of the true distance; relaxing only the above-cap sites with it
    (``ceil(cap)`` sweeps) and then capping gives every site a value that is
    exact where evaluated, a safe bound next to the band, and ``cap`` beyond.

    Parameters
    ----------
    vol : (n, n, n) float
        UDF / h.
    cap : float
        Largest value kept (a few cells above the cover's iso-value).

    Returns
    -------
    (n, n, n) float32
    """
    u = np.array(vol, dtype=np.float32)
    far = u > cap
    if not far.any():
        return u
    # only the box around the sites that matter needs relaxing
    near = np.nonzero(~far)
    if len(near[0]) == 0:
        return np.full_like(u, cap)
    m = int(math.ceil(cap)) + 1
    lo = [max(int(a.min()) - m, 0) for a in near]
    hi = [min(int(a.max()) + m + 1, s) for a, s in zip(near, u.shape, strict=True)]
    box = (slice(lo[0], hi[0]), slice(lo[1], hi[1]), slice(lo[2], hi[2]))
    sub = u[box]
    fsub = far[box]
    for _ in range(int(math.ceil(cap))):
        best = sub.copy()
        for axis in range(3):
            n = sub.shape[axis]
            if n < 2:
                continue
            a = [slice(None)] * 3
            b = [slice(None)] * 3
            a[axis], b[axis] = slice(1, None), slice(0, n - 1)
            np.minimum(best[tuple(a)], sub[tuple(b)] + 1.0, out=best[tuple(a)])
            np.minimum(best[tuple(b)], sub[tuple(a)] + 1.0, out=best[tuple(b)])
        changed = fsub & (best < sub)
        if not changed.any():
            break
        sub[changed] = best[changed]
    np.minimum(u, cap, out=u)
    return u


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
