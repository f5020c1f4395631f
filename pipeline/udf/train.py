"""Training loop of the local-patch UDF network on synthetic patches (``geola train``)."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..device import resolve_device
from .checkpoint import load_weights, save_weights
from .config import TrainConfig
from .model import LocalUDFNet, count_params, flops_per_query, normalise_patches
from .synthetic import PatchSet, SyntheticConfig, generate


def random_rotations(n: int, generator: torch.Generator) -> torch.Tensor:
    """(n, 3, 3) rotations uniform over SO(3) (normalised Gaussian quaternions)."""
    q = torch.randn(n, 4, generator=generator)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        dim=1,
    ).reshape(n, 3, 3)


def l1_loss(
    model: LocalUDFNet, q: torch.Tensor, p: torch.Tensor, udf: torch.Tensor
) -> torch.Tensor:
    """Mean |pred - gt| in normalised patch units (the scale the network works in)."""
    qn, pn, scale = normalise_patches(q, p)
    return (model(qn, pn) - udf / scale).abs().mean()


@torch.no_grad()
def evaluate_mae(model: LocalUDFNet, data: PatchSet, *, r: float, chunk: int = 2048) -> float:
    """Mean absolute error in units of ``r`` (world prediction vs exact UDF)."""
    model.eval()
    errs = []
    for s in range(0, len(data), chunk):
        q = torch.from_numpy(data.queries[s : s + chunk])
        p = torch.from_numpy(data.patches[s : s + chunk])
        qn, pn, scale = normalise_patches(q, p)
        pred = model(qn, pn) * scale
        errs.append((pred - torch.from_numpy(data.udf[s : s + chunk])).abs())
    model.train()
    return float(torch.cat(errs).mean()) / r


class _Pool:
    """Training patches, grown chunk by chunk so that training starts at once.

    Each chunk comes from its own seed and is cached as ``out/pool/chunk-NNNNN.npz``,
    so a resumed run reloads (or rebuilds) the same pool. Storage is preallocated
    to ``dataset_size`` so growing never copies the pool.
    """

    def __init__(self, cfg: TrainConfig, synth: SyntheticConfig, cache: Path | None) -> None:
        self.cfg, self.synth, self.cache = cfg, synth, cache
        n, k = cfg.dataset_size, cfg.model.k
        self.q = torch.empty(n, 3)
        self.p = torch.empty(n, k, 3)
        self.u = torch.empty(n)
        self.size = 0
        self.chunks = 0

    def grow(self) -> bool:
        if self.size >= self.cfg.dataset_size:
            return False
        n = min(self.cfg.dataset_chunk, self.cfg.dataset_size - self.size)
        path = self.cache / f"chunk-{self.chunks:05d}.npz" if self.cache else None
        if path is not None and path.is_file():
            z = np.load(path)
            q, p, u = z["queries"], z["patches"], z["udf"]
        else:
            part = generate(n, seed=self.cfg.seed * 100_003 + self.chunks + 1, config=self.synth)
            q, p, u = part.queries, part.patches, part.udf
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                np.savez(path.with_suffix(".tmp.npz"), queries=q, patches=p, udf=u)
                path.with_suffix(".tmp.npz").replace(path)
        s, e = self.size, self.size + len(u)
        self.q[s:e], self.p[s:e], self.u[s:e] = (torch.from_numpy(a) for a in (q, p, u))
        self.size, self.chunks = e, self.chunks + 1
        return True

    def cached_next(self) -> bool:
        """Whether the next chunk is already on disk (and fits)."""
        return (
            self.cache is not None
            and self.size < self.cfg.dataset_size
            and (self.cache / f"chunk-{self.chunks:05d}.npz").is_file()
        )

    def tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.q[: self.size], self.p[: self.size], self.u[: self.size]


def train(
    config: TrainConfig,
    out: str | Path,
    *,
    resume: bool = False,
    synthetic: SyntheticConfig | None = None,
    progress: Callable[[int, dict[str, float]], None] | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train, writing ``config.json``, ``last.ckpt`` (+ ``step-*.ckpt``) and ``best.pt`` in ``out``.

    Parameters
    ----------
    config : TrainConfig
    out : path
        Run folder; created.
    resume : bool
        Continue from ``out/last.ckpt`` (step, weights, optimiser) when it exists.
    synthetic : SyntheticConfig, optional
        Training distribution (default: all families, noise, outliers).
    progress : callable(step, stats), optional
        Called after each step.

    Returns
    -------
    dict
        ``step``, ``loss`` (last running mean), ``val_mae_r`` (best), ``seconds``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    synth = synthetic or SyntheticConfig()
    torch.set_num_threads(max(1, config.threads))
    device = resolve_device(config.device)
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    model = LocalUDFNet(config.model).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    step, best, elapsed0 = 0, math.inf, 0.0
    last = out / "last.ckpt"
    if resume and last.is_file():
        ck = torch.load(last, map_location="cpu", weights_only=True)
        model.load_state_dict(ck["weights"])
        opt.load_state_dict(ck["optimiser"])
        step, best = int(ck["step"]), float(ck.get("best", math.inf))
        elapsed0 = float(ck.get("elapsed", 0.0))
        gen.manual_seed(config.seed + step)
        log(f"resumed from {last} at step {step}")
    elif config.init_weights:
        init = _resolve_init(config.init_weights)
        src, _info = load_weights(init)
        if src.config != config.model:
            raise ValueError(f"init_weights {init}: model {src.config} != config {config.model}")
        model.load_state_dict(src.state_dict())
        log(f"fine-tuning from {init}")
    (out / "config.json").write_text(
        json.dumps({**config.to_dict(), "synthetic": _synth_dict(synth)}, indent=2) + "\n"
    )
    val = generate(config.val_size, seed=config.seed + 999_331, config=synth)
    pool = _Pool(config, synth, out / "pool")
    pool.grow()
    # reload every cached chunk (a resumed run keeps all the data it had), then
    # rebuild the pool to where a resumed run should be (same seeds)
    while pool.cached_next():
        pool.grow()
    while resume and step and pool.size < min(config.dataset_size, _pool_target(config, step)):
        pool.grow()
    log(
        f"model {config.name}: {count_params(model)} params, {flops_per_query(config.model) / 1e6:.2f} MFLOP/query, device {device}"
    )
    t0, running = time.time(), None
    gen_every = max(
        1, config.dataset_chunk // config.batch
    )  # about one epoch of new data per chunk
    model.train()
    budget = config.time_budget_s

    def elapsed() -> float:
        return elapsed0 + time.time() - t0

    while step < config.steps and (budget is None or elapsed() < budget):
        if step % gen_every == 0 and pool.size < _pool_target(config, step):
            pool.grow()
        q_all, p_all, u_all = pool.tensors()
        idx = torch.randint(0, len(u_all), (config.batch,), generator=gen)
        rot = random_rotations(config.batch, gen)
        q = torch.einsum("bij,bj->bi", rot, q_all[idx]).to(device)
        p = torch.einsum("bij,bkj->bki", rot, p_all[idx]).to(device)
        u = u_all[idx].to(device)
        lr = _lr(config, step, elapsed() / budget if budget else 0.0)
        for g in opt.param_groups:
            g["lr"] = lr
        loss = l1_loss(model, q, p, u)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        lv = loss.item()
        running = lv if running is None else 0.98 * running + 0.02 * lv
        stats = {"loss": running, "lr": lr, "pool": pool.size}
        done = step == config.steps or (budget is not None and elapsed() >= budget)
        if step % config.val_every == 0 or done:
            mae = evaluate_mae(model, val, r=synth.r)
            stats["val_mae_r"] = mae
            if mae < best:
                best = mae
                save_weights(
                    model,
                    out / "best.pt",
                    name=config.name,
                    meta={
                        "step": step,
                        "val_mae_r": mae,
                        "seconds": elapsed(),
                        "patches_seen": step * config.batch,
                        "pool": pool.size,
                    },
                )
            log(
                f"step {step}: loss {running:.4f} val MAE {mae:.4f} r (best {best:.4f}) pool {pool.size} "
                f"{elapsed():.0f}s"
            )
        if step % config.ckpt_every == 0 or done:
            ck = {
                "step": step,
                "weights": model.state_dict(),
                "optimiser": opt.state_dict(),
                "config": config.to_dict(),
                "best": best,
                "elapsed": elapsed(),
            }
            torch.save(ck, out / "last.tmp")
            (out / "last.tmp").replace(last)
        if progress is not None:
            progress(step, stats)
    return {"step": step, "loss": running, "val_mae_r": best, "seconds": elapsed()}


def _resolve_init(path: str) -> Path:
    """``init_weights`` as given, else relative to the repository root."""
    p = Path(path)
    if p.is_file() or p.is_absolute():
        return p
    return Path(__file__).resolve().parents[2] / p


def _pool_target(cfg: TrainConfig, step: int) -> int:
    """Pool size wanted at ``step``: grows one chunk per ``chunk / batch`` steps."""
    gen_every = cfg.steps_per_chunk
    return min(cfg.dataset_size, (step // gen_every + 1) * cfg.dataset_chunk)


def _lr(cfg: TrainConfig, step: int, time_frac: float = 0.0) -> float:
    """Linear warm-up, then cosine decay over steps or over the time budget, whichever ends first."""
    warm = min(200, cfg.steps // 10 + 1)
    if step < warm:
        return cfg.lr * (step + 1) / warm
    t = max((step - warm) / max(1, cfg.steps - warm), time_frac)
    return cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * min(1.0, t)))


def _synth_dict(s: SyntheticConfig) -> dict[str, Any]:
    from dataclasses import asdict

    return asdict(s)


def synthetic_from_dict(d: dict[str, Any] | None) -> SyntheticConfig:
    """A :class:`SyntheticConfig` from the ``synthetic`` block of a config file."""
    if not d:
        return SyntheticConfig()
    d = dict(d)
    for key in ("n_in", "heavy_noise", "heavy_noise_bases", "two_sheet_gap"):
        if key in d:
            d[key] = tuple(d[key])
    return replace(SyntheticConfig(), **d)
