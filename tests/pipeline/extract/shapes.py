"""Analytic unsigned distance fields for the extraction tests (exact distance functions)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

BOUNDS = np.array([[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]])


@dataclass
class Shape:
    """An analytic surface: exact UDF, expected topology, whether it has a boundary."""

    name: str
    distance: Callable[[np.ndarray], np.ndarray]  # (m, 3) -> (m,)
    components: int
    euler: int
    open: bool
    boundary_length: float = 0.0


def sphere(r: float = 0.3) -> Shape:
    return Shape("sphere", lambda p: np.abs(np.linalg.norm(p, axis=1) - r), 1, 2, False)


def hemisphere(r: float = 0.3) -> Shape:
    def d(p: np.ndarray) -> np.ndarray:
        rho = np.linalg.norm(p[:, :2], axis=1)
        rim = np.sqrt((rho - r) ** 2 + p[:, 2] ** 2)
        cap = np.abs(np.linalg.norm(p, axis=1) - r)
        return np.where(p[:, 2] >= 0, cap, rim)

    return Shape("hemisphere", d, 1, 1, True, 2 * np.pi * r)


def _square(p: np.ndarray, half: float, z0: float) -> np.ndarray:
    dx = np.maximum(np.abs(p[:, 0]) - half, 0)
    dy = np.maximum(np.abs(p[:, 1]) - half, 0)
    return np.sqrt(dx**2 + dy**2 + (p[:, 2] - z0) ** 2)


def sheet(half: float = 0.3, z0: float = 0.013) -> Shape:
    return Shape("sheet", lambda p: _square(p, half, z0), 1, 1, True, 8 * half)


def two_sheets(gap: float, half: float = 0.3, z0: float = 0.007) -> Shape:
    def d(p: np.ndarray) -> np.ndarray:
        return np.minimum(_square(p, half, z0 - gap / 2), _square(p, half, z0 + gap / 2))

    return Shape("two_sheets", d, 2, 2, True, 16 * half)


def cube(half: float = 0.25) -> Shape:
    def d(p: np.ndarray) -> np.ndarray:
        q = np.abs(p - 0.011) - half
        outside = np.linalg.norm(np.maximum(q, 0), axis=1)
        inside = np.minimum(q.max(1), 0)
        return np.abs(outside + inside)

    return Shape("cube", d, 1, 2, False)


def cylinder(r: float = 0.2, half_height: float = 0.25) -> Shape:
    def d(p: np.ndarray) -> np.ndarray:
        rho = np.linalg.norm(p[:, :2], axis=1)
        dz = np.maximum(np.abs(p[:, 2]) - half_height, 0)
        return np.sqrt((rho - r) ** 2 + dz**2)

    return Shape("cylinder", d, 1, 0, True, 4 * np.pi * r)


def grid(shape: Shape, n: int) -> np.ndarray:
    """The exact UDF on the n^3 grid over BOUNDS, (n, n, n) float64."""
    axes = [np.linspace(BOUNDS[0, i], BOUNDS[1, i], n) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return shape.distance(pts).reshape(n, n, n)
