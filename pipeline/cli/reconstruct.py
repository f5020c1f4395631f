"""``geola reconstruct INPUT -o OUT.{ply,obj,glb}``: a mesh and its JSON report."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from pipeline.meshio import MESH_SUFFIXES
from pipeline.tiling.cli import add_tiling_arguments, run_tiled


def add_parser(subparsers: Any, summary: str) -> argparse.ArgumentParser:
    """Add the ``reconstruct`` sub-command (sets ``func`` -> exit code)."""
    p = subparsers.add_parser(
        "reconstruct",
        help=summary,
        description=summary
        + " Writes the mesh in the input's coordinates and OUTPUT.json (timings, counts,"
        " options, model; metrics with --gt). Exit codes: 0 done, 1 no surface found,"
        " 2 bad input or option.",
    )
    p.add_argument(
        "input", help="point cloud: PLY, XYZ/TXT/CSV, NPY, PCD, LAS/LAZ, E57, KITTI .bin"
    )
    p.add_argument("-o", "--output", required=True, help="mesh file: .ply, .obj or .glb")
    p.add_argument("--mode", choices=("adaptive", "baseline"), default="adaptive")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda[:i]")
    p.add_argument("--resolution", type=int, default=256, help="fine-grid resolution (even)")
    p.add_argument("--weights", default=None, help="network weights (default: shipped)")
    p.add_argument("--gt", default=None, help="GT mesh in the input's frame: adds CD/F1/NC")
    p.add_argument("--r0", type=float, default=None, help="base radius at resolution 256")
    p.add_argument(
        "--refine-threshold",
        type=float,
        default=None,
        help="sigma above which a coarse query refines (negative: no refinement)",
    )
    p.add_argument("--iso", type=float, default=None, help="extraction iso-value in grid spacings")
    p.add_argument("--no-cut", action="store_true", help="skip the min-cut to one layer")
    p.add_argument(
        "--fill",
        choices=("paper", "kink"),
        default=None,
        help="rule for the unevaluated fine sites (adaptive): kink-aware or the paper's means",
    )
    p.add_argument(
        "--outliers",
        choices=("auto", "off"),
        default="auto",
        help="drop stray points before patching (auto, the default) or keep them all (off)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_tiling_arguments(p)
    p.set_defaults(func=run)
    return p


def _options(args: argparse.Namespace) -> Any:
    from pipeline.reconstruct import ReconstructOptions

    o = ReconstructOptions(
        mode=args.mode,
        resolution=args.resolution,
        device=args.device,
        weights=args.weights,
        iso=args.iso,
        cut=not args.no_cut,
        outliers=args.outliers,
    )
    if args.fill is not None:
        o.fill = args.fill
    if args.r0 is not None:
        o.r0 = args.r0
    if args.refine_threshold is not None:
        o.refine_threshold = None if args.refine_threshold < 0 else args.refine_threshold
    o.validate()
    return o


def run(args: argparse.Namespace) -> int:
    """Reconstruct, write the mesh and the report; one-line errors on stderr."""
    from pipeline.io import PointCloudError
    from pipeline.reconstruct import ReconstructionError, reconstruct, save_mesh

    out = Path(args.output)
    if out.suffix.lower() not in MESH_SUFFIXES:
        return _fail(f"{out.name}: output must end in {', '.join(MESH_SUFFIXES)}", 2)
    if args.gt is not None and not Path(args.gt).is_file():
        return _fail(f"{args.gt}: no such GT mesh", 2)
    try:
        options = _options(args)
    except ValueError as exc:
        return _fail(str(exc), 2)
    bar = None if args.quiet else _bar()
    if args.voxel is not None:
        return run_tiled(args, options, bar)
    try:
        result = reconstruct(args.input, options, progress=bar, gt=args.gt)
    except PointCloudError as exc:
        return _fail(str(exc), 2, bar)
    except ReconstructionError as exc:
        return _fail(str(exc), 1, bar)
    except ValueError as exc:  # e.g. a CUDA device asked for where there is none
        return _fail(str(exc), 2, bar)
    finally:
        if bar is not None:
            bar.close()
    save_mesh(result.vertices, result.faces, out)
    report = out.with_suffix(".json")
    report.write_text(json.dumps(result.report, indent=2) + "\n")
    t = result.report["timings"]
    c = result.report["counts"]
    print(
        f"{out}: {c['vertices']} vertices, {c['faces']} faces; {c['queries_evaluated']} UDF "
        f"evaluations, {c['queries_filled']} filled; patch {t['patch']:.2f} s, udf "
        f"{t['udf']:.2f} s, extract {t['extract']:.2f} s, total {t['total']:.2f} s; "
        f"report {report}",
        file=sys.stderr,
    )
    return 0


class _Bar:
    """A tqdm bar on stderr driven by (stage, overall fraction) callbacks."""

    def __init__(self) -> None:
        from tqdm import tqdm

        self.tqdm = tqdm(total=1000, file=sys.stderr, unit="‰", leave=False, dynamic_ncols=True)

    def __call__(self, stage: str, fraction: float) -> None:
        self.tqdm.set_description(stage, refresh=False)
        self.tqdm.n = int(round(1000 * fraction))
        self.tqdm.refresh()

    def close(self) -> None:
        self.tqdm.close()


def _bar() -> _Bar:
    return _Bar()


def _fail(message: str, code: int, bar: _Bar | None = None) -> int:
    if bar is not None:
        bar.close()
    line = " ".join(str(message).split())  # one line, whatever the message holds
    print(f"geola reconstruct: error: {line}", file=sys.stderr)
    return code
