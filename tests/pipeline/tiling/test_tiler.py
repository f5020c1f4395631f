"""The streaming tiler: every point lands in exactly the tiles whose grid box holds it."""

from __future__ import annotations

import json

import laspy
import numpy as np
import pytest

from pipeline.config import ReconstructConfig
from pipeline.tiling import ScanSourceError, TileManifest, open_scan, plan_tiles, tile_scan
from pipeline.tiling.plan import overlap_voxels_for


def _cloud(n: int = 20_000, seed: int = 0) -> np.ndarray:
    """Points in a 3 x 2 x 1 box far from the origin (a georeferenced scan)."""
    rng = np.random.default_rng(seed)
    return rng.uniform([0, 0, 0], [3.0, 2.0, 1.0], size=(n, 3)) + [512_000.0, 6_100_000.0, 40.0]


def _expected(points: np.ndarray, manifest: TileManifest) -> dict[str, np.ndarray]:
    """Brute force: for each tile, the rows of the points inside its points box."""
    plan = manifest.plan
    rel = points - plan.offset
    out = {}
    for tile in plan.tiles():
        inside = np.all((rel >= tile.points[0]) & (rel < tile.points[1]), axis=1)
        if inside.any():
            out[tile.name] = rel[inside]
    return out


def _rows(a: np.ndarray) -> np.ndarray:
    return a[np.lexsort(a.T[::-1])]


def _check(points: np.ndarray, manifest: TileManifest) -> None:
    expected = _expected(points, manifest)
    got = {e.name: manifest.points(e) for e in manifest.tiles}
    assert sorted(got) == sorted(expected)
    for name, pts in got.items():
        assert pts.dtype == np.float64 and pts.shape[1] == 3
        np.testing.assert_array_equal(_rows(pts), _rows(expected[name]))
    # every point is in its own core tile, so the sum covers the scan at least once
    assert sum(e.n_points for e in manifest.tiles) >= len(points)


def test_npy_points_go_to_every_overlapping_tile(tmp_path):
    pts = _cloud()
    np.save(tmp_path / "scan.npy", pts)
    m = tile_scan(
        tmp_path / "scan.npy",
        tmp_path / "tiles",
        voxel=0.02,
        config=ReconstructConfig.from_flat(resolution=64),
        overlap_voxels=8,
        chunk_size=3_001,
    )
    assert m.plan.shape[0] >= 2 and m.plan.shape[1] >= 2  # borders really are crossed
    _check(pts, m)
    # points near a core face are duplicated into the neighbour
    assert sum(e.n_points for e in m.tiles) > len(pts)


def test_membership_counts_match_overlap_geometry():
    """A point at distance d < overlap from one core face is in exactly 2 tiles,
    near an edge 4, near a corner 8; deep inside a core 1."""
    plan = plan_tiles(
        np.array([[0, 0, 0], [10, 10, 10.0]]),
        voxel=0.1,
        config=ReconstructConfig.from_flat(resolution=96),
    )
    c, o = plan.core_size, plan.overlap
    probes = np.array(
        [
            [c / 2, c / 2, c / 2],  # deep in core (0,0,0)
            [c - o / 2, c / 2, c / 2],  # near the x face
            [c + o / 2, c - o / 2, c / 2],  # near an x-y edge
            [c - o / 2, c + o / 2, c - o / 3],  # near a corner
            [c + 1.5 * o, c / 2, c / 2],  # just outside the neighbour's overlap
        ]
    )
    pid, tid = plan.assign(probes)
    counts = np.bincount(pid, minlength=len(probes))
    np.testing.assert_array_equal(counts, [1, 2, 4, 8, 1])
    # the corner probe's tiles are exactly the 2x2x2 block around the corner
    corner = sorted(plan.unravel(t) for t in tid[pid == 3])
    assert corner == sorted((i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1))


def test_las_and_laz_stream_in_chunks(tmp_path):
    pts = _cloud(8_000, seed=1)
    for suffix in (".las", ".laz"):
        header = laspy.LasHeader(point_format=3, version="1.2")
        header.scales = np.array([0.0001, 0.0001, 0.0001])
        header.offsets = np.floor(pts.min(axis=0))
        las = laspy.LasData(header)
        las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
        path = tmp_path / f"scan{suffix}"
        las.write(path)
        stored = np.stack([laspy.read(path).x, laspy.read(path).y, laspy.read(path).z], axis=1)
        m = tile_scan(
            path,
            tmp_path / f"tiles{suffix}",
            voxel=0.03,
            config=ReconstructConfig.from_flat(resolution=48),
            overlap_voxels=6,
            chunk_size=1_000,
        )
        assert m.format == suffix[1:] and m.n_read == len(pts) and m.streamed
        _check(stored, m)


def test_binary_ply_is_memory_mapped(tmp_path):
    pts = _cloud(5_000, seed=2)
    rec = np.zeros(len(pts), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("i", "u1")])
    rec["x"], rec["y"], rec["z"] = pts.T
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n"
        "property double x\nproperty double y\nproperty double z\nproperty uchar i\n"
        "end_header\n"
    ).encode()
    path = tmp_path / "scan.ply"
    path.write_bytes(header + rec.tobytes())
    src = open_scan(path)
    assert src.streamed and src.n_points == len(pts)
    m = tile_scan(
        src,
        tmp_path / "tiles",
        voxel=0.03,
        config=ReconstructConfig.from_flat(resolution=48),
        overlap_voxels=6,
        chunk_size=777,
    )
    _check(pts, m)


def test_small_buffer_and_nonfinite_rows(tmp_path):
    pts = _cloud(6_000, seed=3)
    bad = pts.copy()
    bad[::100] = np.nan
    np.save(tmp_path / "scan.npy", bad)
    m = tile_scan(
        tmp_path / "scan.npy",
        tmp_path / "tiles",
        voxel=0.03,
        config=ReconstructConfig.from_flat(resolution=48),
        overlap_voxels=6,
        chunk_size=500,
        buffer_bytes=10_000,
    )
    assert m.n_read == len(pts) and m.n_nonfinite == len(pts[::100])
    _check(bad[np.all(np.isfinite(bad), axis=1)], m)
    # the manifest round-trips, offset in full float64
    again = TileManifest.load(tmp_path / "tiles")
    np.testing.assert_array_equal(again.plan.offset, m.plan.offset)
    assert [e.name for e in again.tiles] == [e.name for e in m.tiles]
    data = json.loads((tmp_path / "tiles" / "manifest.json").read_text())
    assert data["plan"]["offset"][0] == pytest.approx(512_000.0, abs=0.1)
    assert not list((tmp_path / "tiles").glob(".tile_*"))


def test_voxel_from_spacing(tmp_path):
    # a 1 cm grid on a plane: median spacing 0.01
    g = np.stack(np.meshgrid(np.arange(300), np.arange(300), indexing="ij"), -1).reshape(-1, 2)
    pts = np.column_stack([g * 0.01, np.zeros(len(g))])
    np.save(tmp_path / "plane.npy", pts)
    m = tile_scan(
        tmp_path / "plane.npy",
        tmp_path / "tiles",
        config=ReconstructConfig.from_flat(resolution=96),
    )
    assert m.plan.voxel == pytest.approx(0.015, rel=1e-6)


def test_overlap_covers_twice_the_largest_patch_radius():
    # at resolution 256 the pipeline's grid spans 1.04 unit-cube units = 254 voxels
    cfg = ReconstructConfig()
    ov = overlap_voxels_for(cfg, extra_voxels=0)
    assert ov * 1.04 / 254 >= 2 * 1.35 * 0.018
    assert (ov - 1) * 1.04 / 254 < 2 * 1.35 * 0.018
    assert overlap_voxels_for(cfg) == ov + 2 == 14
    # r0 scales as 256 / R: the same number of voxels at every resolution
    assert abs(overlap_voxels_for(cfg.replace(resolution=64), extra_voxels=0) - ov) <= 1


@pytest.mark.parametrize("flat", [{"r0": 0.03}, {"s_max": 2.0}, {"r0": 0.03, "s_max": 1.8}])
def test_tiled_overlap_follows_the_configured_radius(tmp_path, flat):
    """The tile overlap comes from the run's own r0 and s_max: with r0 = 0.03 it
    must cover 2 x 1.35 x 0.03 (22 voxels at 256 with the seam allowance), not 14 (the
    tiler once planned with its own copy of the defaults)."""
    cfg = ReconstructConfig.from_flat(flat)
    np.save(tmp_path / "c.npy", _cloud(2000))
    m = tile_scan(tmp_path / "c.npy", tmp_path / "tiles", voxel=0.02, config=cfg)
    h = 1.04 / 254  # one voxel, unit-cube units at 256
    need = 2 * cfg.radius.r0 * max(cfg.radius.s_max, 1.0)
    assert m.plan.overlap_voxels * h >= need + 2 * h - 1e-12
    assert m.plan.overlap_voxels > overlap_voxels_for(ReconstructConfig())
    if flat == {"r0": 0.03}:
        assert m.plan.overlap_voxels == 22  # 20 for the radius, 2 for the seam smoothing


def test_invalid_input(tmp_path):
    with pytest.raises(ValueError, match="voxel"):
        plan_tiles(np.zeros((2, 3)), voxel=0.0)
    with pytest.raises(ValueError, match="core"):
        plan_tiles(
            np.zeros((2, 3)),
            voxel=0.1,
            config=ReconstructConfig.from_flat(resolution=16),
            overlap_voxels=3,
        )
    with pytest.raises(ScanSourceError, match="no such file"):
        open_scan(tmp_path / "missing.laz")
    np.save(tmp_path / "flat.npy", np.zeros(10))
    with pytest.raises(ScanSourceError, match=r"\(n, >=3\)"):
        open_scan(tmp_path / "flat.npy")
    np.save(tmp_path / "ok.npy", _cloud(100))
    tile_scan(
        tmp_path / "ok.npy",
        tmp_path / "t",
        voxel=0.1,
        config=ReconstructConfig.from_flat(resolution=32),
        overlap_voxels=4,
    )
    with pytest.raises(FileExistsError):
        tile_scan(
            tmp_path / "ok.npy",
            tmp_path / "t",
            voxel=0.1,
            config=ReconstructConfig.from_flat(resolution=32),
            overlap_voxels=4,
        )


def test_a_las_cloud_already_read_is_not_read_again(tmp_path, monkeypatch):
    """``ScanSource.from_array`` of a LAS/LAZ cloud ``reconstruct`` has read keeps
    the format as a label: its bounds and chunks come from memory, not from a file
    of that name in the working folder (``geola reconstruct /dir/scan.laz`` going
    to automatic tiles died with FileNotFoundError there)."""
    from pipeline.tiling.sources import ScanSource

    monkeypatch.chdir(tmp_path)  # no scan.laz here
    pts = np.random.default_rng(0).uniform(0, 10, (1000, 3))
    src = ScanSource.from_array(pts, name="scan.laz", format="laz")
    np.testing.assert_allclose(src.bounds(), [pts.min(0), pts.max(0)])
    np.testing.assert_allclose(np.concatenate(list(src.chunks(300))), pts)
