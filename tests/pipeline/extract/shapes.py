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
    sample: Callable[[int, np.random.Generator], np.ndarray]  # n points on the true surface


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _square_samples(n: int, rng: np.random.Generator, half: float, z0: float) -> np.ndarray:
    return np.c_[rng.uniform(-half, half, (n, 2)), np.full(n, z0)]


def sphere(r: float = 0.3) -> Shape:
    return Shape(
        "sphere",
        lambda p: np.abs(np.linalg.norm(p, axis=1) - r),
        1,
        2,
        False,
        lambda n, rng: r * _unit(rng, n),
    )


def hemisphere(r: float = 0.3) -> Shape:
    def d(p: np.ndarray) -> np.ndarray:
        rho = np.linalg.norm(p[:, :2], axis=1)
        rim = np.sqrt((rho - r) ** 2 + p[:, 2] ** 2)
        cap = np.abs(np.linalg.norm(p, axis=1) - r)
        return np.where(p[:, 2] >= 0, cap, rim)

    def sample(n: int, rng: np.random.Generator) -> np.ndarray:
        u = _unit(rng, n)
        u[:, 2] = np.abs(u[:, 2])
        return r * u

    return Shape("hemisphere", d, 1, 1, True, sample)


def _square(p: np.ndarray, half: float, z0: float) -> np.ndarray:
    dx = np.maximum(np.abs(p[:, 0]) - half, 0)
    dy = np.maximum(np.abs(p[:, 1]) - half, 0)
    return np.sqrt(dx**2 + dy**2 + (p[:, 2] - z0) ** 2)


def sheet(half: float = 0.3, z0: float = 0.013) -> Shape:
    return Shape(
        "sheet",
        lambda p: _square(p, half, z0),
        1,
        1,
        True,
        lambda n, rng: _square_samples(n, rng, half, z0),
    )


def two_sheets(gap: float, half: float = 0.3, z0: float = 0.007) -> Shape:
    def d(p: np.ndarray) -> np.ndarray:
        return np.minimum(_square(p, half, z0 - gap / 2), _square(p, half, z0 + gap / 2))

    def sample(n: int, rng: np.random.Generator) -> np.ndarray:
        p = _square_samples(n, rng, half, z0)
        p[:, 2] += np.where(rng.random(n) < 0.5, -gap / 2, gap / 2)
        return p

    return Shape("two_sheets", d, 2, 2, True, sample)


def cube(half: float = 0.25) -> Shape:
    def d(p: np.ndarray) -> np.ndarray:
        q = np.abs(p - 0.011) - half
        outside = np.linalg.norm(np.maximum(q, 0), axis=1)
        inside = np.minimum(q.max(1), 0)
        return np.abs(outside + inside)

    def sample(n: int, rng: np.random.Generator) -> np.ndarray:
        p = rng.uniform(-half, half, (n, 3))
        axis = rng.integers(0, 3, n)
        p[np.arange(n), axis] = np.where(rng.random(n) < 0.5, -half, half)
        return p + 0.011

    return Shape("cube", d, 1, 2, False, sample)


def cylinder(r: float = 0.2, half_height: float = 0.25) -> Shape:
    def d(p: np.ndarray) -> np.ndarray:
        rho = np.linalg.norm(p[:, :2], axis=1)
        dz = np.maximum(np.abs(p[:, 2]) - half_height, 0)
        return np.sqrt((rho - r) ** 2 + dz**2)

    def sample(n: int, rng: np.random.Generator) -> np.ndarray:
        a = rng.uniform(0, 2 * np.pi, n)
        return np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(-half_height, half_height, n)]

    return Shape("cylinder", d, 1, 0, True, sample)


def grid(shape: Shape, n: int) -> np.ndarray:
    """The exact UDF on the n^3 grid over BOUNDS, (n, n, n) float64."""
    axes = [np.linspace(BOUNDS[0, i], BOUNDS[1, i], n) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return shape.distance(pts).reshape(n, n, n)
