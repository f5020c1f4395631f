"""Smoothing of a noisy UDF grid before extraction, by the data's own noise.

Why: on noisy input the learned field is rough at the voxel scale (each site's
patch holds its own draw of the noise). DCUDF's shrinking then settles the
double cover into a crumpled sheet (on the EVAL ``noisy`` CAD part at its auto
grid, 10 % of adjacent cover faces fold over, against 1.6 % on the clean
cloud), the min-cut finds cheap cuts everywhere and keeps both layers at 1.2 h,
and the extraction is redone at 1.6 h for twice the time. A Gaussian of a
fraction of a voxel removes that roughness; its width follows the noise
(``factor`` x noise / voxel), so a clean cloud is not blurred and two close
sheets of clean data stay apart.

Far values (sites outside the evaluated band) are capped before the blur, so
they do not leak into the band near its edge.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["smoothing_sigma", "smooth_field", "MAX_SIGMA"]

#: The widest blur, in voxels: beyond about one voxel walls two to three voxels
#: thick lose their zero set (measured: a CAD part's CD x100 0.36 -> 0.50 at 1.0).
MAX_SIGMA = 0.8
#: Values above this many voxels are capped before the blur (the band reaches
#: about 4.4 voxels from the points; the extractor caps at iso + 3 anyway).
CAP_VOXELS = 5.0


def smoothing_sigma(factor: float, noise: float, voxel: float) -> float:
    """The blur's standard deviation in voxels: ``factor`` x noise / voxel, at most
    :data:`MAX_SIGMA`; 0 when off or for noiseless data."""
    if factor <= 0 or noise <= 0 or voxel <= 0:
        return 0.0
    return float(min(factor * noise / voxel, MAX_SIGMA))


def smooth_field(udf: np.ndarray, sigma: float, voxel: float) -> np.ndarray:
    """``udf`` (any units; ``voxel`` its grid spacing in them) blurred by a
    Gaussian of ``sigma`` voxels after capping far values; float32. Returns
    ``udf`` itself when ``sigma`` is 0."""
    if sigma <= 0:
        return udf
    capped = np.minimum(np.asarray(udf, dtype=np.float32), np.float32(CAP_VOXELS * voxel))
    return ndimage.gaussian_filter(capped, sigma, truncate=3.0, mode="nearest")
