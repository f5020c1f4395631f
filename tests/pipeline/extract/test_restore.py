"""The put-back of dropped cover faces next to points the cut left bare
(``extract_mesh(restore_tolerance=)``).

Two sheets 1.5-2.5 voxels apart (a plate, a garment's two layers) share one
cover; its cut keeps the layer on one sheet, and the other sheet's points lie
within twice the point spacing of it, the support tolerance of a sparse cloud:
they count as covered and the sheet is lost (the EVAL sparse dress, truck and
featuretype walls, session 12)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.config import ExtractConfig
from pipeline.extract import extract_mesh
from tests.pipeline.extract import shapes as S

N = 48
H = 1.0 / (N - 1)
#: the shipped tolerance, in this grid's units
TOL = ExtractConfig().restore_tolerance * H


@pytest.mark.parametrize("gap", [1.5, 2.5])
def test_the_far_sheet_of_a_thin_plate_comes_back(gap: float) -> None:
    shape = S.two_sheets(gap * H)
    pts = shape.sample(4000, np.random.default_rng(0))
    udf = S.grid(shape, N)

    def bare(restore: float | None) -> tuple[int, int]:
        r = extract_mesh(
            udf,
            S.BOUNDS,
            device="cpu",
            support=pts,
            support_tolerance=4 * H,  # a sparse cloud's: 2 x a spacing of 2 voxels
            restore_tolerance=restore,
        )
        d, _ = cKDTree(r.vertices).query(pts)
        return int(np.sum(d > 1.5 * H)), int(r.info["restored_supported_faces"])

    lost, restored_loose = bare(None)
    assert lost > 1000 and restored_loose == 0  # one sheet's points: the old rule
    left, restored = bare(TOL)
    assert left == 0 and restored > 1000


def test_a_single_sheet_gets_no_second_layer() -> None:
    """Where the kept layer lies on all the points nothing is put back."""
    shape = S.sheet()
    pts = shape.sample(4000, np.random.default_rng(0))
    r = extract_mesh(
        S.grid(shape, N),
        S.BOUNDS,
        device="cpu",
        support=pts,
        support_tolerance=4 * H,
        restore_tolerance=TOL,
    )
    assert r.info["restored_supported_faces"] == 0
