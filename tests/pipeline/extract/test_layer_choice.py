"""Which layer of a cleanly cut sausage is kept (``CutSettings.layer_choice``).

The min-cut splits an open surface's double cover into its two layers, but
which side it returns is wherever its random seed fell. Tiles of one scan
sharing a part then kept different layers (a tube's inner wall in one tile, its
outer in the next: 318 of 656 seam vertices coincided), and on a sparse chair
the side kept missed parts the other had, which the restore then put back as a
second layer (CD x100 0.328 against 0.257 with the other side).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.extract import CutSettings, extract_mesh
from pipeline.extract.cut import _REFERENCE, one_layer
from pipeline.extract.topology import face_adjacency, face_edges
from tests.pipeline.extract import shapes as S

N = 48


def _normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


@pytest.mark.parametrize("choice", ["geometry", "data"])
def test_the_same_layer_whatever_the_seed(choice: str) -> None:
    """A sheet keeps the layer facing the reference direction for every seed,
    and an open tube (a curved shell) its outer, larger layer."""
    sheet = S.grid(S.sheet(), N)
    runs = [
        extract_mesh(
            sheet,
            S.BOUNDS,
            device="cpu",
            cut_settings=CutSettings(seed=seed, layer_choice=choice),
        )
        for seed in range(4)
    ]
    for r in runs:
        facing = _normals(r.vertices, r.faces) @ _REFERENCE
        assert np.mean(facing > 0) > 0.95
        assert np.array_equal(r.vertices, runs[0].vertices)
    tube = S.grid(S.cylinder(), N)
    rims = []
    for seed in range(3):
        r = extract_mesh(
            tube, S.BOUNDS, device="cpu", cut_settings=CutSettings(seed=seed, layer_choice=choice)
        )
        rims.append(np.linalg.norm(r.vertices[:, :2], axis=1).mean())
    assert np.ptp(rims) < 1e-9


def test_seed_rule_stays_selectable() -> None:
    """``seed`` is the old rule: across seeds it keeps both layers of the sheet
    at least once (the reason the default changed)."""
    sheet = S.grid(S.sheet(), N)
    facing = []
    for seed in range(6):
        r = extract_mesh(
            sheet, S.BOUNDS, device="cpu", cut_settings=CutSettings(seed=seed, layer_choice="seed")
        )
        facing.append(np.mean(_normals(r.vertices, r.faces) @ _REFERENCE > 0))
    assert min(facing) < 0.05 and max(facing) > 0.95


def test_data_keeps_the_side_that_covers_the_points() -> None:
    """One layer of a sheet's cover has a hole; points lie over it. ``geometry``
    keeps that layer (it faces the reference), ``data`` the whole other one."""
    h = 1.0 / (N - 1)
    both = extract_mesh(S.grid(S.sheet(), N), S.BOUNDS, device="cpu", cut=False)
    x = (both.vertices - S.BOUNDS[0]) / h  # grid-index units, as the cut sees them
    f = both.faces
    cen = x[f].mean(1)
    centre = (np.array([0.0, 0.0, 0.013]) - S.BOUNDS[0]) / h
    hole = (_normals(x, f) @ _REFERENCE > 0) & (np.linalg.norm(cen - centre, axis=1) < 6.0)
    f = f[~hole]
    rng = np.random.default_rng(0)
    pts = S.sheet().sample(4000, rng)
    sup = (pts - S.BOUNDS[0]) / h
    edges, eoc, _ = face_edges(f)
    adj = face_adjacency(f, eoc)
    kept = {}
    for choice in ("geometry", "data"):
        keep, rep = one_layer(
            x,
            f,
            settings=CutSettings(layer_choice=choice),
            adjacency=adj,
            edges=edges,
            support=sup,
            support_tolerance=2.0,
        )
        kept[choice] = np.mean(_normals(x, f[keep]) @ _REFERENCE > 0)
        used = np.unique(f[keep].ravel())
        d, _ = cKDTree(x[used]).query(sup)
        kept[choice + "_uncovered"] = int(np.sum(d > 2.0))
        if choice == "data":
            assert rep.flipped == 1
    assert kept["geometry"] > 0.95 and kept["geometry_uncovered"] > 50
    assert kept["data"] < 0.2 and kept["data_uncovered"] == 0  # (the rim faces point sideways)
