"""``benchmarks/bench_gpu.py``: the GPU-against-CPU benchmark runs end to end
on the CPU (the comparison, the table, the JSON), and says why when asked for
a CUDA device that is not there."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_gpu", ROOT / "benchmarks" / "bench_gpu.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_gpu"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_cpu_against_cpu_agrees_and_writes_every_stage(tmp_path, capsys):
    bench = _bench()
    out = tmp_path / "gpu.json"
    rc = bench.main(
        ["--device", "cpu", "--shapes", "spot", "--variants", "clean", "--points", "3000",
         "--resolution", "48", "--threads", "1", "--out", str(out)]
    )  # fmt: skip
    assert rc == 0
    data = json.loads(out.read_text())
    (row,) = data["rows"]
    for side in ("ref", "dev"):
        run = row[side]
        assert run["total"] > 0 and run["evaluated"] > 0 and run["faces"] > 0
        assert {"patch", "udf", "extract", "udf_qps", "cd", "f1_0.005"} <= set(run)
        assert run["peak_gpu_bytes"] is None  # no CUDA run
    # the same device twice: the same mesh (the runs are deterministic)
    assert row["agree"] and row["gap_mean_voxels"] < 1e-6
    assert "| spot | clean | cpu |" in capsys.readouterr().out


def test_asking_for_a_missing_gpu_says_so(capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    assert _bench().main(["--device", "cuda", "--shapes", "spot"]) == 2
    assert "no CUDA device here" in capsys.readouterr().err
