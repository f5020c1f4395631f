"""``geola eval``: run the evaluation suite (ours and peers) and write tables and plots."""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Callable
from pathlib import Path


def _int_or_word(text: str) -> int | str:
    from pipeline.cli.reconstruct import _int_or_word as parse

    return parse(text)


def _shared_data() -> Path:
    for c in (os.environ.get("GEOLA_SHARED", ""), "../shared", "/work/shared"):
        if c and (Path(c) / "data" / "meshes").is_dir():
            return Path(c) / "data"
    raise SystemExit("geola eval: shared data not found; set GEOLA_SHARED or pass --meshes")


def add_parser(subparsers, summary: str) -> argparse.ArgumentParser:
    """Add the ``eval`` sub-command."""
    from pipeline.evaluation.scans import SCAN_METHODS
    from pipeline.evaluation.shapes import METHODS, SUITES
    from pipeline.metrics import VARIANTS

    p = subparsers.add_parser("eval", help=summary, description=summary)
    p.add_argument(
        "--suite",
        choices=sorted([*SUITES, "scans"]),
        default="dev",
        help="named suite; 'scans' = every real scan with ours, Poisson and BPA, scored "
        "without GT (coverage, precision, p95 / spacing)",
    )
    p.add_argument("--quick", action="store_true", help="same as --suite quick (CI-sized)")
    p.add_argument(
        "--methods",
        nargs="+",
        choices=[*METHODS, *(m for m in SCAN_METHODS if m not in METHODS)],
        help=f"subset of methods (scans suite: {', '.join(SCAN_METHODS)})",
    )
    p.add_argument("--variants", nargs="+", choices=VARIANTS, help="subset of input variants")
    p.add_argument(
        "--shapes",
        nargs="+",
        help="GT mesh stems (default: the suite's); scans suite: scan file names, stems or globs",
    )
    p.add_argument(
        "--resolution",
        type=_int_or_word,
        help="ours' grid resolution, or 'auto' (the data's grid, the product default; "
        "default: the suite's)",
    )
    p.add_argument(
        "--merge",
        type=Path,
        nargs="+",
        default=None,
        help="records.json of earlier runs: their runs of methods this run did not run are "
        "added to the tables (e.g. the peers, which do not depend on our grid)",
    )
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--out", type=Path, help="output folder (default results/<suite>)")
    p.add_argument("--meshes", type=Path, help="GT mesh folder (default shared data/meshes)")
    p.add_argument("--scans", type=Path, help="real scan folder (default shared data/scans)")
    p.add_argument("--no-scans", action="store_true", help="skip the real scans")
    p.add_argument(
        "--budget-min",
        type=float,
        help="start no new (variant, shape) block after this many minutes; the rest is "
        "listed as not run",
    )
    p.add_argument(
        "--peer-timeout",
        type=float,
        help="seconds each peer step (normals, surface) may run before its process is killed "
        "and the run counted as failed (default 300); scans suite: every method's limit",
    )
    p.add_argument(
        "--max-points",
        type=int,
        help="scans suite: subsample scans with more points to this many (seed 0; default 500000)",
    )
    p.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    p.add_argument(
        "--readme",
        type=Path,
        help="also rewrite the results block of this README (between its geola-eval markers)",
    )
    p.add_argument(
        "--report-only",
        action="store_true",
        help="rebuild tables/plots/summary from <out>/records.json without rerunning",
    )
    p.set_defaults(func=_run)
    return p


def _command_line(args: argparse.Namespace, suite: str) -> str:
    """The command as typed (for the report), or a reconstruction of it when called in-process."""
    if sys.argv[1:2] == ["eval"]:
        return "geola eval " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    parts = [f"--suite {suite}"]
    for name in ("methods", "variants", "shapes"):
        if getattr(args, name):
            parts.append(f"--{name} " + " ".join(getattr(args, name)))
    if args.resolution:
        parts.append(f"--resolution {args.resolution}")
    return "geola eval " + " ".join(parts)


def _run_scans(args: argparse.Namespace) -> int:
    """``--suite scans``: every real scan x (ours, poisson, bpa), written to scans.md/.json."""
    from pipeline.evaluation.scans import (
        SCAN_METHODS,
        SCAN_TIMEOUT_S,
        SCANS_BEGIN,
        SCANS_END,
        ScanSuiteConfig,
        run_scan_suite,
        scans_readme_section,
        write_scan_report,
    )
    from pipeline.evaluation.suite import load_records

    scans = args.scans or _shared_data() / "scans"
    out = args.out or Path("results") / "scans"
    cfg = ScanSuiteConfig(
        scans_dir=scans,
        out=out,
        names=args.shapes,
        methods=args.methods or SCAN_METHODS,
        resolution=args.resolution,
        device=args.device,
        threads=args.threads,
        timeout_s=args.peer_timeout or SCAN_TIMEOUT_S,
        budget_s=None if args.budget_min is None else args.budget_min * 60,
        command=_command_line(args, "scans"),
        **({"max_points": args.max_points} if args.max_points else {}),
    )

    def produce() -> dict:
        cfg.validate()
        if args.report_only:
            data = load_records(out / "scans.json")
            write_scan_report(data, out)
            return data
        return run_scan_suite(cfg, log=lambda s: print(s, flush=True))

    return _publish(
        args, out / "scans.md", produce, scans_readme_section, begin=SCANS_BEGIN, end=SCANS_END
    )


def _publish(args, md: Path, produce: Callable[[], dict], section, **markers) -> int:
    """Run ``produce``, then rewrite the README block (``--readme``) from its data with
    ``section(data, link to md)``; an option or data error is exit code 2."""
    from pipeline.evaluation.report import update_readme

    try:
        data = produce()
        if args.readme:
            link = os.path.relpath(md, args.readme.parent)
            update_readme(args.readme, section(data, link), **markers)
            print(f"updated {args.readme}")
    except (ValueError, FileNotFoundError) as exc:
        print(f"geola eval: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {md}")
    return 0


def _run(args: argparse.Namespace) -> int:
    from pipeline.evaluation.report import readme_section
    from pipeline.evaluation.suite import SuiteConfig, load_records, run_suite, write_report

    suite = "quick" if args.quick else args.suite
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    if suite == "scans":
        return _run_scans(args)
    data = None if (args.meshes and (args.scans or args.no_scans)) else _shared_data()
    meshes = args.meshes or data / "meshes"
    scans = None if args.no_scans else (args.scans or data / "scans")
    out = args.out or Path("results") / suite
    cfg = SuiteConfig.named(
        suite,
        meshes_dir=meshes,
        scans_dir=scans,
        out=out,
        shapes=args.shapes,
        variants=args.variants,
        methods=args.methods,
        resolution=args.resolution,
        device=args.device,
        budget_s=None if args.budget_min is None else args.budget_min * 60,
        peer_timeout_s=args.peer_timeout,
        scans=False if args.no_scans else None,
        command=_command_line(args, suite),
    )

    def produce() -> dict:
        cfg.validate()
        if args.report_only:
            rec = load_records(out / "records.json")
            meta = rec.get("meta", {})
            # keep what the run recorded (machine, threads, commit, command)
            for key in ("not_run", "machine", "git", "command"):
                if key in meta:
                    cfg.extra[key] = meta[key]
            if rec.get("partial"):
                # the run was cut off: the blocks it never finished are "not run"
                done = {(r["variant"], r["shape"]) for r in rec["records"]}
                cfg.extra["not_run"] = [
                    (v, s) for v in cfg.variants for s in rec["floors"] if (v, s) not in done
                ]
                cfg.extra["interrupted"] = True
            return write_report(
                cfg,
                rec["records"],
                rec["floors"],
                rec.get("scans", []),
                runtime=rec.get("meta", {}).get("runtime_s", rec.get("elapsed_s", 0.0)),
            )
        data = run_suite(cfg, log=lambda s: print(s, flush=True))
        if args.merge:
            data = _merged(cfg, data, args.merge)
        return data

    return _publish(args, out / "summary.md", produce, readme_section)


def _merged(cfg, data: dict, paths: list[Path]) -> dict:
    """This run's records plus, from each earlier run, the records of methods this
    run did not run on the (variant, shape) blocks it did; tables rewritten."""
    from pipeline.evaluation.suite import load_records, write_report

    records = list(data["records"])
    ran = {r["method"] for r in records}
    blocks = {(r["variant"], r["shape"]) for r in records}
    for path in paths:
        other = load_records(path)["records"]
        records += [
            r for r in other if r["method"] not in ran and (r["variant"], r["shape"]) in blocks
        ]
    cfg.extra["merged_from"] = [str(p) for p in paths]
    return write_report(
        cfg,
        records,
        data["floors"],
        data.get("scans", []),
        runtime=data.get("meta", {}).get("runtime_s", 0.0),
    )
