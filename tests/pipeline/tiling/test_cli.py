"""``geola reconstruct --voxel``: the options reach the tiled run; bad values exit 2."""

from __future__ import annotations

import numpy as np

from pipeline.cli import build_parser, main


def test_voxel_options_parse():
    args = build_parser().parse_args(
        [
            "reconstruct",
            "scan.laz",
            "-o",
            "m.ply",
            "--voxel",
            "0.02",
            "--workers",
            "2",
            "--tile-meshes",
            "tiles",
        ]
    )
    assert args.voxel == 0.02 and args.workers == 2 and args.tile_meshes == "tiles"
    plain = build_parser().parse_args(["reconstruct", "scan.laz", "-o", "m.ply"])
    assert plain.voxel is None  # untiled by default


def test_bad_voxel_and_missing_file_exit_2(tmp_path, capsys):
    np.save(tmp_path / "p.npy", np.random.default_rng(0).random((50, 3)))
    out = str(tmp_path / "m.ply")
    assert (
        main(["reconstruct", str(tmp_path / "p.npy"), "-o", out, "--voxel", "-1", "--quiet"]) == 2
    )
    assert "voxel must be a finite positive length" in capsys.readouterr().err
    missing = str(tmp_path / "none.laz")
    assert main(["reconstruct", missing, "-o", out, "--voxel", "0.02", "--quiet"]) == 2
    assert "no such file" in capsys.readouterr().err
