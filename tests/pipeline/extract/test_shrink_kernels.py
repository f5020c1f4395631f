"""The compiled CPU shrink (pipeline.extract.shrink_kernels) against the torch loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pipeline.extract.cover import double_cover
from pipeline.extract.interpolate import GridField
from pipeline.extract.optimise import ShrinkSchedule, shrink_cover
from tests.pipeline.extract import shapes as S

DEV = torch.device("cpu")


def _cover(n: int = 40):
    h = 1.0 / (n - 1)
    # an open hemisphere: curved, with a boundary the cover folds around
    v = S.grid(S.hemisphere(0.3), n) / h
    verts, faces = double_cover(v, 1.2)
    return v, verts, faces


@pytest.mark.parametrize(
    "schedule",
    [ShrinkSchedule(), ShrinkSchedule(converged_fraction=0.02), ShrinkSchedule(projections=0)],
    ids=["default", "early-stop", "no-projection"],
)
def test_compiled_shrink_matches_the_torch_loop(schedule: ShrinkSchedule) -> None:
    """Same schedule, same field: the two paths end within float32 rounding of
    each other (not bit-equal: the kernels sum in another order), and stop at
    the same iteration."""
    v, verts, faces = _cover()
    out, its = {}, {}
    for compiled in (False, True):
        s = dataclasses.replace(schedule, compiled=compiled)
        stats: dict = {}
        out[compiled] = shrink_cover(
            verts, faces, GridField(v, np.zeros(3, int), device=DEV), schedule=s, device=DEV,
            stats=stats,
        )  # fmt: skip
        its[compiled] = stats["iterations"]
    moved = np.linalg.norm(out[False] - verts, axis=1)
    assert moved.mean() > 0.5  # the cover did move in (from 1.2 cells out)
    diff = np.linalg.norm(out[True] - out[False], axis=1)
    assert diff.max() < 2e-3, diff.max()
    assert its[True] == its[False]


def test_compiled_shrink_resumes_where_the_torch_loop_resumes() -> None:
    """The retry path (state kept, rest of the schedule) through the kernels."""
    v, verts, faces = _cover()
    early = ShrinkSchedule(converged_fraction=0.05)
    state: dict = {}
    stats: dict = {}
    field = GridField(v, np.zeros(3, int), device=DEV)
    shrink_cover(verts, faces, field, device=DEV, schedule=early, state=state, stats=stats)
    assert stats["iterations"] < early.iterations
    resumed = shrink_cover(verts, faces, field, device=DEV, schedule=early, state=state)
    whole = shrink_cover(
        verts, faces, GridField(v, np.zeros(3, int), device=DEV),
        schedule=dataclasses.replace(early, converged_fraction=0.0, compiled=False), device=DEV,
    )  # fmt: skip
    assert np.abs(resumed - whole).max() < 2e-3


def test_schedules_the_kernels_do_not_cover_run_the_torch_loop() -> None:
    """A cubic switch or a centroid term is not in the kernels: those schedules
    give the same result with ``compiled`` on or off (both the torch loop)."""
    v, verts, faces = _cover(32)
    s = ShrinkSchedule(iterations=20, cubic_from=10, centroids_from=5, projections=0)
    a = shrink_cover(verts, faces, GridField(v, np.zeros(3, int), device=DEV), schedule=s,
                     device=DEV)  # fmt: skip
    b = shrink_cover(
        verts, faces, GridField(v, np.zeros(3, int), device=DEV),
        schedule=dataclasses.replace(s, compiled=False), device=DEV,
    )  # fmt: skip
    assert np.array_equal(a, b)
