"""geola eval --merge: split runs and a full run's peers make one table."""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.cli import main
from pipeline.evaluation.suite import load_records

PRODUCT = Path(__file__).resolve().parents[3] / "results" / "product" / "records.json"


def _write(path: Path, data: dict, records: list[dict]) -> Path:
    path.write_text(json.dumps({**data, "records": records}, default=str))
    return path


def test_merge_unions_split_runs_and_takes_only_the_named_methods(tmp_path):
    data = json.loads(PRODUCT.read_text())
    recs = data["records"]
    ours = [r for r in recs if r["method"].startswith("ours")]
    peers = [r for r in recs if not r["method"].startswith("ours")]
    a = _write(tmp_path / "a.json", data, [r for r in ours if r["variant"] in ("noisy",)])
    b = _write(tmp_path / "b.json", data, [r for r in ours if r["variant"] == "sparse"])
    # a "full run": its peers, plus an ours record that must not leak in through @
    stray = dict(ours[0], variant="clean", cd=99.0)
    full = _write(tmp_path / "full.json", data, peers + [stray])
    out = tmp_path / "merged"
    code = main(
        ["eval", "--suite", "product", "--out", str(out), "--report-only", "--merge",
         str(a), str(b), f"{full}@poisson,bpa"]
    )  # fmt: skip
    assert code == 0
    merged = load_records(out / "records.json")["records"]
    keys = {(r["variant"], r["shape"], r["method"]) for r in merged}
    assert {r["variant"] for r in merged} == {"noisy", "sparse"}  # peers only where ours ran
    assert {m for _, _, m in keys} == {"ours_adaptive", "ours_baseline", "poisson", "bpa"}
    assert all(r["cd"] != 99.0 for r in merged)
    assert len(keys) == len(merged)  # one record per (variant, shape, method)
    assert (out / "table_noisy.md").is_file() and (out / "table_sparse.md").is_file()


def test_merge_into_an_existing_report_uses_the_runs_named(tmp_path):
    """A second --report-only --merge into the same folder merges what it names,
    not the records the first merge left there."""
    data = json.loads(PRODUCT.read_text())
    ours = [r for r in data["records"] if r["method"].startswith("ours")]
    noisy = [r for r in ours if r["variant"] == "noisy"]
    better = [dict(r, cd=r["cd"] / 2) for r in noisy[:1]]
    a = _write(tmp_path / "a.json", data, noisy)
    b = _write(tmp_path / "b.json", data, better)
    out = tmp_path / "merged"
    base = ["eval", "--suite", "product", "--out", str(out), "--report-only", "--merge"]
    assert main([*base, str(a)]) == 0
    assert main([*base, str(b), str(a)]) == 0
    merged = load_records(out / "records.json")["records"]
    key = (better[0]["shape"], better[0]["method"])
    got = next(r for r in merged if (r["shape"], r["method"]) == key and r["variant"] == "noisy")
    assert got["cd"] == better[0]["cd"]
