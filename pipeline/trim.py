"""Open the gaps the data does not bridge: remove surface far from every input point.

The extractor closes every gap narrower than the UDF band around the points,
so between the rings of a spinning-LiDAR sweep, across a tree's canopy or over
a window, it spans surface that no point supports (scans suite: 36 % of the
mesh on a KITTI sweep lay within 2 spacings of a point, ball pivoting 77 %).
Issue 13's rule: gaps up to about 3 spacings close, larger ones stay open as
real boundaries. A face whose centroid is farther than ``factor`` x
max(spacing, voxel) from every input point is removed (1.5: a gap of width 3 s
has its middle 1.5 s from the nearest point); the pieces left smaller than
``min_faces`` faces go too. Vectorised: one kNN query over the face centroids.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .extract.topology import compact, face_components

__all__ = ["trim_unsupported"]

#: Faces farther than this many max(spacing, voxel) from every point are removed.
TRIM_FACTOR = 1.5
#: Pieces left with fewer faces than this are removed with them.
MIN_PIECE_FACES = 10


def trim_unsupported(
    vertices: np.ndarray,
    faces: np.ndarray,
    points: np.ndarray,
    *,
    distance: float,
    min_faces: int = MIN_PIECE_FACES,
    tree: cKDTree | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """The mesh without its faces farther than ``distance`` from every point.

    Returns
    -------
    vertices, faces
        Compacted (unused vertices dropped).
    info : dict
        ``removed_faces``, ``distance``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return v, f, {"removed_faces": 0, "distance": distance}
    tree = tree if tree is not None else cKDTree(np.asarray(points, dtype=np.float64))
    d, _ = tree.query(v[f].mean(axis=1), k=1, distance_upper_bound=distance, workers=-1)
    keep = np.isfinite(d)
    if keep.all():
        return v, f, {"removed_faces": 0, "distance": distance}
    kept = f[keep]
    if len(kept):
        comp = face_components(kept)
        kept = kept[np.bincount(comp)[comp] >= min_faces]
    v2, f2 = compact(v, kept)
    return v2, f2, {"removed_faces": int(len(f) - len(f2)), "distance": distance}
