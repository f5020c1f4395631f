"""The data's own scale: point spacing, noise, and the grid they support.

A fixed 256 grid is finer than a 10k-point cloud or LiDAR-grade noise
supports: the patches then hold a handful of points, the learned field is
rough at the voxel scale, the double cover tears and the cut fails (issue 14:
every catastrophic case at 256 held at 128). With ``resolution = "auto"`` the
grid follows the data instead: the voxel is at least ``spacing / SPACING_RATIO``
(about the 256 grid on a 50k-point unit-cube scan) and at least
2.5-4 x the noise (:data:`NOISE_RATIO`, :data:`SMOOTH_NOISE_RATIO`), between :data:`MIN_AUTO_RESOLUTION` and the
configured maximum. The chosen grid and the reason go into the report.

All lengths here are in unit-cube units (:mod:`pipeline.normalise`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .curvature import neighbourhood_variation
from .queries import Grid, gather_neighbours

__all__ = [
    "DataScale",
    "MIN_AUTO_RESOLUTION",
    "NOISY_FRACTION",
    "NOISE_RATIO",
    "SPACING_K",
    "SMOOTH_NOISE_RATIO",
    "STRAYS_NOISE_RATIO",
    "estimate_scale",
    "surface_detail",
    "is_noisy",
    "is_sparse",
    "point_spacing",
]

#: Points per voxel edge: h >= spacing / SPACING_RATIO. The dev suite's clean
#: 50k-point clouds have spacing 1.2-2.6 h at 256, its 10k-point ones 2.8-5.9 h.
SPACING_RATIO = 2.0
#: h >= STRAYS_NOISE_RATIO x the noise: a voxel finer than the noise resolves the
#: noise. Where that bound, not the spacing, sets the grid (and the outlier step
#: found no strays) the voxel is NOISE_RATIO x the noise instead: on the 8 dev
#: shapes' EVAL ``noisy`` clouds 3.0 against 2.5 gave mean CD x100 0.2691 ->
#: 0.2685, lower on 6 of 8, with 26 % fewer network evaluations (session 11,
#: ``results/ab_noise_ratio30.jsonl``). On the ``outliers`` clouds 3.0 lost on 6
#: of 8 shapes (the cube without bottom 0.402 -> 0.493): a cloud that had strays
#: keeps some the step could not tell from the surface, and the finer voxel
#: holds. Where the spacing sets the grid nothing changes: on a sparse cloud the
#: plane-fit "noise" is mostly curvature (the 10k-point truck: 0.18 x spacing),
#: and 3.0 x it would take over from the spacing there (truck 136 -> 128, CD
#: 0.393 -> 0.399).
STRAYS_NOISE_RATIO = 2.5
NOISE_RATIO = 3.0
#: Where the noise sets the grid and the surface has little detail at the patch
#: scale (:attr:`DataScale.detail` below :data:`DETAIL_MAX`) the voxel is
#: SMOOTH_NOISE_RATIO x the noise: a coarser voxel averages more of the noise
#: and a smooth surface loses nothing to it. On the 16 EVAL ``noisy`` clouds
#: (session 12, ``results/ab_noise_ratio40.jsonl`` against the product suite's
#: 3.0 rows) 4.0 was better on the 11 smooth ones but camelhead (table cloth
#: 0.1864 -> 0.1808, t-shirt 0.1929 -> 0.1907, face 0.2275 -> 0.2254, 45 % fewer
#: evaluations) and worse on the 5 with detail >= 0.36 (the dress's close
#: layers 0.2545 -> 0.2718, the truck 0.327 -> 0.355, the chair, featuretype).
SMOOTH_NOISE_RATIO = 4.0
#: The detail above which a noisy cloud keeps NOISE_RATIO: the smooth clouds
#: above measure 0.00-0.22, the detailed ones 0.36-0.53.
DETAIL_MAX = 0.3
#: A point is "detail" where its surface variation over a patch (the noise's
#: variance taken off, :func:`pipeline.curvature.neighbourhood_variation`) is
#: above this (the refinement threshold's default: a patch the planner refines).
DETAIL_SIGMA = 0.05
#: Points sampled for the detail fraction.
DETAIL_SAMPLE = 4000
#: The coarsest grid "auto" picks (finer detail than this is always there).
MIN_AUTO_RESOLUTION = 96
#: The spacing is the median distance to the SPACING_K-th nearest point: the 4th,
#: not the 1st, so near-duplicate pairs (overlapping strips, multiple returns)
#: do not shrink it. Every spacing in the project (self-check, scan metrics,
#: the auto grid) is this one.
SPACING_K = 4
#: Neighbours of the local plane fits that estimate the noise.
NOISE_K = 16
#: Percentile of the plane-fit residuals taken as the noise.
NOISE_PERCENTILE = 30


#: Data whose noise is at least this fraction of the voxel counts as noisy: the
#: near-zero pass runs and the adaptive radius is uniform there (EVAL ``noisy``
#: sits at 0.4 voxel on its auto grid, clean clouds below 0.03).
NOISY_FRACTION = 0.2


def is_noisy(noise: float, voxel: float) -> bool:
    """Whether data of this noise is noisy on a grid of this voxel (same units)."""
    return noise >= NOISY_FRACTION * voxel


#: Data whose spacing is at least this many voxels is sparse for its grid: the grid
#: is as fine as the points allow (the auto grid's voxel is spacing / SPACING_RATIO,
#: so every 10k-point EVAL ``sparse`` cloud, and a 50k one whose spacing, not the
#: 256 cap, set the grid), and the coarse lattice (2 voxels) is as coarse as the
#: points: a fill between coarse sites then spans a point spacing. Just under
#: SPACING_RATIO, so the auto grid's rounding to an even resolution still counts.
SPARSE_SPACING = 0.95 * SPACING_RATIO


def is_sparse(spacing: float, voxel: float) -> bool:
    """Whether data of this spacing is sparse on a grid of this voxel (same units)."""
    return spacing >= SPARSE_SPACING * voxel


@dataclass(frozen=True)
class DataScale:
    """Spacing (median distance to the 4th nearest point) and noise (median
    deviation from the local plane of the 16 nearest) of a unit-cube cloud, and
    whether the outlier step dropped strays from it (which keeps the finer
    voxel of :data:`STRAYS_NOISE_RATIO`)."""

    spacing: float
    noise: float
    strays: bool = False
    #: Fraction of the surface curved at the patch scale (:func:`surface_detail`);
    #: None: not measured (it is only where the noise sets the grid).
    detail: float | None = None

    def noise_sets_grid(self) -> bool:
        """Whether the noise, not the spacing, bounds the voxel."""
        return STRAYS_NOISE_RATIO * self.noise > self.spacing / SPACING_RATIO

    def voxel(self) -> tuple[float, str]:
        """The finest voxel this data supports (unit-cube units) and what sets
        it ("spacing" or "noise"): ``max(spacing / SPACING_RATIO, STRAYS_NOISE_RATIO x
        noise)``, and ``NOISE_RATIO x noise`` where the noise sets it on a cloud
        without strays (see :data:`NOISE_RATIO`), ``SMOOTH_NOISE_RATIO x noise``
        there when the surface's :attr:`detail` is below :data:`DETAIL_MAX`."""
        if not self.noise_sets_grid():
            return self.spacing / SPACING_RATIO, "spacing"
        if self.strays:
            return STRAYS_NOISE_RATIO * self.noise, "noise"
        smooth = self.detail is not None and self.detail < DETAIL_MAX
        return (SMOOTH_NOISE_RATIO if smooth else NOISE_RATIO) * self.noise, "noise"

    def resolution(self, maximum: int) -> tuple[int, str]:
        """The grid this data supports, at most ``maximum``, and why."""
        h, which = self.voxel()
        # the finest grid whose voxel (pipeline.queries.Grid, margin included) is >= h
        lo = min(MIN_AUTO_RESOLUTION, maximum)
        res = max(
            (r for r in range(lo, maximum + 1, 2) if Grid.for_resolution(r).h >= h), default=lo
        )
        if res == maximum:
            why = f"the maximum ({maximum}): the data supports a voxel of {h:.4g}"
        elif res == MIN_AUTO_RESOLUTION:
            why = f"the minimum ({MIN_AUTO_RESOLUTION}): the {which} asks for a voxel of {h:.4g}"
        else:
            why = (
                f"the {which}: voxel >= {h:.4g} (spacing {self.spacing:.4g}, noise {self.noise:.4g}"
            )
            why += ")" if self.detail is None else f", detail {self.detail:.2f})"
        return res, why

    def as_dict(self) -> dict[str, float | bool | None]:
        return {
            "spacing": self.spacing,
            "noise": self.noise,
            "strays": self.strays,
            "detail": self.detail,
        }


def surface_detail(
    points: np.ndarray,
    tree: cKDTree,
    *,
    noise: float,
    radius: float,
    sample: int = DETAIL_SAMPLE,
    seed: int = 0,
) -> float:
    """Fraction of (a sample of) the points whose neighbourhood within ``radius``
    is curved: surface variation, the ``noise``'s variance taken off, above
    :data:`DETAIL_SIGMA`.

    Why: which noisy clouds can take a coarser voxel (:data:`SMOOTH_NOISE_RATIO`)
    is a property of the surface at the patch scale (a cloth, a face: almost no
    point curved; a truck, a chair, a layered dress: a third to a half), which
    the points tell before any grid exists.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 4 or radius <= 0:
        return 0.0
    rng = np.random.default_rng(seed)
    q = pts if len(pts) <= sample else pts[rng.choice(len(pts), sample, replace=False)]
    # the tree, not the cell table: a table for this radius would evict the planner's
    nb = gather_neighbours(tree, q, radius=radius, search="tree")
    sigma = neighbourhood_variation(pts, nb, radius=radius, noise=noise)
    return float(np.mean(sigma > DETAIL_SIGMA))


def point_spacing(points: np.ndarray, *, sample: int | None = 20_000, seed: int = 0) -> float:
    """Median distance from a point to its :data:`SPACING_K`-th nearest
    neighbour, over a sample of ``sample`` points (None: all of them); 0 for
    too few points."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) <= SPACING_K:
        return 0.0
    rng = np.random.default_rng(seed)
    q = pts if sample is None or len(pts) <= sample else pts[rng.choice(len(pts), sample, False)]
    d, _ = cKDTree(pts).query(q, k=SPACING_K + 1, workers=-1)
    return float(np.median(d[:, SPACING_K]))


def estimate_scale(
    points: np.ndarray, *, sample: int = 20_000, seed: int = 0, tree: cKDTree | None = None
) -> DataScale:
    """:class:`DataScale` of a cloud from a sample of its points (medians need
    few): one kNN query and a batch of 3x3 eigenvalue problems."""
    pts = np.asarray(points, dtype=np.float64)
    k = min(NOISE_K, len(pts) - 1)
    if k < 4:
        return DataScale(0.0, 0.0)
    rng = np.random.default_rng(seed)
    q = pts if len(pts) <= sample else pts[rng.choice(len(pts), sample, replace=False)]
    tree = tree if tree is not None else cKDTree(pts)
    d, idx = tree.query(q, k=k + 1, workers=-1)
    spacing = float(np.median(d[:, SPACING_K]))
    nb = pts[idx]  # (m, k + 1, 3), the point itself included
    c = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("mki,mkj->mij", c, c) / (k + 1)
    lam0 = np.linalg.eigvalsh(cov)[:, 0]
    # the flatter part of the cloud: curvature adds to the plane-fit residual, noise
    # is everywhere, so a low percentile sees the noise and little of the shape
    noise = float(np.percentile(np.sqrt(np.maximum(lam0, 0.0)), NOISE_PERCENTILE))
    return DataScale(spacing, noise)
