"""The self-check: known answers, and no sliver reported as a success."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import pipeline.reconstruct as R
from pipeline.config import ReconstructConfig
from pipeline.io import PointCloud
from pipeline.scale import point_spacing
from pipeline.selfcheck import MIN_COVERAGE, self_check


def _plane(n: int = 40, size: float = 1.0) -> trimesh.Trimesh:
    x, y = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n))
    v = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return trimesh.Trimesh(v, np.r_[np.c_[a, b, d], np.c_[a, d, c]], process=False)


def _grid_points(n: int, x1: float = 1.0) -> np.ndarray:
    x, y = np.meshgrid(np.linspace(0, x1, n), np.linspace(0, 1, n))
    return np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]


def test_spacing_is_the_median_4th_neighbour_distance():
    pts = _grid_points(51)  # 0.02 apart: the 4 nearest are the axis neighbours
    assert point_spacing(pts) == pytest.approx(0.02, rel=1e-6)
    # every point doubled (overlapping strips): the 4th neighbour is still 0.02 away,
    # where the nearest one would be 1e-9
    assert point_spacing(np.vstack([pts, pts + 1e-9])) == pytest.approx(0.02, rel=1e-6)


def test_full_cover_is_ok():
    m = _plane()
    sc = self_check(_grid_points(60), m.vertices, m.faces, voxel=0.01)
    assert sc.coverage == 1.0 and sc.precision == pytest.approx(1.0) and sc.ok


def test_half_a_mesh_is_degraded_with_its_reason():
    m = _plane()
    half = m.faces[m.vertices[m.faces].mean(axis=1)[:, 0] < 0.5]
    sc = self_check(_grid_points(60), m.vertices, half, voxel=0.01)
    assert sc.coverage == pytest.approx(0.5, abs=0.06)
    assert sc.status == "degraded" and "input points" in sc.reasons[0]


def test_mesh_far_from_the_points_has_low_precision():
    m = _plane()  # points cover only a tenth of it: most of the area is invented
    sc = self_check(_grid_points(40, x1=0.1), m.vertices, m.faces, voxel=0.01)
    assert sc.coverage == 1.0 and sc.precision < 0.2 and not sc.ok


class NoisyPlaneUDF:
    """|z| plus a spatially random bump of up to ``amplitude``: a field whose
    double cover has holes, the kind that defeated the cut on noisy input at
    the 256 grid (0.2 % of the cover kept at every iso level)."""

    k = 128
    info = {"name": "noisy plane stand-in"}

    def __init__(self, amplitude: float) -> None:
        self.amplitude = amplitude

    def predict(self, queries, patches, *, weights=None, progress=None):
        q = np.asarray(queries, dtype=np.float64)
        hashed = np.modf(np.abs(np.sin(q @ [12.9898, 78.233, 37.719]) * 43758.5453))[0]
        return (np.abs(q[:, 2]) + self.amplitude * hashed).astype(np.float32)


@pytest.mark.parametrize("amplitude", [0.02, 0.05])
def test_a_field_that_defeats_the_cut_is_never_a_silent_success(monkeypatch, amplitude):
    monkeypatch.setattr(R, "_load_predictor", lambda w, d: NoisyPlaneUDF(amplitude))
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.5, 0.5, (20000, 2)), np.zeros(20000)]
    try:
        res = R.reconstruct(
            PointCloud.from_array(pts), ReconstructConfig.from_flat(resolution=96, outliers="off")
        )
    except R.ReconstructionError:
        return  # a failure that says so is an acceptable answer
    sc = res.report["self_check"]
    assert sc["status"] in ("ok", "degraded")
    mesh = trimesh.Trimesh(res.vertices, res.faces, process=False)
    # the truth, measured apart: exact distances from the points to the mesh
    _, d, _ = trimesh.proximity.closest_point(mesh, pts[rng.choice(len(pts), 2000)])
    true_coverage = float(np.mean(d <= sc["tolerance"]))
    if sc["status"] == "ok":  # then it must really be one sheet covering the points
        assert true_coverage >= MIN_COVERAGE
        assert 0.7 < mesh.area < 1.4  # one layer of the unit square, not a sliver, not two
    else:
        assert sc["reasons"]
        assert (
            true_coverage < MIN_COVERAGE
            or not (0.7 < mesh.area < 1.4)
            or any("layers" in r for r in sc["reasons"])
        )
