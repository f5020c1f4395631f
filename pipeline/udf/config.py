"""Configurations of the local-patch UDF network and of its training, with named presets."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any


@dataclass
class ModelConfig:
    """Sizes of :class:`pipeline.udf.model.LocalUDFNet`.

    The default ("small") costs about 2.3 MFLOP per query, so that the 10^5-10^6
    queries of one shape run in seconds on a 2-core CPU.
    """

    width: int = 64  # per-point feature width (also the query token width)
    n_sorted: int = 32  # nearest query-to-point distances (sorted) fed to the head
    head: int = 128  # first hidden width of the head
    k: int = 128  # points per patch
    geo_features: bool = True  # detached PCA-plane / quadric-fit features for the head
    geo_skip: bool = (
        True  # linear skip from those features to the output, starting at the quadric fit
    )
    out_beta: float = 20.0  # Softplus sharpness (normalised units): near-zero UDFs stay reachable

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(
                f"unknown model config keys {sorted(unknown)}; allowed: {sorted(names)}"
            )
        return cls(**d)


MODEL_PRESETS: dict[str, ModelConfig] = {
    "small": ModelConfig(),
    "large": ModelConfig(width=128, n_sorted=64, head=256),
}


@dataclass
class TrainConfig:
    """Everything ``geola train`` needs; written as ``config.json`` beside the weights."""

    model: ModelConfig = field(default_factory=ModelConfig)
    steps: int = 20_000
    batch: int = 256
    lr: float = 1e-3
    lr_final: float = 3e-5  # cosine decay to this
    weight_decay: float = 0.0
    seed: int = 0
    dataset_size: int = 200_000  # patches generated once, then re-rotated every epoch
    dataset_chunk: int = 4096  # generation block (memory bound)
    steps_per_chunk: int = 16  # a new chunk every this many steps until dataset_size
    val_size: int = 2048
    val_every: int = 500
    ckpt_every: int = 500
    threads: int = 1
    time_budget_s: float | None = (
        None  # stop (and finish the LR decay) after this much training time
    )
    device: str = "auto"
    name: str = "losf-small"
    init_weights: str | None = None  # fine-tune: start from these weights (path, repo-relative ok)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(
                f"unknown train config keys {sorted(unknown)}; allowed: {sorted(names)}"
            )
        model = d.pop("model", {})
        if isinstance(model, str):
            if model not in MODEL_PRESETS:
                raise ValueError(
                    f"unknown model preset {model!r}; allowed: {sorted(MODEL_PRESETS)}"
                )
            mcfg = MODEL_PRESETS[model]
        else:
            mcfg = ModelConfig.from_dict(model)
        return cls(model=mcfg, **d)
