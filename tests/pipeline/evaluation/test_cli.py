"""`geola eval`: options reach the suite; a spent budget lists blocks as not run."""

from __future__ import annotations

import json

from pipeline.cli import main
from pipeline.evaluation.report import README_BEGIN, README_END
from pipeline.evaluation.suite import SuiteConfig, run_suite
from tests.paths import MESHES


def test_zero_budget_runs_nothing_and_says_so(tmp_path):
    cfg = SuiteConfig.named(
        "quick", meshes_dir=MESHES, scans_dir=None, out=tmp_path, budget_s=0.0, command="t"
    )
    data = run_suite(cfg, log=lambda s: None)
    assert data["records"] == []
    assert len(data["meta"]["not_run"]) == 3  # 3 shapes x 1 variant, none attempted
    summary = (tmp_path / "summary.md").read_text()
    assert "**Not run**" in summary and "spot" in summary


def test_cli_rejects_unknown_shape(tmp_path, capsys):
    code = main(["eval", "--quick", "--shapes", "no_such_shape", "--out", str(tmp_path)])
    assert code == 2
    assert "no_such_shape" in capsys.readouterr().err


def test_cli_report_only_rebuilds_from_records(tmp_path):
    cfg = SuiteConfig.named(
        "quick", meshes_dir=MESHES, scans_dir=None, out=tmp_path, budget_s=0.0, command="t"
    )
    run_suite(cfg, log=lambda s: None)
    (tmp_path / "summary.md").unlink()
    readme = tmp_path / "README.md"
    readme.write_text(f"{README_BEGIN}\n{README_END}\n")
    args = ["eval", "--quick", "--out", str(tmp_path), "--report-only", "--readme", str(readme)]
    assert main(args) == 0
    assert "**Not run**" in (tmp_path / "summary.md").read_text()
    assert "(summary.md)" in readme.read_text()  # linked relative to the README
    assert json.loads((tmp_path / "records.json").read_text())["partial"] is False


def test_cli_rejects_a_missing_weights_file(tmp_path, capsys):
    code = main(["eval", "--quick", "--weights", str(tmp_path / "nope.pt"), "--out", str(tmp_path)])
    assert code == 2
    assert "weights file not found" in capsys.readouterr().err
    code = main(
        ["eval", "--suite", "scans", "--weights", str(tmp_path / "nope.pt"), "--out", str(tmp_path)]
    )
    assert code == 2


def test_weights_reach_ours():
    """``--weights`` judges candidate weights: ours runs with them, the rest at the defaults."""
    import numpy as np

    from pipeline.evaluation.methods import run_method
    from pipeline.udf.checkpoint import WEIGHTS_DIR

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(3000, 3))
    pts = 0.35 * pts / np.linalg.norm(pts, axis=1, keepdims=True)
    weights = WEIGHTS_DIR / "losf_lidar3.pt"
    run = run_method("ours_adaptive", pts, resolution=32, weights=str(weights))
    assert run.error is None, run.error
    assert run.info["model"]["name"] == "losf-lidar3"
    default = run_method("ours_adaptive", pts, resolution=32)
    assert default.info["model"]["name"] != "losf-lidar3"


def test_cli_rejects_bad_options(tmp_path, capsys):
    """``--options`` is checked before anything runs: not JSON, not an object, an
    unknown option, or one that has its own argument is a usage error, not a traceback."""
    for text, said in [
        ("{restore", "not JSON"),
        ("[1]", "not a JSON object"),
        ('{"no_such_option": 1}', "no_such_option"),
        ('{"mode": "baseline"}', "--methods"),
    ]:
        try:
            code = main(["eval", "--quick", "--options", text, "--out", str(tmp_path)])
        except SystemExit as exc:  # argparse's usage error
            code = exc.code
        assert code == 2, text
        assert said in capsys.readouterr().err, text


def test_options_reach_ours_and_the_record(tmp_path):
    """``--options`` judges a candidate default: ours runs with it (here without the
    cut, so the double cover stays: about twice the faces), and the report says so."""
    import numpy as np

    from pipeline.evaluation.methods import run_method

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(3000, 3))
    pts = 0.35 * pts / np.linalg.norm(pts, axis=1, keepdims=True)
    base = run_method("ours_adaptive", pts, resolution=32)
    off = run_method("ours_adaptive", pts, resolution=32, options={"cut": False})
    assert base.error is None and off.error is None, (base.error, off.error)
    assert len(off.faces) > 1.5 * len(base.faces)

    cfg = SuiteConfig.named(
        "quick", meshes_dir=MESHES, scans_dir=None, out=tmp_path, budget_s=0.0,
        options={"restore_tolerance": 1.0}, command="t",
    )  # fmt: skip
    assert run_suite(cfg, log=lambda s: None)["meta"]["options"] == {"restore_tolerance": 1.0}
