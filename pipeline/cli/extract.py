"""``geola extract UDF.npy --bounds XMIN YMIN ZMIN XMAX YMAX ZMAX -o MESH.ply``: DCUDF on a grid."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

SUFFIXES = (".ply", ".obj")


def add_parser(subparsers: Any, summary: str) -> argparse.ArgumentParser:
    """Add the ``extract`` sub-command (sets ``func`` -> exit code)."""
    p = subparsers.add_parser(
        "extract",
        help=summary,
        description=summary
        + " The grid is an .npy of shape (n, n, n), axis order x, y, z, holding unsigned"
        " distances in the units of --bounds; site (i, j, k) lies at min + (i, j, k) *"
        " (max - min) / (n - 1). Large values (e.g. 10) mark sites far from the surface."
        " Exit codes: 0 done, 1 no surface in the grid, 2 bad input or option.",
    )
    p.add_argument("udf", help="UDF grid, .npy of shape (n, n, n)")
    p.add_argument(
        "--bounds",
        type=float,
        nargs=6,
        required=True,
        metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
        help="corners of the grid's box (a cube)",
    )
    p.add_argument("-o", "--output", required=True, help="mesh file: .ply or .obj")
    p.add_argument("--no-cut", action="store_true", help="keep the shrunk double cover")
    p.add_argument(
        "--iso", type=float, default=None, help="double-cover level in grid spacings (1.2)"
    )
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda[:i]")
    p.set_defaults(func=run)
    return p


def _fail(msg: str, code: int = 2) -> int:
    print(f"geola extract: error: {msg}", file=sys.stderr)
    return code


def run(args: argparse.Namespace) -> int:
    """Load, extract, write; one-line errors with exit code 2 (1 when nothing is found)."""
    import numpy as np

    src, out = Path(args.udf), Path(args.output)
    if out.suffix.lower() not in SUFFIXES:
        return _fail(f"output {out.name!r} must end in {' or '.join(SUFFIXES)}")
    if not src.is_file():
        return _fail(f"{src}: no such file")
    try:
        udf = np.load(src, allow_pickle=False)
    except (OSError, ValueError) as exc:
        return _fail(f"{src}: not a readable .npy array ({exc})")
    if not isinstance(udf, np.ndarray):
        return _fail(f"{src}: holds several arrays (.npz); give one (n, n, n) .npy")
    bounds = np.asarray(args.bounds, dtype=np.float64).reshape(2, 3)

    from pipeline.extract import extract_mesh

    try:
        res = extract_mesh(udf, bounds, iso=args.iso, cut=not args.no_cut, device=args.device)
    except ValueError as exc:
        return _fail(f"{src}: {exc}")
    except RuntimeError as exc:
        return _fail(f"{src}: {exc}", code=1)
    if len(res.faces) == 0:
        return _fail(f"{src}: the extraction left no faces", code=1)

    import trimesh

    out.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(res.vertices, res.faces, process=False).export(out)
    t = ", ".join(f"{k} {v:.2f} s" for k, v in res.timings.items())
    print(f"{out}: {len(res.vertices)} vertices, {len(res.faces)} faces ({t})")
    return 0
