"""Trimming surface no point supports: small gaps close, wide ones open."""

from __future__ import annotations

import numpy as np

from pipeline.trim import trim_unsupported


def _grid_mesh(x0: float, x1: float, y0: float, y1: float, step: float):
    xs, ys = np.arange(x0, x1 + 1e-9, step), np.arange(y0, y1 + 1e-9, step)
    gx, gy = np.meshgrid(xs, ys)
    v = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    i = np.arange(gx.size).reshape(gx.shape)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return v, np.r_[np.c_[a, b, d], np.c_[a, d, c]]


def test_wide_gap_opens_small_gap_stays():
    v, f = _grid_mesh(-2, 2, -0.5, 0.5, 0.02)
    rng = np.random.default_rng(0)
    xy = rng.uniform([-2, -0.5], [2, 0.5], (40_000, 2))
    # points everywhere but in a 0.06-wide slit at x = -1 and a 1.0-wide gap at x = +1
    keep = ~((np.abs(xy[:, 0] + 1) < 0.03) | (np.abs(xy[:, 0] - 1) < 0.5))
    pts = np.c_[xy[keep], np.zeros(keep.sum())]
    out_v, out_f, info = trim_unsupported(v, f, pts, distance=0.1)
    cen = out_v[out_f].mean(axis=1)
    assert info["removed_faces"] > 0
    assert not (np.abs(cen[:, 0] - 1) < 0.35).any()  # the wide gap is open
    slit = np.abs(v[f].mean(axis=1)[:, 0] + 1) < 0.03
    assert slit.sum() > 100
    assert (np.abs(cen[:, 0] + 1) < 0.03).sum() == slit.sum()  # the slit is bridged
    assert len(out_f) + info["removed_faces"] == len(f)
