"""Tables (Markdown and JSON), bar charts and the README summary from suite records.

Means over a set: F1 and NC average every run, a failure counting 0; CD
averages the runs that produced a mesh and the failures are counted beside it
(a mean of inf says nothing). A CD within 10 % of the shape's sampling floor is
marked ``°`` (saturated: the metric cannot tell it from the GT).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from pipeline.evaluation.shapes import CATEGORY_ORDER

SATURATION = 1.10  # CD <= 1.1 x floor is reported as saturated
METRIC_LABELS = {"cd": "CD", "f1_0.005": "F1@0.005", "f1_0.01": "F1@0.01", "nc": "NC"}


def _fmt(x: float, nd: int = 3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    if isinstance(x, float) and math.isinf(x):
        return "fail"
    return f"{x:.{nd}f}"


def _categories(records: list[dict]) -> list[str]:
    seen = {r["category"] for r in records}
    return [c for c in CATEGORY_ORDER if c in seen] + sorted(seen - set(CATEGORY_ORDER))


def _ordered(values, order) -> list:
    return [v for v in order if v in values] + sorted(set(values) - set(order))


def category_means(records: list[dict], floors: dict[str, dict]) -> dict:
    """{variant: {category or "all": {method: {cd, f1_0.005, f1_0.01, nc, failed, n}}}}."""
    out: dict = {}
    for variant in sorted({r["variant"] for r in records}):
        rv = [r for r in records if r["variant"] == variant]
        groups = {c: [r for r in rv if r["category"] == c] for c in _categories(rv)}
        groups["all"] = rv
        out[variant] = {}
        for cat, rs in groups.items():
            out[variant][cat] = {}
            shapes = sorted({r["shape"] for r in rs})
            out[variant][cat]["floor"] = {
                "cd": float(np.mean([floors[s]["cd"] for s in shapes])),
                "f1_0.005": float(np.mean([floors[s]["f1_0.005"] for s in shapes])),
            }
            for m in sorted({r["method"] for r in rs}):
                rm = [r for r in rs if r["method"] == m]
                ok = [r for r in rm if not r["failed"]]
                out[variant][cat][m] = {
                    "cd": float(np.mean([r["cd"] for r in ok])) if ok else float("inf"),
                    "f1_0.005": float(np.mean([r["f1_0.005"] for r in rm])),
                    "f1_0.01": float(np.mean([r["f1_0.01"] for r in rm])),
                    "nc": float(np.mean([r["nc"] for r in rm])),
                    "failed": len(rm) - len(ok),
                    "n": len(rm),
                }
    return out


def variant_table(records: list[dict], floors: dict, variant: str, methods: list[str]) -> str:
    """Markdown: per shape (grouped by category) then category means, one variant."""
    rv = [r for r in records if r["variant"] == variant]
    by = {(r["shape"], r["method"]): r for r in rv}
    head = ["shape", "cat", "floor CD"]
    for key, label in METRIC_LABELS.items():
        head += [f"{label} {m}" for m in methods]
        del key
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    shapes = sorted(
        {(r["category"], r["shape"]) for r in rv},
        key=lambda cs: (_categories(rv).index(cs[0]), cs[1]),
    )
    for cat, shape in shapes:
        fl = floors[shape]
        row = [shape, cat, _fmt(fl["cd"])]
        for key in METRIC_LABELS:
            for m in methods:
                r = by.get((shape, m))
                if r is None:
                    row.append("–")
                elif r["failed"]:
                    row.append("fail")
                else:
                    cell = _fmt(r[key])
                    if key == "cd" and r["cd"] <= SATURATION * fl["cd"]:
                        cell += "°"
                    row.append(cell)
        lines.append("| " + " | ".join(row) + " |")
    means = category_means(rv, floors)[variant]
    lines.append("| **mean** | | | " + " | ".join([""] * (len(head) - 3)) + " |")
    for cat, per in means.items():
        row = [f"**{cat}**", "", _fmt(per["floor"]["cd"])]
        for key in METRIC_LABELS:
            for m in methods:
                s = per.get(m)
                if s is None:
                    row.append("–")
                    continue
                cell = _fmt(s[key])
                if key == "cd" and s["failed"]:
                    cell += f" ({s['failed']}/{s['n']} failed)"
                row.append(cell)
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def timing_table(records: list[dict], variant: str, methods: list[str]) -> str:
    """Markdown: per-stage seconds and UDF evaluation counts, one variant."""
    rv = [r for r in records if r["variant"] == variant]
    head = ["shape", "method", "patch s", "udf s", "extract s", "total s", "UDF evals", "faces"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for shape in sorted({r["shape"] for r in rv}):
        for m in methods:
            r = next((x for x in rv if x["shape"] == shape and x["method"] == m), None)
            if r is None:
                continue
            t = r.get("timings", {})
            c = r.get("counts", {})
            patch = t.get("patch", t.get("normals"))
            udf = t.get("udf")
            ext = t.get("extract", t.get("surface"))
            lines.append(
                "| "
                + " | ".join(
                    [
                        shape,
                        m,
                        _fmt(patch, 2) if patch is not None else "–",
                        _fmt(udf, 2) if udf is not None else "–",
                        _fmt(ext, 2) if ext is not None else "–",
                        _fmt(t.get("total"), 2) if t.get("total") is not None else "–",
                        str(c.get("queries_evaluated", "–")),
                        "fail" if r["failed"] else str(r.get("faces", "–")),
                    ]
                )
                + " |"
            )
    lines.append("")
    lines.append(
        "Peers: `patch` = normal estimation and orientation, `extract` = Poisson/BPA surface step."
    )
    return "\n".join(lines)


def speed_summary(records: list[dict]) -> str:
    """Ours adaptive vs baseline: mean stage times and evaluation counts, as ratios."""
    pairs = {}
    for r in records:
        if r["method"] in ("ours_adaptive", "ours_baseline") and not r["failed"]:
            pairs.setdefault((r["shape"], r["variant"]), {})[r["method"]] = r
    both = [p for p in pairs.values() if len(p) == 2]
    if not both:
        return "No pair of successful adaptive and baseline runs."
    lines = [
        "| stage | adaptive (mean s) | baseline (mean s) | baseline / adaptive |",
        "|---|---|---|---|",
    ]
    for stage in ("patch", "udf", "extract", "total"):
        a = [p["ours_adaptive"]["timings"].get(stage) for p in both]
        b = [p["ours_baseline"]["timings"].get(stage) for p in both]
        if any(x is None for x in a + b):
            continue
        ma, mb = float(np.mean(a)), float(np.mean(b))
        lines.append(f"| {stage} | {ma:.2f} | {mb:.2f} | {mb / ma:.2f} |" if ma > 0 else "")
    qa = [p["ours_adaptive"]["counts"].get("queries_evaluated") for p in both]
    qb = [p["ours_baseline"]["counts"].get("queries_evaluated") for p in both]
    if all(isinstance(x, int | float) for x in qa + qb):
        lines.append(
            f"| UDF evaluations | {np.mean(qa):.0f} | {np.mean(qb):.0f} | "
            f"{np.mean(qb) / max(np.mean(qa), 1):.2f} |"
        )
    lines.append("")
    lines.append(f"Over {len(both)} (shape, variant) pairs run in the same process.")
    return "\n".join(lines)


def plot_bars(records: list[dict], floors: dict, path: Path, *, metric: str) -> None:
    """Grouped bars of a category-mean metric per method, one panel per variant."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    means = category_means(records, floors)
    variants = _ordered(means, ("clean", "noisy", "outliers", "sparse"))
    methods = _ordered(
        {r["method"] for r in records}, ("ours_adaptive", "ours_baseline", "poisson", "bpa")
    )
    fig, axes = plt.subplots(
        1, len(variants), figsize=(3.2 * len(variants), 2.6), dpi=90, squeeze=False
    )
    for ax, variant in zip(axes[0], variants, strict=True):
        cats = list(means[variant])
        x = np.arange(len(cats))
        w = 0.8 / max(len(methods), 1)
        for i, m in enumerate(methods):
            vals = [means[variant][c].get(m, {}).get(metric, np.nan) for c in cats]
            vals = [np.nan if v is None or math.isinf(v) else v for v in vals]
            ax.bar(x + (i - (len(methods) - 1) / 2) * w, vals, w, label=m)
        if metric in ("cd", "f1_0.005"):
            fl = [means[variant][c]["floor"][metric] for c in cats]
            ax.scatter(x, fl, marker="_", s=300, c="k", label="floor", zorder=3)
        ax.set_xticks(x, cats, fontsize=7, rotation=30)
        ax.set_title(variant, fontsize=8)
        ax.tick_params(axis="y", labelsize=7)
        if metric.startswith("f1") or metric == "nc":
            ax.set_ylim(0, 1.02)
    axes[0][0].set_ylabel(METRIC_LABELS.get(metric, metric), fontsize=8)
    axes[0][-1].legend(fontsize=6, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_json(obj, path: Path) -> None:
    """JSON with inf written as the string "inf" (strict JSON has no infinity)."""
    from pipeline.jsonutil import jsonable

    path.write_text(json.dumps(jsonable(obj, nan="nan"), indent=1))


README_BEGIN = "<!-- geola-eval:begin (generated by `geola eval --readme`; edits here are lost) -->"
README_END = "<!-- geola-eval:end -->"


#: The classic methods whose per-shape best is the bar of issue 14 ("the oracle").
ORACLE_PEERS: tuple[str, ...] = ("poisson", "bpa")


def peer_oracle(records: list[dict], variant: str) -> dict | None:
    """The better peer per shape (lower CD; a failed peer counts CD inf, F1 0),
    averaged over the variant's shapes: ``cd`` (over the shapes where some peer
    succeeded), ``f1_0.005`` and ``shapes``. None when a shape lacks a peer run."""
    by_shape: dict[str, dict[str, dict]] = {}
    for r in records:
        if r["variant"] == variant and r["method"] in ORACLE_PEERS:
            by_shape.setdefault(r["shape"], {})[r["method"]] = r
    if not by_shape or any(len(p) < len(ORACLE_PEERS) for p in by_shape.values()):
        return None
    best = [
        min(p.values(), key=lambda r: math.inf if r["failed"] else r["cd"])
        for p in by_shape.values()
    ]
    cds = [r["cd"] for r in best if not r["failed"]]
    return {
        "cd": float(np.mean(cds)) if cds else math.inf,
        "f1_0.005": float(np.mean([0.0 if r["failed"] else r["f1_0.005"] for r in best])),
        "shapes": len(best),
    }


#: A self-check coverage below this counts as a failure in issue 14's bar.
CHECK_COVERAGE = 0.9


def self_check_line(records: list[dict]) -> str | None:
    """How many of ours' runs the self-check flagged (``degraded``, or coverage
    below :data:`CHECK_COVERAGE`) among those that recorded it, and how many
    predate the record; None when none recorded it."""
    ours = [r for r in records if r["method"].startswith("ours") and not r["failed"]]
    checked = [(r, (r.get("info") or {}).get("self_check")) for r in ours]
    checked = [(r, c) for r, c in checked if c]
    if not checked:
        return None
    bad = [
        f"{r['shape']} {r['variant']} {r['method']}"
        for r, c in checked
        if c.get("status") != "ok" or c.get("coverage", 0.0) < CHECK_COVERAGE
    ]
    unchecked = len(ours) - len(checked)
    return (
        f"Ours' self-check (no GT): {len(bad)} of {len(checked)} meshes `degraded` or covering "
        f"under {CHECK_COVERAGE:.0%} of their input"
        + (f" ({', '.join(bad)})" if bad else "")
        + (f"; {unchecked} more from runs that did not record it" if unchecked else "")
        + "."
    )


def readme_section(data: dict, results_link: str) -> str:
    """The README's results block from a suite's report data (``write_report``'s return
    or a ``records.json``): how it was run, then per variant the all-shape means."""
    meta, means = data["meta"], data["means"]
    m = meta.get("machine") or {}
    methods = meta["methods"]
    records = data["records"]
    n_fail = sum(1 for r in records if r["failed"])
    lines = [
        README_BEGIN,
        f"`{meta['command']}` — {len(meta['shapes'])} shapes x {len(meta['variants'])} variants x "
        f"{len(methods)} methods, grid resolution {meta['resolution']}, "
        f"{meta['runtime_s'] / 60:.0f} min on {m.get('cpu')} ({m.get('cores')} cores, "
        f"torch {m.get('torch')}, {m.get('torch_threads')} threads, GPU: {m.get('cuda') or 'none'})"
        + (f", commit {meta['git']}" if meta.get("git") else "")
        + f", finished {meta['finished']}; {n_fail} of {len(records)} runs failed (counted).",
        "",
        "Mean over all shapes, CD x100 / F1@0.005 (floor: the GT against a second sampling "
        "of itself; a failure counts F1 0 and is left out of the CD mean; peers' oracle: "
        "the better of Poisson and ball pivoting on each shape, issue 14's bar):",
        "",
    ]
    oracles = {v: peer_oracle(records, v) for v in meta["variants"]}
    with_oracle = all(o is not None for o in oracles.values())
    head = ["variant", "floor"] + [m_.replace("_", " ") for m_ in methods]
    head += ["peers' oracle"] if with_oracle else []
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for v in meta["variants"]:
        per = means[v]["all"]
        row = [v, f"{per['floor']['cd']:.3f} / {per['floor']['f1_0.005']:.3f}"]
        ok = {k: per[k] for k in methods if k in per}
        best_cd = min((s["cd"] for s in ok.values()), default=None)
        best_f1 = max((s["f1_0.005"] for s in ok.values()), default=None)
        for meth in methods:
            s = per.get(meth)
            if s is None:
                row.append("–")
                continue
            cd = _fmt(s["cd"])
            f1 = f"{s['f1_0.005']:.3f}"
            cd = f"**{cd}**" if s["cd"] == best_cd else cd
            f1 = f"**{f1}**" if s["f1_0.005"] == best_f1 else f1
            row.append(f"{cd} / {f1}" + (f" ({s['failed']} failed)" if s["failed"] else ""))
        if with_oracle:
            o = oracles[v]
            row.append(f"{_fmt(o['cd'])} / {o['f1_0.005']:.3f}")
        lines.append("| " + " | ".join(row) + " |")
    check = self_check_line(records)
    lines += ["", check] if check else []
    lines += [
        "",
        f"Per category, per shape, times, bar charts and previews: [{results_link}]({results_link}).",
        README_END,
    ]
    return "\n".join(lines)


def update_readme(
    path: Path, section: str, *, begin: str = README_BEGIN, end: str = README_END
) -> None:
    """Replace the block of ``path`` between ``begin`` and ``end`` (both included) with
    ``section`` (error if the markers are missing); the rest of the file is kept."""
    text = Path(path).read_text()
    i, j = text.find(begin), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"{path} has no {begin!r} ... {end!r} block to replace")
    Path(path).write_text(text[:i] + section + text[j + len(end) :])
