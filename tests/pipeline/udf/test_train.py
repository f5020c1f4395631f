"""A tiny training run lowers the loss; checkpoints resume; ``geola train`` runs."""

import json

import torch

from pipeline.cli import main
from pipeline.udf import load_predictor
from pipeline.udf.config import ModelConfig, TrainConfig
from pipeline.udf.model import LocalUDFNet
from pipeline.udf.synthetic import SyntheticConfig, generate
from pipeline.udf.train import _lr, evaluate_mae, random_rotations, train

TINY = SyntheticConfig(families={"smooth": 1.0}, queries_per_surface=8, n_in=(12.0, 200.0))


def _cfg(**kw):
    base = dict(
        model=ModelConfig(width=16, n_sorted=8, head=32, geo_features=False, geo_skip=False),
        steps=60,
        batch=32,
        lr=3e-3,
        dataset_size=256,
        dataset_chunk=256,
        val_size=128,
        val_every=30,
        ckpt_every=30,
        seed=1,
    )
    base.update(kw)
    return TrainConfig(**base)


def test_tiny_run_lowers_the_loss(tmp_path):
    """From scratch (no geometric skip, which would start near the answer)."""
    cfg = _cfg()
    val = generate(128, seed=77, config=TINY)
    torch.manual_seed(cfg.seed)  # train() initialises the same way
    before = evaluate_mae(LocalUDFNet(cfg.model), val, r=TINY.r)
    losses = []
    res = train(
        cfg,
        tmp_path,
        synthetic=TINY,
        progress=lambda s, st: losses.append(st["loss"]),
        log=lambda s: None,
    )
    assert res["step"] == 60
    after = evaluate_mae(load_predictor(tmp_path / "last.ckpt", device="cpu").model, val, r=TINY.r)
    assert after < 0.8 * before  # measured 0.235 r -> 0.154 r
    assert losses[-1] < losses[0]
    for name in ("config.json", "last.ckpt", "best.pt", "best.json"):
        assert (tmp_path / name).is_file()
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["model"]["width"] == 16 and cfg["synthetic"]["families"] == {"smooth": 1.0}
    pred = load_predictor(tmp_path / "best.pt", device="cpu")
    assert pred.info["params"] > 0 and pred.info["trained"]["step"] in (30, 60)


def test_resume_continues_from_the_checkpoint(tmp_path):
    train(_cfg(steps=30), tmp_path, synthetic=TINY, log=lambda s: None)
    ck = torch.load(tmp_path / "last.ckpt", weights_only=True)
    assert ck["step"] == 30 and {"weights", "optimiser", "config", "step"} <= set(ck)
    logs = []
    res = train(_cfg(steps=40), tmp_path, synthetic=TINY, resume=True, log=logs.append)
    assert res["step"] == 40
    assert any("resumed" in s and "30" in s for s in logs)
    assert load_predictor(tmp_path / "last.ckpt", device="cpu").info["trained"]["step"] == 40


def test_lr_schedule():
    cfg = _cfg(steps=1000, lr=1e-3, lr_final=1e-5)
    assert _lr(cfg, 0) < _lr(cfg, 99) <= 1e-3
    assert abs(_lr(cfg, 1000) - 1e-5) < 1e-9
    assert abs(_lr(cfg, 200, time_frac=1.0) - 1e-5) < 1e-9  # the time budget ends the decay


def test_random_rotations_are_rotations():
    rot = random_rotations(100, torch.Generator().manual_seed(0))
    torch.testing.assert_close(
        rot @ rot.transpose(1, 2), torch.eye(3).expand(100, 3, 3), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(torch.linalg.det(rot), torch.ones(100), atol=1e-5, rtol=0)


def test_cli_train(tmp_path, capsys):
    conf = tmp_path / "c.json"
    conf.write_text(
        json.dumps(
            {
                "model": {"width": 8, "n_sorted": 4, "head": 16},
                "steps": 5,
                "batch": 16,
                "dataset_size": 128,
                "dataset_chunk": 128,
                "val_size": 64,
                "val_every": 5,
                "ckpt_every": 5,
                "synthetic": {
                    "families": {"smooth": 1.0},
                    "n_in": [12, 100],
                    "queries_per_surface": 8,
                },
            }
        )
    )
    assert main(["train", "--config", str(conf), "--out", str(tmp_path / "run")]) == 0
    assert (tmp_path / "run" / "best.pt").is_file()
    assert '"step": 5' in capsys.readouterr().out
    conf.write_text(json.dumps({"stepz": 3}))
    assert main(["train", "--config", str(conf), "--out", str(tmp_path / "run2")]) == 2


def test_fine_tuning_starts_from_init_weights(tmp_path):
    """``init_weights``: the run starts from those weights (lr 0 keeps them), and a
    model config that does not match them is refused."""
    import pytest

    from pipeline.udf.checkpoint import save_weights

    torch.manual_seed(123)
    src = LocalUDFNet(_cfg().model)
    save_weights(src, tmp_path / "init.pt", name="init")
    cfg = _cfg(
        steps=3,
        lr=0.0,
        lr_final=0.0,
        val_every=3,
        ckpt_every=3,
        init_weights=str(tmp_path / "init.pt"),
    )
    logs = []
    train(cfg, tmp_path / "run", synthetic=TINY, log=logs.append)
    assert any("fine-tuning from" in s for s in logs)
    got = load_predictor(tmp_path / "run" / "best.pt", device="cpu").model.state_dict()
    for k, v in src.state_dict().items():
        torch.testing.assert_close(got[k], v)
    bad = _cfg(
        steps=1,
        model=ModelConfig(width=8, n_sorted=4, head=16, geo_features=False, geo_skip=False),
        init_weights=str(tmp_path / "init.pt"),
    )
    with pytest.raises(ValueError, match="init_weights"):
        train(bad, tmp_path / "run2", synthetic=TINY, log=lambda s: None)
