"""Fill unevaluated fine-grid sites from evaluated coarse ones: edges, faces, cells.

On the fine grid of :class:`pipeline.queries.Grid` (n odd, coarse sites at even
indices) a site with one odd index is the midpoint of a coarse edge, with two the
centre of a coarse face, with three the centre of a coarse cell. Filling in that
order, each from the values the previous step produced, reproduces any field that
is linear along the grid axes exactly (a mean of symmetric neighbours), and costs
a few strided array operations instead of network evaluations.
"""

from __future__ import annotations

import numpy as np

__all__ = ["fill_grid", "scatter_values"]


def scatter_values(
    shape: tuple[int, int, int], sites: np.ndarray, values: np.ndarray, *, far: float
) -> tuple[np.ndarray, np.ndarray]:
    """A dense float32 grid holding ``values`` at flat ids ``sites`` and ``far`` elsewhere.

    Returns
    -------
    grid : (n, n, n) float32
    known : (n, n, n) bool
    """
    grid = np.full(shape, far, dtype=np.float32)
    known = np.zeros(shape, dtype=bool)
    grid.reshape(-1)[sites] = values
    known.reshape(-1)[sites] = True
    return grid, known


def _sl(parity: tuple[int, int, int], shift: tuple[int, int, int] = (0, 0, 0)) -> tuple:
    """Slices of the sites with the given index parity (1 = odd), shifted by -1/+1
    along the odd axes (``shift``) to address their neighbours."""
    out = []
    for p, s in zip(parity, shift, strict=True):
        if p == 0:
            out.append(slice(0, None, 2))
        elif s < 0:
            out.append(slice(0, -1, 2))
        elif s > 0:
            out.append(slice(2, None, 2))
        else:
            out.append(slice(1, None, 2))
    return tuple(out)


def fill_grid(grid: np.ndarray, known: np.ndarray) -> int:
    """Fill, in place, the unknown sites whose needed neighbours are known.

    Edge midpoints take the mean of their 2 coarse ends, face centres the mean of
    their 4 edge midpoints, cell centres the mean of their 6 face centres; a site
    is filled only if all its neighbours of the previous kind are known (evaluated
    or filled). Evaluated values are never overwritten.

    Parameters
    ----------
    grid : (n, n, n) float
        Values; unknown sites hold anything (typically the far value).
    known : (n, n, n) bool
        Evaluated sites; updated with the filled ones.

    Returns
    -------
    int
        The number of sites filled.
    """
    if grid.ndim != 3 or grid.shape != known.shape or len(set(grid.shape)) != 1:
        raise ValueError(
            f"grid and known must be the same (n, n, n), got {grid.shape}, {known.shape}"
        )
    if grid.shape[0] % 2 == 0:
        raise ValueError(
            f"the fine grid needs an odd n (coarse sites at even indices), got {grid.shape[0]}"
        )
    filled = 0
    for n_odd in (1, 2, 3):
        parities = [p for p in np.ndindex(2, 2, 2) if sum(p) == n_odd]
        for par in parities:
            axes = [a for a in range(3) if par[a]]
            tgt = _sl(par)
            acc = np.zeros(grid[tgt].shape, dtype=np.float64)
            ok = ~known[tgt]
            for a in axes:
                for s in (-1, 1):
                    shift = tuple(s if b == a else 0 for b in range(3))
                    src = _sl(par, shift)
                    acc += grid[src]
                    ok &= known[src]
            if ok.any():
                view = grid[tgt]
                view[ok] = (acc[ok] / (2 * len(axes))).astype(grid.dtype)
                kview = known[tgt]
                kview[ok] = True
                filled += int(ok.sum())
    return filled
