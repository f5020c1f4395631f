"""Issue 13: an auto grid whose data supports a finer voxel than one
``max_resolution`` grid goes to tiles (bounded by ``max_auto_tiles``) and says
so in the report; an explicit resolution, ``--voxel`` or ``max_auto_tiles 0``
override. The network and DCUDF are the fast stand-ins of test_reconstruct."""

from __future__ import annotations

import json

import numpy as np
import pytest

import pipeline.reconstruct as R
from pipeline.cli import main
from pipeline.config import ConfigError, ReconstructConfig
from pipeline.io import PointCloud
from pipeline.queries import Grid
from pipeline.tiling.auto import TILE_GAIN, choose_tiling

#: One tile's grid here: small (quick), with a core (76 voxels) past twice the
#: 28-voxel overlap of the automatic tiles (the data-scaled radius up to 3 r0).
MAX_RES = 144
OFFSET = np.array([500_000.0, 4_000_000.0, 100.0])


def _sheet(n: int = 12_000, seed: int = 0) -> np.ndarray:
    """A gently curved 30 x 10 m sheet: its spacing (~0.2 m) supports a voxel
    (~0.1 m) far finer than a 144 grid over 30 m (0.23 m)."""
    rng = np.random.default_rng(seed)
    xy = rng.random((n, 2)) * [30.0, 10.0]
    z = 0.4 * np.sin(xy[:, 0] / 5.0)
    return np.column_stack([xy, z])


def _cloud(pts: np.ndarray) -> PointCloud:
    return PointCloud.from_array(pts + OFFSET, source="sheet")


def _cfg(**kw) -> ReconstructConfig:
    return ReconstructConfig.from_flat(max_resolution=MAX_RES, device="cpu", **kw)


def test_auto_grid_past_the_cap_goes_tiled_and_says_so(standins):
    # the cost cap (occupied voxels over one grid's) raised: the tile cap bites
    res = R.reconstruct(_cloud(_sheet()), _cfg(max_auto_tiles=4, max_auto_cost=10))
    g = res.report["grid"]
    assert g["tiled"] is True and g["resolution"] == "auto"
    assert g["reason"].startswith("tiled: the data supports voxel")
    assert f"max_resolution {MAX_RES}" in g["reason"]
    assert 2 <= g["tiles"] <= 4 == res.report["options"]["max_auto_tiles"]
    assert g["tile_resolution"] == g["resolution_used"] == MAX_RES
    # the finest voxel within the cap: coarser than the data's, finer than one grid
    assert g["data_voxel"] <= g["voxel"] <= g["grid_voxel"] / TILE_GAIN
    assert 1 < g["cost"] <= 10 and "max_auto_cost 10" in g["reason"]
    plan = res.report["tiling"]["plan"]
    assert plan["voxel"] == pytest.approx(g["voxel"]) and plan["resolution"] == MAX_RES
    assert res.report["counts"]["tiles"] == g["tiles"]
    # the single-grid report's keys, flat numbers where the worker reads them
    assert {"read", "patch", "udf", "extract", "total"} <= set(res.report["timings"])
    assert all(isinstance(v, float) for v in res.report["timings"].values())
    assert all(isinstance(v, int) for v in res.report["counts"].values())
    assert res.report["self_check"]["coverage"] > 0.9
    json.dumps(res.report)
    # one mesh in the input frame (the offset put back)
    assert len(res.faces) > 1000
    assert np.allclose(res.vertices.min(axis=0)[:2], OFFSET[:2], atol=1.0)


def test_given_resolution_or_no_tiles_keep_one_grid(standins):
    cloud = _cloud(_sheet())
    given = R.reconstruct(cloud, _cfg(resolution=MAX_RES, max_auto_tiles=4, max_auto_cost=10))
    assert given.report["grid"]["reason"] == "given" and "tiling" not in given.report
    off = R.reconstruct(cloud, _cfg(max_auto_tiles=0, max_auto_cost=10))
    assert "tiling" not in off.report and off.report["grid"]["resolution_used"] == MAX_RES
    assert off.report["grid"]["reason"].startswith(f"the maximum ({MAX_RES})")


def test_no_tiles_when_the_gain_is_small_or_the_grid_too_coarse_for_tiles():
    pts = _sheet() + OFFSET
    h = Grid.for_resolution(MAX_RES).h * 30.0 / 1.0  # about one grid's voxel, metres
    cfg = _cfg(max_auto_cost=10)
    assert choose_tiling(pts, data_voxel=h / 1.2, grid_voxel=h, config=cfg) is None
    assert choose_tiling(pts, data_voxel=h / 3, grid_voxel=h, config=cfg) is not None
    # the cost cap: any finer voxel occupies more cells than one grid's
    assert choose_tiling(pts, data_voxel=h / 3, grid_voxel=h, config=_cfg(max_auto_cost=1)) is None
    small = ReconstructConfig.from_flat(max_resolution=96)  # a 96 tile is nearly all overlap
    assert choose_tiling(pts, data_voxel=h / 3, grid_voxel=h, config=small) is None
    with pytest.raises(ConfigError, match="max_auto_tiles"):
        ReconstructConfig.from_flat(max_auto_tiles=-1)
    with pytest.raises(ConfigError, match="max_auto_cost"):
        ReconstructConfig.from_flat(max_auto_cost=0.5)


def test_cli_voxel_overrides_the_auto_choice(standins, tmp_path):
    np.save(tmp_path / "sheet.npy", _sheet() + OFFSET)
    out = tmp_path / "m.ply"
    args = ["reconstruct", str(tmp_path / "sheet.npy"), "-o", str(out), "--quiet"]
    args += ["--max-resolution", str(MAX_RES), "--device", "cpu", "--max-auto-cost", "10"]
    assert main([*args, "--voxel", "1.0"]) == 0
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["plan"]["voxel"] == 1.0 and report["counts"]["tiles"] == 1


def test_auto_tiles_keep_the_single_grid_radius_cap_and_widen_the_overlap():
    from pipeline.tiling.auto import auto_tile_config
    from pipeline.tiling.plan import overlap_voxels_for, tile_config

    cfg = ReconstructConfig()
    auto = tile_config(auto_tile_config(cfg))
    assert auto.sampling.scale_cap == cfg.sampling.scale_cap == 3.0
    assert tile_config(cfg).sampling.scale_cap == cfg.radius.max_factor  # --voxel tiles
    assert overlap_voxels_for(auto) == 29 and overlap_voxels_for(cfg) == 14
