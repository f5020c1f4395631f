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
        " options, model, self-check; metrics with --gt). Exit codes: 0 done, 1 no surface"
        " found, 2 bad input or option, 3 mesh written but degraded (its self-check failed:"
        " too little of the input near the mesh, or layers not separated).",
    )
    p.add_argument(
        "input", help="point cloud: PLY, XYZ/TXT/CSV, NPY, PCD, LAS/LAZ, E57, KITTI .bin"
    )
    p.add_argument("-o", "--output", required=True, help="mesh file: .ply, .obj or .glb")
    p.add_argument("--gt", default=None, help="GT mesh in the input's frame: adds CD/F1/NC")
    add_config_arguments(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_tiling_arguments(p)
    p.set_defaults(func=run)
    return p


#: Default of every config flag: "not given", so the config's own default applies.
_UNSET: Any = argparse.SUPPRESS


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """One flag per option of :data:`pipeline.config.OPTIONS` (``--s-max`` for
    ``s_max``), defaults and help from the config, so a new option is a flag
    without touching this file. Flags left out keep the config's default."""
    from enum import Enum
    from typing import get_args

    from pipeline.config import OPTIONS

    g = p.add_argument_group("reconstruction options (defaults: pipeline/config.py)")
    for opt in OPTIONS.values():
        flag = "--" + opt.name.replace("_", "-")
        shown = opt.default.value if isinstance(opt.default, Enum) else opt.default
        help_ = f"{opt.help} (default: {shown})".replace("%", "%%")
        kinds = [t for t in get_args(opt.type) if t is not type(None)] or [opt.type]
        kind = int_or_word if set(kinds) == {int, str} else kinds[0]
        if kind is bool:  # on by default: --no-cut turns it off; off: --robust-sigma on
            on = bool(opt.default)
            g.add_argument(
                ("--no-" if on else "--") + opt.name.replace("_", "-"),
                dest=opt.name,
                action="store_const",
                const=not on,
                default=_UNSET,
                help=f"turn {'off' if on else 'on'}: {opt.help}".replace("%", "%%"),
            )
        elif isinstance(kind, type) and issubclass(kind, Enum):
            g.add_argument(
                flag, dest=opt.name, choices=[m.value for m in kind], help=help_, default=_UNSET
            )
        elif kind is tuple or getattr(kind, "__origin__", None) is tuple:
            g.add_argument(
                flag,
                dest=opt.name,
                type=float,
                nargs=len(get_args(kind)),
                help=help_,
                default=_UNSET,
            )
        elif type(None) in get_args(opt.type):
            g.add_argument(
                flag,
                dest=opt.name,
                type=_optional(kind),
                help=help_ + "; none: off",
                default=_UNSET,
            )
        else:
            g.add_argument(flag, dest=opt.name, type=kind, help=help_, default=_UNSET)


def int_or_word(text: str) -> int | str:
    """An integer, or a word such as "auto" (the config says which words)."""
    try:
        return int(text)
    except ValueError:
        return text.strip().lower()


def _optional(kind: type) -> Any:
    """A parser for an optional option: 'none' (or a negative number, as
    ``--refine-threshold -1`` always meant) is None."""

    def parse(text: str) -> Any:
        if text.strip().lower() in ("none", "off"):
            return None
        value = kind(text)
        return None if isinstance(value, int | float) and value < 0 else value

    return parse


def config_from_args(args: argparse.Namespace) -> Any:
    """The :class:`ReconstructConfig` of parsed flags (ConfigError on a bad one)."""
    from pipeline.config import OPTIONS, ReconstructConfig

    given = {n: getattr(args, n) for n in OPTIONS if getattr(args, n, _UNSET) is not _UNSET}
    if isinstance(given.get("sigma_percentiles"), list):
        given["sigma_percentiles"] = tuple(given["sigma_percentiles"])
    return ReconstructConfig.from_flat(given)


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
        options = config_from_args(args)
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
    return report_check(result.report)


#: Exit code of a run that wrote a mesh whose self-check failed (degraded).
EXIT_DEGRADED = 3


def report_check(report: dict) -> int:
    """Print the self-check line (and a warning when degraded); the exit code."""
    sc = report.get("self_check") or {}
    if not sc:
        return 0
    print(
        f"self-check: {100 * sc['coverage']:.1f} % of the input points within "
        f"{sc['tolerance']:.4g} of the mesh, {100 * sc['precision']:.1f} % of the mesh near "
        f"the points: {sc['status']}",
        file=sys.stderr,
    )
    if sc["status"] == "ok":
        return 0
    for reason in sc["reasons"]:
        print(f"geola reconstruct: warning: degraded result: {reason}", file=sys.stderr)
    return EXIT_DEGRADED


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
