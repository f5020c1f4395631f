"""Fill unevaluated fine-grid sites from evaluated coarse ones: edges, faces, cells.

On the fine grid of :class:`pipeline.queries.Grid` (n odd, coarse sites at even
indices) a site with one odd index is the midpoint of a coarse edge, with two the
centre of a coarse face, with three the centre of a coarse cell. Filling in that
order, each from the values the previous step produced, reproduces any field that
is linear along the grid axes exactly (a mean of symmetric neighbours), and costs
a few strided array operations instead of network evaluations.

Two rules (``rule=``):

``"paper"``
    The seed paper's: a site is the mean of its neighbours of the previous kind.
    Exact for linear fields, but a UDF has a kink (a V) at the surface, so where
    the zero set passes between the two ends the mean overestimates the distance
    by up to one coarse half-cell; most near-surface fine sites are filled, so the
    filled field has a positive floor and ripples exactly where the extractor looks.
``"kink"``
    Along each odd axis, where the two ends are close enough to the surface for
    the zero set to pass between them (sum of the two values below the spacing
    of the ends, times ``gate``: a 1-Lipschitz distance cannot be smaller), the
    value is the **larger of the two one-sided linear extrapolations** from the
    outer neighbours (at +-3 fine spacings): for |c (x - x0)| with the kink x0
    between the ends, the extrapolation from the side the site is on is exact and
    the other one is negative, and on one side of the surface both are exact. The
    estimate is clipped to what a 1-Lipschitz field allows (within one fine
    spacing of each end) and to >= 0; elsewhere, or without both outer
    neighbours, the mean is kept. Exact for linear fields too.
"""

from __future__ import annotations

import numpy as np

from .config import FillRule

__all__ = ["FILL_RULES", "fill_grid", "scatter_values"]

#: The rule names (:class:`pipeline.config.FillRule` owns them).
FILL_RULES = tuple(r.value for r in FillRule)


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


def _shift(a: np.ndarray, axis: int, step: int, pad: float | bool) -> np.ndarray:
    """``a`` moved by one slot along ``axis`` (out[k] = a[k - step]), ``pad`` entering."""
    out = np.empty_like(a)
    src = [slice(None)] * 3
    dst = [slice(None)] * 3
    edge = [slice(None)] * 3
    if step > 0:
        dst[axis], src[axis], edge[axis] = slice(1, None), slice(0, -1), slice(0, 1)
    else:
        dst[axis], src[axis], edge[axis] = slice(0, -1), slice(1, None), slice(-1, None)
    out[tuple(dst)] = a[tuple(src)]
    out[tuple(edge)] = pad
    return out


def _axis_estimate(
    grid: np.ndarray, known: np.ndarray, par: tuple, axis: int, rule: str, h: float, gate: float
) -> tuple[np.ndarray, np.ndarray]:
    """Estimate and availability of the ``par`` sites from their neighbours along ``axis``."""
    m1 = tuple(-1 if b == axis else 0 for b in range(3))
    p1 = tuple(1 if b == axis else 0 for b in range(3))
    lo = grid[_sl(par, m1)].astype(np.float64)
    hi = grid[_sl(par, p1)].astype(np.float64)
    ok = known[_sl(par, m1)] & known[_sl(par, p1)]
    est = 0.5 * (lo + hi)
    if rule == "paper":
        return est, ok
    klo, khi = known[_sl(par, m1)], known[_sl(par, p1)]
    lo3 = _shift(lo, axis, 1, 0.0)  # the neighbour 3 fine spacings below
    hi3 = _shift(hi, axis, -1, 0.0)
    both = ok & _shift(klo, axis, 1, False) & _shift(khi, axis, -1, False)
    near = both & (lo + hi < gate * 2.0 * h)
    if near.any():
        ext = np.maximum(lo + 0.5 * (lo - lo3), hi + 0.5 * (hi - hi3))
        lower = np.maximum(np.maximum(lo, hi) - h, 0.0)
        upper = np.minimum(lo, hi) + h
        consistent = lower <= upper
        kinked = np.clip(ext, lower, upper)
        use = near & consistent
        est[use] = kinked[use]
    return est, ok


def fill_grid(
    grid: np.ndarray,
    known: np.ndarray,
    *,
    rule: str = "paper",
    spacing: float | None = None,
    gate: float = 1.25,
    partial: bool = True,
    compiled: bool = True,
) -> int:
    """Fill, in place, the unknown sites whose needed neighbours are known.

    Edge midpoints come from their 2 coarse ends, face centres from their 4 edge
    midpoints, cell centres from their 6 face centres, each by ``rule`` where all
    its neighbours of the previous kind are known (evaluated or filled), else
    (``partial``) from the known ones. Evaluated
    values are never overwritten. With ``rule="paper"`` each is the mean; with
    ``rule="kink"`` each odd axis gives a kink-aware 1-D estimate (module
    docstring) and the site takes the mean of those over its odd axes.

    Parameters
    ----------
    grid : (n, n, n) float
        Values; unknown sites hold anything (typically the far value).
    known : (n, n, n) bool
        Evaluated sites; updated with the filled ones.
    rule : {"paper", "kink"}
    spacing : float, optional
        The fine-grid spacing in the units of ``grid`` (required by "kink").
    gate : float
        "kink" is used where the two ends sum to less than ``gate`` times their
        distance (1 = exactly where a 1-Lipschitz field can have its kink between
        them; a little more absorbs the network's error).
    partial : bool
        Then fill what is still unknown but has some known neighbours of the
        previous kind with their mean (:func:`_fill_partial`); False keeps the
        strict rule (a site needs all its neighbours).
    compiled : bool
        Run the compiled loop (:mod:`pipeline.fill_kernels`: the same values,
        ~10x less time) where the grid is a C-contiguous float32 array; False
        runs the numpy slices below (the reference).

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
    if rule not in FILL_RULES:
        raise ValueError(f"rule must be one of {', '.join(FILL_RULES)}, got {rule!r}")
    if rule == "kink" and not (spacing is not None and spacing > 0):
        raise ValueError(f"rule 'kink' needs the grid spacing > 0, got {spacing}")
    h = float(spacing or 0.0)
    if (
        compiled
        and grid.dtype == np.float32
        and grid.flags.c_contiguous
        and known.flags.c_contiguous
    ):
        from .fill_kernels import CLASSES, fill_classes

        return int(fill_classes(grid, known, CLASSES, rule == "kink", h, float(gate), partial))
    filled = 0
    for n_odd in (1, 2, 3):
        parities = [p for p in np.ndindex(2, 2, 2) if sum(p) == n_odd]
        for par in parities:
            axes = [a for a in range(3) if par[a]]
            tgt = _sl(par)
            acc = np.zeros(grid[tgt].shape, dtype=np.float64)
            ok = ~known[tgt]
            for a in axes:
                est, avail = _axis_estimate(grid, known, par, a, rule, h, gate)
                acc += est
                ok &= avail
            if ok.any():
                view = grid[tgt]
                view[ok] = (acc[ok] / len(axes)).astype(grid.dtype)
                kview = known[tgt]
                kview[ok] = True
                filled += int(ok.sum())
            if partial:
                filled += _fill_partial(grid, known, par, axes)
    return filled


def _fill_partial(grid: np.ndarray, known: np.ndarray, par: tuple, axes: list[int]) -> int:
    """Sites of parity ``par`` still unknown but with some known stencil neighbours
    get the mean of those (each within one fine spacing of the truth: a UDF is
    1-Lipschitz). Why: a coarse corner with too few points to be evaluated
    leaves its edges, then its faces, then the cell centre unknown, and that
    cell can straddle the surface: a hole in the field exactly where the
    extractor's cover must be closed (abc_00009484, EVAL ``noisy``, 256: 31 % of
    the corners of the cells where the field exceeded 2 h on the GT surface)."""
    tgt = _sl(par)
    todo = ~known[tgt]
    if not todo.any():
        return 0
    total = np.zeros(todo.shape, dtype=np.float64)
    count = np.zeros(todo.shape, dtype=np.int32)
    for a in axes:
        for step in (-1, 1):
            sh = tuple(step if b == a else 0 for b in range(3))
            k = known[_sl(par, sh)]
            total += np.where(k, grid[_sl(par, sh)], 0.0)
            count += k
    use = todo & (count > 0)
    if use.any():
        view = grid[tgt]
        view[use] = (total[use] / count[use]).astype(grid.dtype)
        known[tgt] |= use
    return int(use.sum())
