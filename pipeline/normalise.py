"""Centre and scale a cloud into the unit cube, keeping the transform that undoes it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["UnitCube", "fit_unit_cube"]


@dataclass(frozen=True)
class UnitCube:
    """``x_unit = (x - centre) * scale``: the bounding box's centre at the origin,
    its largest extent 1, so the cloud fits [-0.5, 0.5]^3 (EVAL.md step 2).

    The reconstruction runs in these units (the 0.018 radius and the grid are
    defined on them); :meth:`inverse` maps the mesh back to the input frame.

    Attributes
    ----------
    centre : (3,) float64
        Bounding-box centre in the coordinates the transform was fitted on.
    scale : float
        1 / largest bounding-box extent.
    """

    centre: np.ndarray
    scale: float

    def forward(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) input-frame points -> unit-cube points (float64)."""
        return (np.asarray(points, dtype=np.float64) - self.centre) * self.scale

    def inverse(self, points: np.ndarray, *, offset: np.ndarray | None = None) -> np.ndarray:
        """(n, 3) unit-cube points -> input frame, plus ``offset`` when given (float64)."""
        out = np.asarray(points, dtype=np.float64) / self.scale + self.centre
        if offset is not None:
            out = out + np.asarray(offset, dtype=np.float64)
        return out

    def matrix(self, *, offset: np.ndarray | None = None) -> np.ndarray:
        """(4, 4) float64 matrix of :meth:`inverse` (unit cube -> input frame)."""
        m = np.eye(4)
        m[:3, :3] /= self.scale
        m[:3, 3] = self.centre + (0.0 if offset is None else np.asarray(offset, dtype=np.float64))
        return m


def fit_unit_cube(points: np.ndarray) -> UnitCube:
    """Fit the unit-cube transform of a cloud.

    Parameters
    ----------
    points : (n, 3) float
        n >= 1 finite points.

    Returns
    -------
    UnitCube

    Raises
    ------
    ValueError
        Wrong shape, no points, non-finite values, or all points coincide (no
        extent to scale by).
    """
    pts = np.asanyarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"points must be (n, 3) with n >= 1, got {pts.shape}")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise ValueError("points must be finite")
    extent = float((hi - lo).max())
    if extent <= 0.0:
        raise ValueError("all points coincide: there is no surface to reconstruct")
    return UnitCube(centre=(lo + hi) / 2.0, scale=1.0 / extent)
