"""``geola eval``: run the evaluation suite (ours and peers) and write tables and plots."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from collections.abc import Callable
from pathlib import Path

from pipeline.cli.reconstruct import int_or_word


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
        type=int_or_word,
        help="ours' grid resolution, or 'auto' (the data's grid, the product default; "
        "default: the suite's)",
    )
    p.add_argument(
        "--weights",
        help="ours' UDF weights file (default: the shipped one), to judge candidate "
        "weights on a suite with everything else at the defaults",
    )
    p.add_argument(
        "--options",
        type=_json_object,
        metavar="JSON",
        help="ours' reconstruction options as a JSON object of flat option names (as in "
        'a job\'s options), e.g. \'{"fine_support": "off"}\': a candidate default judged '
        "on a suite, both modes, with everything else at the defaults",
    )
    p.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="RECORDS[@METHODS]",
        help="records.json of earlier runs (@poisson,bpa: only those methods), merged per "
        "(variant, shape, method), this run "
        "first, over the blocks some run has ours on (e.g. the peers of a full run, which do "
        "not depend on our grid, or a run split by --variants)",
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


def _json_object(text: str) -> dict:
    """``--options``: a JSON object; anything else is a usage error, not a traceback."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON ({exc}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"not a JSON object: {text!r}")
    return value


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
    if args.weights:
        parts.append(f"--weights {args.weights}")
    if args.options:
        parts.append("--options " + shlex.quote(json.dumps(args.options)))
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
        weights=args.weights,
        timeout_s=args.peer_timeout or SCAN_TIMEOUT_S,
        budget_s=None if args.budget_min is None else args.budget_min * 60,
        command=_command_line(args, "scans"),
        **({"max_points": args.max_points} if args.max_points else {}),
    )

    def produce() -> dict:
        cfg.validate()
        if args.report_only:
            data = load_records(out / "scans.json")
        else:
            data = run_scan_suite(cfg, log=lambda s: print(s, flush=True))
        if args.merge:
            data = _merged_scans(data, args.merge)
        if args.report_only or args.merge:
            write_scan_report(data, out)
        return data

    return _publish(
        args, out / "scans.md", produce, scans_readme_section, begin=SCANS_BEGIN, end=SCANS_END
    )


def _merge_source(spec: str | Path) -> tuple[Path, set[str] | None]:
    """A ``--merge`` argument: PATH, or PATH@method,method for only those methods
    of that run (None: all of them)."""
    path, _, methods = str(spec).partition("@")
    return Path(path), set(methods.split(",")) if methods else None


def _merged_scans(data: dict, paths: list[Path]) -> dict:
    """This scan run's rows with the method runs of earlier scan runs (their
    ``scans.json``): per (scan, method) the first found wins, this run first,
    then ``paths`` in order (PATH@poisson,bpa: only those methods), over the
    scans this run has (so a peers' run fills in beside a new run of ours)."""
    from pipeline.evaluation.suite import load_records

    rows = {r["scan"]: r for r in data["scans"]}
    for spec in paths:
        path, keep = _merge_source(spec)
        for r in load_records(path).get("scans", []):
            mine = rows.get(r["scan"])
            if mine is None:
                continue
            for method, got in r["runs"].items():
                if keep is None or method in keep:
                    mine["runs"].setdefault(method, got)
    data["meta"]["merged_from"] = [str(p) for p in paths]
    return data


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
        weights=args.weights,
        options=args.options,
        budget_s=None if args.budget_min is None else args.budget_min * 60,
        peer_timeout_s=args.peer_timeout,
        scans=False if args.no_scans else None,
        command=_command_line(args, suite),
    )

    def produce() -> dict:
        cfg.validate()
        if args.report_only and args.merge:  # the runs named, never a stale merge in out
            return _merged(cfg, {"records": [], "floors": {}}, args.merge)
        if args.report_only:
            rec = load_records(out / "records.json")
            meta = rec.get("meta", {})
            # keep what the run recorded (machine, threads, commit, command)
            for key in ("not_run", "machine", "git", "command", "options"):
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
    """This run's records with those of earlier runs: per (variant, shape, method)
    the first found wins (this run first, then ``paths`` in order), over the
    (variant, shape) blocks where some run has ours (so peers from a full run fill
    in only the blocks ours was run on); tables rewritten."""
    from pipeline.evaluation.suite import load_records, write_report

    runs, only = [data], [None]
    for spec in paths:
        path, keep = _merge_source(spec)
        runs.append(load_records(path))
        only.append(keep)
    records: dict[tuple, dict] = {}
    floors: dict = {}
    for run, keep in zip(runs, only, strict=True):
        floors = {**run.get("floors", {}), **floors}
        for r in run["records"]:
            if keep is None or r["method"] in keep:
                records.setdefault((r["variant"], r["shape"], r["method"]), r)
    ours = {(v, s) for (v, s, m) in records if m.startswith("ours")}
    kept = [r for (v, s, _), r in records.items() if (v, s) in ours]
    cfg.extra["merged_from"] = [str(p) for p in paths]
    return write_report(
        cfg,
        kept,
        {s: f for s, f in floors.items() if any(s == b for _, b in ours)},
        data.get("scans", []),
        # the time of the runs merged whole (a peers-only part was run apart)
        runtime=sum(
            r.get("meta", {}).get("runtime_s", 0.0)
            for r, k in zip(runs, only, strict=True)
            if not k
        ),
    )
