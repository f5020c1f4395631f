"""The inference API: world units in and out, shipped weights, chunking, errors."""

import numpy as np
import pytest

from pipeline.udf import K, load_predictor
from pipeline.udf.checkpoint import DEFAULT_WEIGHTS, sha256
from pipeline.udf.synthetic import generate


@pytest.fixture(scope="module")
def predictor():
    return load_predictor(device="cpu", precision="fp32")


@pytest.fixture(scope="module")
def data():
    return generate(300, seed=7)


def test_info(predictor):
    info = predictor.info
    for key in ("name", "params", "flops_per_query", "weights", "sha256"):
        assert key in info
    assert info["weights"] == str(DEFAULT_WEIGHTS)
    assert info["sha256"] == sha256(DEFAULT_WEIGHTS)
    assert DEFAULT_WEIGHTS.stat().st_size < 10 * 2**20


def test_predict_world_units(predictor, data):
    """Scaling and moving a patch scales the prediction and nothing else."""
    u = predictor.predict(data.queries, data.patches)
    assert u.shape == (300,) and u.dtype == np.float32
    u2 = predictor.predict(data.queries * 10 + 3, data.patches * 10 + 3)
    np.testing.assert_allclose(u2, 10 * u, rtol=1e-3, atol=1e-5)


def test_predict_world_units_bf16(predictor, data):
    """The same in bf16 where the CPU runs it; a clear refusal where it cannot."""
    import torch

    from pipeline.udf.infer import bf16_is_fast

    if not bf16_is_fast(torch.device("cpu")):
        with pytest.raises(ValueError, match="bf16 units"):
            load_predictor(device="cpu", precision="bf16")
        return
    u = predictor.predict(data.queries, data.patches)
    # bf16 per-point MLP: the fp32 rounding of the normalised coordinates moves a few
    # values across a bf16 rounding step (<1 % here, 0.2 % on average)
    bf = load_predictor(device="cpu", precision="bf16")
    b1, b2 = (
        bf.predict(data.queries, data.patches),
        bf.predict(data.queries * 10 + 3, data.patches * 10 + 3),
    )
    np.testing.assert_allclose(b2, 10 * b1, rtol=2e-2, atol=1e-4)
    assert np.abs(b1 - u).mean() < 0.01 * np.abs(u).mean()


def test_chunking_does_not_change_values(data):
    a = load_predictor(device="cpu", chunk=7).predict(data.queries, data.patches)
    b = load_predictor(device="cpu", chunk=2048).predict(data.queries, data.patches)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_progress_and_abort(data):
    pred = load_predictor(device="cpu", chunk=100)
    seen = []
    pred.predict(data.queries, data.patches, progress=seen.append)
    # after each chunk (with several torch threads the last round of chunks is split
    # evenly between the worker threads, so there may be more calls than chunks)
    assert len(seen) >= 3 and seen[:2] == pytest.approx([1 / 3, 2 / 3])
    assert seen[-1] == 1.0 and all(a < b for a, b in zip(seen, seen[1:], strict=False))

    def stop(f):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        pred.predict(data.queries, data.patches, progress=stop)


def test_bad_inputs(predictor):
    with pytest.raises(ValueError, match="queries"):
        predictor.predict(np.zeros((4, 2)), np.zeros((4, K, 3)))
    with pytest.raises(ValueError, match="patches"):
        predictor.predict(np.zeros((4, 3)), np.zeros((4, 64, 3)))
    with pytest.raises(ValueError, match="patches"):
        predictor.predict(np.zeros((4, 3)), np.zeros((5, K, 3)))
    assert predictor.predict(np.zeros((0, 3)), np.zeros((0, K, 3))).shape == (0,)


def test_bad_weights(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_predictor(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt"):
        load_predictor(bad)
    with pytest.raises(ValueError, match="device"):
        load_predictor(device="tpu")
