"""The ``--voxel`` tiled mode of ``geola reconstruct``: its options and its run.

Kept here so the reconstruct command needs three lines to offer it::

    from pipeline.tiling.cli import add_tiling_arguments, run_tiled
    add_tiling_arguments(p)                                       # in add_parser
    if args.voxel is not None: return run_tiled(args, options, bar)   # in run()
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def add_tiling_arguments(p: argparse.ArgumentParser) -> None:
    """Add --voxel, --workers and --tile-meshes to a reconstruct parser."""
    g = p.add_argument_group("tiled reconstruction (large scans)")
    g.add_argument(
        "--voxel",
        type=float,
        default=None,
        help="reconstruct in tiles at this site spacing in input units (0.01 = 1 cm for "
        "metres); 0 = from the point spacing. Each tile is one --resolution grid.",
    )
    g.add_argument("--workers", type=int, default=1, help="tile processes with --voxel")
    g.add_argument(
        "--tile-meshes",
        default=None,
        metavar="DIR",
        help="with --voxel: also write one PLY per tile and tiles.json to DIR",
    )


def run_tiled(args: argparse.Namespace, options: Any, bar: Any = None) -> int:
    # options: the ReconstructConfig of the flags (its resolution is one tile's grid)
    """Run :func:`reconstruct_tiled` for parsed reconstruct arguments; write the
    mesh and OUTPUT.json; return the exit code (0 done, 1 a tile or the merge
    failed, 2 bad input)."""
    from pipeline.config import ConfigError, check_voxel
    from pipeline.io import PointCloudError
    from pipeline.meshio import save_mesh
    from pipeline.tiling.run import TileError, reconstruct_tiled
    from pipeline.tiling.sources import ScanSourceError

    out = Path(args.output)
    try:
        voxel = None if args.voxel == 0 else check_voxel(args.voxel)
    except ConfigError as exc:
        return _fail(f"--voxel: {exc} (0: from the point spacing)", 2, bar)
    try:
        result = reconstruct_tiled(
            args.input,
            voxel=voxel,
            config=options,
            workers=args.workers,
            tile_meshes=args.tile_meshes,
            progress=bar,
        )
    except (PointCloudError, ScanSourceError) as exc:
        return _fail(str(exc), 2, bar)
    except TileError as exc:
        return _fail(str(exc), 1, bar)
    except ValueError as exc:
        return _fail(str(exc), 2, bar)
    finally:
        if bar is not None:
            bar.close()
    if len(result.faces) == 0:
        return _fail(f"{args.input}: no tile produced a surface", 1)
    save_mesh(result.vertices, result.faces, out)
    report = out.with_suffix(".json")
    report.write_text(json.dumps(result.report, indent=2, default=str) + "\n")
    t, c, m = result.report["timings"], result.report["counts"], result.report["merge"]
    print(
        f"{out}: {c['vertices']} vertices, {c['faces']} faces from {c['tiles']} tiles "
        f"(voxel {result.report['plan']['voxel']:.4g}); tile {t['tile']:.1f} s, reconstruct "
        f"{t['reconstruct']:.1f} s, merge {t['merge']:.1f} s, total {t['total']:.1f} s; "
        f"open seam edges {m['seam_boundary_edges']}; report {report}",
        file=sys.stderr,
    )
    return 0


def _fail(message: str, code: int, bar: Any = None) -> int:
    if bar is not None:
        bar.close()
    print(f"geola reconstruct: error: {' '.join(str(message).split())}", file=sys.stderr)
    return code
