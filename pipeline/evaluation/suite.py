"""The evaluation suite: every GT shape x input variant x method, plus the real scans.

Records are appended to ``<out>/records.json`` as each run finishes, so a long
run that is cut off still leaves its results; :func:`write_report` then builds
the tables, plots and summary from them.
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from pipeline.evaluation.methods import MethodRun, run_method
from pipeline.evaluation.report import (
    category_means,
    plot_bars,
    speed_summary,
    timing_table,
    variant_table,
    write_json,
)
from pipeline.evaluation.shapes import METHODS, SUITES, category_of
from pipeline.meshio import READABLE_MESH_SUFFIXES
from pipeline.metrics import (
    VARIANTS,
    load_gt,
    mesh_metrics,
    normalise_gt,
    points_to_mesh_distance,
    sample_input,
    sampling_floor,
)


@dataclass
class SuiteConfig:
    """What one suite run covers; ``shapes=None`` means every mesh found."""

    name: str
    meshes_dir: Path
    scans_dir: Path | None
    out: Path
    shapes: Sequence[str] | None = None
    variants: Sequence[str] = VARIANTS
    methods: Sequence[str] = METHODS
    resolution: int | str = 256
    device: str = "auto"
    scans: bool = True
    preview_variant: str | None = "noisy"
    budget_s: float | None = None
    peer_timeout_s: float | None = None
    weights: str | None = None  # ours' UDF weights (None: the shipped default)
    options: dict | None = None  # ours' flat reconstruction options over the defaults
    command: str = ""
    extra: dict = field(default_factory=dict)

    @classmethod
    def named(cls, name: str, *, meshes_dir: Path, scans_dir: Path | None, out: Path, **over):
        """A config from :data:`SUITES`, with any non-None overrides."""
        if name not in SUITES:
            raise ValueError(f"unknown suite {name!r}; choose from {', '.join(SUITES)}")
        base = dict(SUITES[name])
        base.update({k: v for k, v in over.items() if v is not None})
        return cls(name=name, meshes_dir=meshes_dir, scans_dir=scans_dir, out=out, **base)

    def validate(self) -> None:
        bad = [v for v in self.variants if v not in VARIANTS]
        if bad:
            raise ValueError(f"unknown variants {bad}; choose from {', '.join(VARIANTS)}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ValueError(f"unknown methods {bad}; choose from {', '.join(METHODS)}")
        if self.weights and not Path(self.weights).is_file():
            raise ValueError(f"weights file not found: {self.weights}")
        if self.options:
            from pipeline.config import ReconstructConfig

            own = sorted(set(self.options) & {"mode", "resolution", "device", "weights"})
            if own:
                raise ValueError(
                    f"options {own} have their own arguments (--methods, --resolution, "
                    "--device, --weights)"
                )
            # ConfigError (a ValueError) names an unknown option or a bad value
            ReconstructConfig.from_flat(self.options)


def find_shapes(meshes_dir: Path, shapes: Sequence[str] | None) -> list[Path]:
    """GT mesh files by stem (sorted); a requested stem that is missing is an error."""
    files = sorted(
        p for p in Path(meshes_dir).iterdir() if p.suffix.lower() in READABLE_MESH_SUFFIXES
    )
    if shapes is None:
        return files
    by_stem = {p.stem: p for p in files}
    missing = [s for s in shapes if s not in by_stem]
    if missing:
        raise ValueError(f"shapes not found in {meshes_dir}: {missing}; have {sorted(by_stem)}")
    return [by_stem[s] for s in shapes]


def _mesh(run: MethodRun) -> trimesh.Trimesh | None:
    if run.vertices is None or run.faces is None or len(run.faces) == 0:
        return None
    return trimesh.Trimesh(run.vertices, run.faces, process=False)


def _record(shape: str, variant: str, run: MethodRun, metrics: dict) -> dict:
    return {
        "shape": shape,
        "category": category_of(shape),
        "variant": variant,
        "method": run.method,
        **metrics,
        "timings": {k: round(float(v), 4) for k, v in run.timings.items()},
        "counts": run.counts,
        "vertices": 0 if run.vertices is None else len(run.vertices),
        "faces": 0 if run.faces is None else len(run.faces),
        "info": run.info,
        "error": run.error,
    }


def _git_head() -> str | None:
    """The commit the run started from, with "+dirty" when the tree had changes."""
    import subprocess

    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (head + ("+dirty" if dirty else "")) or None


def _models(records: list[dict]) -> list[str]:
    """One line per UDF checkpoint seen in ours' runs (name, sha256, training step)."""
    seen = {}
    for r in records:
        m = (r.get("info") or {}).get("model")
        if isinstance(m, dict) and m.get("sha256"):
            trained = m.get("trained") or {}
            seen[m["sha256"]] = (
                f"{m.get('name')} (sha256 {m['sha256'][:12]}, {m.get('params')} parameters, "
                f"trained {trained.get('step', '?')} steps)"
            )
    return list(seen.values())


def machine() -> dict:
    """Where the figures came from: CPU, cores, torch threads, GPU if any."""
    import os

    info = {"platform": platform.platform(), "cpu": platform.processor() or platform.machine()}
    try:
        with open("/proc/cpuinfo") as fh:
            names = [ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")]
        if names:
            info["cpu"] = names[0]
    except OSError:
        pass
    info["cores"] = os.cpu_count()
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
        info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except ImportError:
        info["torch"] = None
    return info


def run_suite(cfg: SuiteConfig, *, log: Callable[[str], None] = print) -> dict:
    """Run the suite and write everything under ``cfg.out``; returns the report data.

    Order: the real scans first (short), then variant by variant (in
    ``cfg.variants`` order), every shape within a variant, so a time budget
    that runs out leaves whole variants rather than a few whole shapes. With
    ``cfg.budget_s`` set, no new (variant, shape) block starts after the budget;
    the blocks left out are listed in the summary as "not run" (they are not
    failures: nothing was attempted).
    """
    cfg.validate()
    out = Path(cfg.out)
    (out / "previews").mkdir(parents=True, exist_ok=True)
    files = find_shapes(cfg.meshes_dir, cfg.shapes)
    cfg.extra.setdefault("git", _git_head())
    cfg.extra.setdefault("machine", machine())
    if cfg.options:  # the partial dump and the report both carry cfg.extra into meta
        cfg.extra.setdefault("options", cfg.options)
    t_start = time.perf_counter()
    scans = run_scans(cfg, out, log=log) if cfg.scans and cfg.scans_dir else []
    records: list[dict] = []
    floors: dict[str, dict] = {}
    gts: dict[str, trimesh.Trimesh] = {}
    for path in files:
        gts[path.stem], _ = normalise_gt(load_gt(path))
        floors[path.stem] = sampling_floor(gts[path.stem])
    not_run: list[tuple[str, str]] = []
    for variant in cfg.variants:
        for shape, gt in gts.items():
            if cfg.budget_s is not None and time.perf_counter() - t_start > cfg.budget_s:
                not_run.append((variant, shape))
                continue
            points = sample_input(gt, variant)
            panels = [("GT", gt.vertices, gt.faces), (f"input ({variant})", points, None)]
            for method in cfg.methods:
                run = run_method(
                    method,
                    points,
                    resolution=cfg.resolution,
                    device=cfg.device,
                    peer_timeout_s=cfg.peer_timeout_s,
                    weights=cfg.weights,
                    options=cfg.options,
                )
                metrics = mesh_metrics(_mesh(run), gt)
                rec = _record(shape, variant, run, metrics)
                records.append(rec)
                log(
                    f"{shape:36s} {variant:8s} {method:14s} CD {rec['cd']:.3f} "
                    f"F1 {rec['f1_0.005']:.3f} NC {rec['nc']:.3f} "
                    f"t {rec['timings'].get('total', float('nan')):.1f}s"
                    + (f"  FAILED: {run.error.splitlines()[0]}" if run.error else "")
                )
                if variant == cfg.preview_variant:
                    panels.append((method, run.vertices, run.faces))
            if variant == cfg.preview_variant:
                from pipeline.evaluation.render import render_panels

                render_panels(panels, out / "previews" / f"{shape}.png")
            _dump_partial(out, cfg, records, floors, t_start, scans)
    runtime = time.perf_counter() - t_start
    cfg.extra["not_run"] = not_run
    return write_report(cfg, records, floors, scans, runtime=runtime)


def _dump_partial(out: Path, cfg: SuiteConfig, records, floors, t_start, scans) -> None:
    write_json(
        {
            "suite": cfg.name,
            "meta": {"command": cfg.command, "resolution": cfg.resolution, **cfg.extra},
            "scans": scans,
            "partial": True,
            "elapsed_s": time.perf_counter() - t_start,
            "floors": floors,
            "records": records,
        },
        out / "records.json",
    )


def run_scans(cfg: SuiteConfig, out: Path, *, log: Callable[[str], None] = print) -> list[dict]:
    """Ours (adaptive) on each real scan: stage times, mesh size, input->mesh distance."""
    from pipeline.config import ReconstructConfig
    from pipeline.evaluation.render import render_panels
    from pipeline.io import read_points
    from pipeline.reconstruct import reconstruct

    rows = []
    for path in sorted(p for p in Path(cfg.scans_dir).iterdir() if p.is_file()):
        row: dict = {"scan": path.name}
        try:
            cloud = read_points(path)
            row["points"] = len(cloud.points)
            extent = float(np.ptp(cloud.points, axis=0).max())
            row["extent"] = extent
            t0 = time.perf_counter()
            res = reconstruct(
                cloud,
                ReconstructConfig.from_flat(
                    mode="adaptive",
                    resolution=cfg.resolution,
                    device=cfg.device,
                    weights=cfg.weights,
                ),
            )
            row["wall"] = time.perf_counter() - t0
            row["timings"] = res.report.get("timings", {})
            row["counts"] = res.report.get("counts", {})
            v = np.asarray(res.vertices) - cloud.offset  # local frame keeps precision
            mesh = trimesh.Trimesh(v, res.faces, process=False)
            row["vertices"], row["faces"] = len(res.vertices), len(res.faces)
            d = points_to_mesh_distance(cloud.points, mesh)
            row["dist"] = d
            row["dist_rel"] = {k: d[k] / extent for k in ("mean", "p95", "max")}
            row["error"] = None
            render_panels(
                [("input", cloud.points, None), ("ours adaptive", v, res.faces)],
                out / "previews" / f"scan_{path.stem}.png",
                up="z",
            )
        except Exception as exc:  # a failed scan is reported, not dropped
            row["error"] = f"{type(exc).__name__}: {exc}"
        rows.append(row)
        log(
            f"scan {path.name:36s} "
            + (
                f"faces {row['faces']} mean {row['dist']['mean']:.4g} "
                f"p95 {row['dist']['p95']:.4g} t {row['wall']:.1f}s"
                if not row["error"]
                else f"FAILED: {row['error']}"
            )
        )
    return rows


def scans_table(rows: list[dict]) -> str:
    """Markdown: one row per real scan."""
    head = [
        "scan",
        "points",
        "patch s",
        "udf s",
        "extract s",
        "total s",
        "UDF evals",
        "faces",
        "mean dist",
        "p95 dist",
        "p95 / extent",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if r.get("error"):
            lines.append(f"| {r['scan']} | {r.get('points', '–')} | fail: {r['error'][:80]} |")
            continue
        t, c, d = r["timings"], r["counts"], r["dist"]
        lines.append(
            "| "
            + " | ".join(
                [
                    r["scan"],
                    str(r["points"]),
                    *(f"{t.get(k, float('nan')):.2f}" for k in ("patch", "udf", "extract")),
                    f"{t.get('total', r['wall']):.2f}",
                    str(c.get("queries_evaluated", "–")),
                    str(r["faces"]),
                    f"{d['mean']:.4g}",
                    f"{d['p95']:.4g}",
                    f"{r['dist_rel']['p95']:.2%}",
                ]
            )
            + " |"
        )
    lines.append("")
    lines.append(
        "Distances are one-sided, input points to the mesh, in the scan's units "
        "(exact point-triangle distances)."
    )
    return "\n".join(lines)


def write_report(
    cfg: SuiteConfig, records: list[dict], floors: dict, scans: list[dict], *, runtime: float
) -> dict:
    """Tables (.md, .json), bar charts and summary.md under ``cfg.out``."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    methods = [m for m in METHODS if m in {r["method"] for r in records}]
    variants = [v for v in VARIANTS if v in {r["variant"] for r in records}]
    means = category_means(records, floors)
    meta = {
        "suite": cfg.name,
        "command": cfg.command,
        "resolution": cfg.resolution,
        "variants": variants,
        "methods": methods,
        "shapes": sorted(floors),
        "runtime_s": runtime,
        "machine": machine(),
        "finished": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        **cfg.extra,
    }
    data = {
        "meta": meta,
        "floors": floors,
        "records": records,
        "means": means,
        "scans": scans,
        "partial": False,
    }
    write_json(data, out / "records.json")
    write_json(means, out / "means.json")
    for v in variants:
        md = [
            f"# {cfg.name}: variant `{v}`",
            "",
            _legend(),
            "",
            variant_table(records, floors, v, methods),
            "",
            "## Times",
            "",
            timing_table(records, v, methods),
            "",
        ]
        (out / f"table_{v}.md").write_text("\n".join(md))
        write_json([r for r in records if r["variant"] == v], out / f"table_{v}.json")
    if records:
        plot_bars(records, floors, out / "bars_cd.png", metric="cd")
        plot_bars(records, floors, out / "bars_f1.png", metric="f1_0.005")
    if scans:
        (out / "scans.md").write_text(f"# {cfg.name}: real scans\n\n{scans_table(scans)}\n")
        write_json(scans, out / "scans.json")
    (out / "summary.md").write_text(_summary(meta, records, means, scans, methods, variants))
    return data


def _not_run_lines(not_run) -> list[str]:
    if not not_run:
        return []
    by: dict[str, list[str]] = {}
    for variant, shape in not_run:
        by.setdefault(variant, []).append(shape)
    parts = [f"`{v}`: {len(s)} shapes ({', '.join(s)})" for v, s in by.items()]
    return [
        "**Not run** (time budget spent or run cut off; not failures, no result recorded): "
        + "; ".join(parts),
        "",
    ]


def _legend() -> str:
    return (
        "CD = L1 Chamfer x100, F1 at 0.005 and 0.01, NC unsigned (EVAL.md; unit-cube frame, "
        "100k samples, seed 1). `°` = CD within 10 % of the shape's sampling floor (GT vs a "
        "second sampling of itself): saturated, not distinguishable from the GT. `fail` = no "
        "mesh (CD inf, F1 0, NC 0, counted in the means: CD means are over successful runs with "
        "the failures given beside them, F1/NC means count a failure as 0)."
    )


def _summary(meta, records, means, scans, methods, variants) -> str:
    m = meta["machine"]
    n_fail = sum(r["failed"] for r in records)
    lines = [
        f"### Evaluation (`{meta['suite']}` suite)",
        "",
        f"Command: `{meta['command']}`  ",
        f"Machine: {m.get('cpu')}, {m.get('cores')} cores, torch {m.get('torch')} "
        f"({m.get('torch_threads')} threads), GPU: {m.get('cuda') or 'none'}; shared with "
        "other jobs, so times are noisy: compare the ratios.  ",
        f"Runtime: {meta['runtime_s'] / 60:.1f} min; grid resolution {meta['resolution']}; "
        f"{len(meta['shapes'])} shapes x {len(variants)} variants x {len(methods)} methods; "
        f"failures: {n_fail} of {len(records)} runs.  ",
        f"Finished {meta['finished']}"
        + (f" from commit {meta['git']}" if meta.get("git") else "")
        + ".  ",
        "UDF model: " + ("; ".join(_models(records)) or "–") + ".",
        "",
        *_not_run_lines(meta.get("not_run") or []),
        _legend(),
        "",
    ]
    for v in variants:
        cats = list(means[v])
        lines += [f"#### `{v}`: mean per category (CD / F1@0.005)", ""]
        head = ["category", "floor"] + methods
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for c in cats:
            per = means[v][c]
            row = [c, f"{per['floor']['cd']:.3f} / {per['floor']['f1_0.005']:.3f}"]
            for meth in methods:
                s = per.get(meth)
                if s is None:
                    row.append("–")
                    continue
                cd = "fail" if not np.isfinite(s["cd"]) else f"{s['cd']:.3f}"
                cell = f"{cd} / {s['f1_0.005']:.3f}"
                if s["failed"]:
                    cell += f" ({s['failed']} failed)"
                row.append(cell)
            lines.append("| " + " | ".join(row) + " |")
        lines += ["", f"Per shape and times: [table_{v}.md](table_{v}.md)", ""]
    lines += ["#### Speed: ours adaptive vs uniform baseline", "", speed_summary(records), ""]
    if scans:
        lines += ["#### Real scans (no GT; ours adaptive)", "", scans_table(scans), ""]
    lines += [
        "Plots: [bars_cd.png](bars_cd.png), [bars_f1.png](bars_f1.png); previews of each "
        "reconstruction beside the GT in [previews/](previews/).",
        "",
    ]
    return "\n".join(lines)


def load_records(path: Path) -> dict:
    """Read a records.json back (inf restored)."""

    def fix(o):
        if o == "inf":
            return float("inf")
        if isinstance(o, dict):
            return {k: fix(v) for k, v in o.items()}
        if isinstance(o, list):
            return [fix(v) for v in o]
        return o

    return fix(json.loads(Path(path).read_text()))
