"""The double cover: marching cubes of the UDF at a small positive iso-value."""

from __future__ import annotations

import numpy as np
from skimage import measure


def double_cover(udf: np.ndarray, iso: float) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of ``udf`` at ``iso`` (grid-index units), closed at the grid border.

    A UDF has no sign, so its zero level set is not a level set marching cubes
    can find; the level set at a small ``iso`` is: a closed surface gives two
    nested shells, an open one a closed "sausage" around it. The volume is
    padded with a value above ``iso`` so that a surface leaving the box still
    gives a closed cover.

    Parameters
    ----------
    udf : (n, n, n) float
        UDF in grid-index units, far values capped.
    iso : float
        Level in grid spacings (about 1.2).

    Returns
    -------
    vertices : (v, 3) float64
        Positions in grid-index coordinates (site (i, j, k) at (i, j, k)).
    faces : (f, 3) int64

    Raises
    ------
    RuntimeError
        When no site lies below ``iso`` (nothing to extract).
    """
    if not np.any(udf < iso):
        raise RuntimeError(
            f"no grid site has a UDF below the iso-value {iso:.3g} h: nothing to extract"
        )
    vol = np.pad(udf.astype(np.float32, copy=False), 1, mode="constant", constant_values=iso + 1.0)
    verts, faces, _, _ = measure.marching_cubes(vol, level=iso, allow_degenerate=False)
    verts = verts.astype(np.float64) - 1.0
    faces = faces.astype(np.int64)
    used = np.zeros(len(verts), dtype=bool)
    used[faces.ravel()] = True
    if not used.all():
        remap = np.cumsum(used) - 1
        verts, faces = verts[used], remap[faces]
    return verts, faces
