"""The adaptive patch radius r(sigma) = r0 s(sigma) from the percentiles of sigma.

s is s_max on the flattest 10 %, 1 in the middle band (p40-p60), s_min on the
most curved 10 %, with power-law ramps between (exponent alpha = 0.5 from p10 to
p40, beta = 1.5 from p60 to p90): flat regions see a wider context, curved ones
a tighter one, so the patch stays close to what the network was trained on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RadiusSchedule", "fit_schedule", "radius_scale"]


@dataclass(frozen=True)
class RadiusSchedule:
    """Percentiles of sigma and the shape knobs of s(sigma).

    Attributes
    ----------
    p10, p40, p60, p90 : float
        Percentiles of sigma over the queries of this cloud.
    s_max, s_min, alpha, beta : float
    """

    p10: float
    p40: float
    p60: float
    p90: float
    s_max: float = 1.35
    s_min: float = 2.0 / 3.0
    alpha: float = 0.5
    beta: float = 1.5

    def scale(self, sigma: np.ndarray) -> np.ndarray:
        """(m,) float64 s(sigma)."""
        return radius_scale(
            sigma,
            (self.p10, self.p40, self.p60, self.p90),
            s_max=self.s_max,
            s_min=self.s_min,
            alpha=self.alpha,
            beta=self.beta,
        )

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}


def fit_schedule(sigma: np.ndarray, **knobs: float) -> RadiusSchedule:
    """The schedule of a cloud: the 10/40/60/90th percentiles of its sigma.

    Parameters
    ----------
    sigma : (m,) float, m >= 1
    **knobs
        ``s_max``, ``s_min``, ``alpha``, ``beta`` overrides.
    """
    sigma = np.asarray(sigma, dtype=np.float64)
    if sigma.ndim != 1 or len(sigma) == 0:
        raise ValueError(f"sigma must be a non-empty (m,) array, got {sigma.shape}")
    p10, p40, p60, p90 = np.percentile(sigma, [10, 40, 60, 90])
    return RadiusSchedule(float(p10), float(p40), float(p60), float(p90), **knobs)


def radius_scale(
    sigma: np.ndarray,
    percentiles: tuple[float, float, float, float],
    *,
    s_max: float = 1.35,
    s_min: float = 2.0 / 3.0,
    alpha: float = 0.5,
    beta: float = 1.5,
) -> np.ndarray:
    """The piecewise scale s(sigma).

    Parameters
    ----------
    sigma : (m,) float
    percentiles : (p10, p40, p60, p90)
        Non-decreasing.
    s_max, s_min : float
        Scale below p10 and above p90.
    alpha, beta : float
        Exponents of the ramps p10 -> p40 and p60 -> p90.

    Returns
    -------
    (m,) float64
        s_max for sigma <= p10; (1 - g1) s_max + g1 with g1 = ((sigma - p10) /
        (p40 - p10))^alpha up to p40; 1 up to p60; 1 - (1 - s_min) g2 with
        g2 = ((sigma - p60) / (p90 - p60))^beta up to p90; s_min above. A ramp of
        zero width (equal percentiles) is a step.
    """
    p10, p40, p60, p90 = (float(v) for v in percentiles)
    if not p10 <= p40 <= p60 <= p90:
        raise ValueError(f"percentiles must be non-decreasing, got {percentiles}")
    s = np.asarray(sigma, dtype=np.float64)
    w1 = max(p40 - p10, np.finfo(float).tiny)
    w2 = max(p90 - p60, np.finfo(float).tiny)
    g1 = np.clip((s - p10) / w1, 0.0, 1.0) ** alpha
    g2 = np.clip((s - p60) / w2, 0.0, 1.0) ** beta
    out = np.ones_like(s)
    out = np.where((s > p60) & (s < p90), 1.0 - (1.0 - s_min) * g2, out)
    out = np.where(s >= p90, s_min, out)
    out = np.where((s > p10) & (s < p40), (1.0 - g1) * s_max + g1, out)
    # last, so that a degenerate cloud (all sigma equal, e.g. a plane) gets s_max
    out = np.where(s <= p10, s_max, out)
    return out
