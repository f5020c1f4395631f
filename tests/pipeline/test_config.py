"""The one configuration: defaults, validation at construction, flat views, CLI flags."""

from __future__ import annotations

import argparse
import math

import pytest

from pipeline.config import (
    OPTIONS,
    ConfigError,
    Mode,
    ReconstructConfig,
    check_resolution,
    check_voxel,
)
from pipeline.device import check_device, resolve_device


def test_defaults_and_derived_values():
    cfg = ReconstructConfig()
    assert cfg.mode is Mode.ADAPTIVE and cfg.resolution == 256
    assert cfg.r0 == pytest.approx(0.018)
    assert cfg.replace(resolution=128).r0 == pytest.approx(0.036)
    # the data-scaled radius may reach scale_cap x r0; without it r0 s_max (adaptive), r0
    assert cfg.max_patch_radius == pytest.approx(0.018 * 3.0)
    paper = cfg.replace(scale_k=0)
    assert paper.max_patch_radius == pytest.approx(0.018 * 1.35)
    assert paper.replace(mode="baseline").max_patch_radius == pytest.approx(0.018)


def test_flat_round_trip_and_frozen():
    cfg = ReconstructConfig.from_flat(
        mode="baseline", resolution=64, sigma_percentiles=[0, 0.01, 0.02, 0.05]
    )
    assert ReconstructConfig.from_flat(cfg.to_flat()) == cfg
    assert set(cfg.to_flat()) == set(OPTIONS)
    with pytest.raises(AttributeError):
        cfg.mode = Mode.ADAPTIVE  # type: ignore[misc]


@pytest.mark.parametrize(
    "flat, match",
    [
        ({"resolution": 17}, "even"),
        ({"resolution": 6}, "even"),
        ({"resolution": True}, "even"),
        ({"mode": "fast"}, "mode"),
        ({"r0": -1.0}, "r0"),
        ({"r0": math.inf}, "r0"),
        ({"s_max": 0.5}, "s_max"),
        ({"fill": "mean"}, "fill"),
        ({"iso": 0}, "iso"),
        ({"device": "mps"}, "device"),
        ({"sigma_percentiles": [0.2, 0.1, 0.3, 0.3]}, "sigma_percentiles"),
        ({"nonsense": 1}, "unknown"),
    ],
)
def test_bad_options_are_refused_at_construction(flat, match):
    with pytest.raises(ConfigError, match=match):
        ReconstructConfig.from_flat(flat)


def test_resolution_and_voxel_rules():
    assert check_resolution(128) == 128 and check_resolution("64") == 64
    with pytest.raises(ConfigError, match="at most 512"):
        check_resolution(1024, maximum=512)
    assert check_voxel(None) is None and check_voxel("auto") == "auto"
    assert check_voxel("0.05") == 0.05
    for bad in (math.inf, -1, 0, math.nan, "Infinity", "x"):
        with pytest.raises(ConfigError, match="voxel"):
            check_voxel(bad)


def test_one_device_rule_for_inference_and_extraction():
    """Inference and extraction resolve devices with the same function, so a name
    one accepts is never refused by the other half-way through a run."""
    from pipeline.extract import dcudf
    from pipeline.udf import infer

    assert infer.resolve_device is resolve_device is dcudf.resolve_device
    assert check_device(" CPU ") == "cpu"
    assert str(resolve_device("cpu")) == "cpu"
    for bad in ("mps", "tpu", "cuda:x", ""):
        with pytest.raises(ValueError, match="unknown device"):
            resolve_device(bad)
    with pytest.raises(ValueError, match="unknown device"):
        infer.UDFPredictor.__init__  # noqa: B018 (the predictor uses the same rule)
        resolve_device("mps")


def test_cli_flags_come_from_the_config():
    from pipeline.cli import reconstruct as cli

    p = cli.add_parser(argparse.ArgumentParser().add_subparsers(), "reconstruct")
    base = cli.config_from_args(p.parse_args(["in.ply", "-o", "o.ply"]))
    assert base == ReconstructConfig()
    args = p.parse_args(
        ["in.ply", "-o", "o.ply", "--mode", "baseline", "--s-max", "1.5", "--no-cut",
         "--refine-threshold", "none", "--sigma-percentiles", "0", "0.01", "0.02", "0.03"]
    )  # fmt: skip
    cfg = cli.config_from_args(args)
    assert cfg.mode is Mode.BASELINE and cfg.radius.s_max == 1.5 and cfg.extract.cut is False
    assert cfg.sampling.refine_threshold is None
    assert cfg.radius.sigma_percentiles == (0.0, 0.01, 0.02, 0.03)
    for name in OPTIONS:  # every option has a flag
        dashed = name.replace("_", "-")  # a boolean on by default: --no-X; off: --X
        flag = f"--no-{dashed}" if OPTIONS[name].default is True else f"--{dashed}"
        assert flag in p.format_help(), flag
    on = cli.config_from_args(p.parse_args(["in.ply", "-o", "o.ply", "--robust-sigma"]))
    assert on.radius.robust_sigma is True and base.radius.robust_sigma is False
