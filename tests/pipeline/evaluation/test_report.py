"""Tables and means from suite records: failures counted, saturation marked."""

from __future__ import annotations

import math

import pytest

from pipeline.evaluation.report import (
    README_BEGIN,
    README_END,
    category_means,
    peer_oracle,
    readme_section,
    self_check_line,
    update_readme,
    variant_table,
    write_json,
)
from pipeline.evaluation.suite import load_records
from pipeline.metrics import failed_metrics

FLOORS = {
    "a": {"cd": 0.2, "f1_0.005": 0.98},
    "b": {"cd": 0.3, "f1_0.005": 0.9},
}


def _rec(shape, method, cd, f1, cat="CAD"):
    m = (
        failed_metrics()
        if cd is None
        else {"cd": cd, "cd_l2": cd, "f1_0.005": f1, "f1_0.01": f1, "nc": 0.9, "failed": False}
    )
    return {"shape": shape, "category": cat, "variant": "noisy", "method": method, **m}


RECORDS = [
    _rec("a", "x", 0.21, 0.9),
    _rec("b", "x", None, 0.0),
    _rec("a", "y", 0.5, 0.6),
    _rec("b", "y", 0.7, 0.4, cat="open"),
]


def test_failures_count_in_the_means():
    means = category_means(RECORDS, FLOORS)["noisy"]
    assert means["CAD"]["x"]["failed"] == 1 and means["CAD"]["x"]["n"] == 2
    assert means["CAD"]["x"]["cd"] == 0.21  # over the successful run
    assert means["CAD"]["x"]["f1_0.005"] == 0.45  # the failure counts as 0
    assert means["all"]["y"]["cd"] == 0.6
    assert means["all"]["floor"]["cd"] == 0.25


def test_table_marks_saturation_and_failures():
    md = variant_table(RECORDS, FLOORS, "noisy", ["x", "y"])
    row_a = next(ln for ln in md.splitlines() if ln.startswith("| a |"))
    assert "0.210°" in row_a  # within 10 % of the floor 0.2
    assert "0.500°" not in row_a
    row_b = next(ln for ln in md.splitlines() if ln.startswith("| b |"))
    assert "fail" in row_b
    assert "(1/2 failed)" in md


def test_json_round_trip_keeps_inf(tmp_path):
    write_json({"records": [failed_metrics()]}, tmp_path / "r.json")
    back = load_records(tmp_path / "r.json")
    assert math.isinf(back["records"][0]["cd"]) and back["records"][0]["failed"] is True


def test_readme_block_is_replaced_from_the_means(tmp_path):
    data = {
        "meta": {
            "command": "geola eval --quick",
            "shapes": ["a", "b"],
            "variants": ["noisy"],
            "methods": ["x", "y"],
            "resolution": 64,
            "runtime_s": 120.0,
            "machine": {"cpu": "cpu", "cores": 2, "torch": "2", "torch_threads": 1},
            "finished": "today",
        },
        "means": category_means(RECORDS, FLOORS),
        "records": RECORDS,
    }
    readme = tmp_path / "README.md"
    readme.write_text(f"# t\n\nbefore\n{README_BEGIN}\nold\n{README_END}\nafter\n")
    update_readme(readme, readme_section(data, "results/quick/summary.md"))
    text = readme.read_text()
    assert text.startswith("# t\n\nbefore\n") and text.endswith("after\n") and "old" not in text
    row = next(ln for ln in text.splitlines() if ln.startswith("| noisy |"))
    # x: CD 0.21 over its one mesh (best, bold), F1 0.45 with the failure as 0
    assert row == "| noisy | 0.250 / 0.940 | **0.210** / 0.450 (1 failed) | 0.600 / **0.500** |"
    assert "2 shapes x 1 variants x 2 methods" in text and "1 of 4 runs failed" in text
    update_readme(readme, readme_section(data, "x.md"))  # idempotent: one block stays
    assert readme.read_text().count(README_BEGIN) == 1
    (tmp_path / "bare.md").write_text("no markers\n")
    with pytest.raises(ValueError, match="no"):
        update_readme(tmp_path / "bare.md", "x")


def test_the_oracle_is_the_better_peer_per_shape():
    """Issue 14's bar: per shape the peer with the lower CD (a failed peer loses),
    its CD and F1 averaged; absent unless both peers ran on every shape."""
    recs = [
        _rec("a", "poisson", 0.30, 0.80),
        _rec("a", "bpa", 0.25, 0.90),
        _rec("b", "poisson", 0.40, 0.70),
        _rec("b", "bpa", None, 0.0),
    ]
    o = peer_oracle(recs, "noisy")
    assert o == {"cd": pytest.approx(0.325), "f1_0.005": pytest.approx(0.8), "shapes": 2}
    assert peer_oracle(recs[:3], "noisy") is None  # b lacks ball pivoting
    data = {
        "meta": {
            "command": "c", "shapes": ["a", "b"], "variants": ["noisy"],
            "methods": ["poisson", "bpa"], "resolution": 64, "runtime_s": 1.0,
            "machine": {}, "finished": "now",
        },
        "means": category_means(recs, FLOORS),
        "records": recs,
    }  # fmt: skip
    row = next(ln for ln in readme_section(data, "x").splitlines() if ln.startswith("| noisy |"))
    assert row.endswith("| 0.325 / 0.800 |")


def test_the_self_check_line_counts_degraded_and_low_coverage():
    def ours(shape, status, coverage):
        r = _rec(shape, "ours_adaptive", 0.2, 0.9)
        r["info"] = {"self_check": {"status": status, "coverage": coverage}}
        return r

    recs = [ours("a", "ok", 0.99), ours("b", "ok", 0.85), ours("c", "degraded", 0.95)]
    line = self_check_line(recs)
    assert (
        line.startswith("Ours' self-check (no GT): 2 of 3")
        and "b noisy" in line
        and "c noisy" in line
    )
    assert self_check_line(RECORDS) is None  # records from before the check was recorded
    old = [_rec("d", "ours_baseline", 0.2, 0.9), _rec("e", "ours_adaptive", 0.2, 0.9)]
    assert self_check_line(old) is None
    assert self_check_line(recs + old).endswith("; 2 more from runs that did not record it.")
