"""Batched inference of the local-patch UDF network in world units."""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..device import resolve_device
from .checkpoint import DEFAULT_WEIGHTS, load_weights, sha256
from .model import FusedUDF, LocalUDFNet, count_params, flops_per_query, normalise_patches

PRECISIONS = ("auto", "fp32", "bf16")


class UDFPredictor:
    """Predicts the unsigned distance of queries from their K-point patches.

    Each patch is normalised on its own (centroid of ``{q} + points``, farthest at
    distance 1), run through the network and scaled back, so inputs and outputs
    are in world units and a value never depends on the other queries of a call.

    Attributes
    ----------
    info : dict
        ``name``, ``params``, ``flops_per_query``, ``weights`` (path), ``sha256``,
        ``device``, ``chunk``, ``k``; recorded in reconstruction reports.
    """

    def __init__(
        self,
        model: LocalUDFNet,
        *,
        device: str | torch.device = "auto",
        chunk: int | None = None,
        precision: str = "auto",
        fused: bool = True,
        block: int | None = None,
        info: dict[str, Any] | None = None,
    ) -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        if chunk is not None and chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        self.device = resolve_device(device) if isinstance(device, str) else device
        self.model = model.to(self.device).eval()
        if precision == "auto":
            precision = "bf16" if bf16_is_fast(self.device) else "fp32"
        elif precision == "bf16" and fused and not bf16_is_fast(self.device):
            # oneDNN has no bf16 inner product without AVX512-BF16/AMX (it raises
            # "could not create a primitive descriptor" at the first call)
            raise ValueError(
                f"precision 'bf16' needs bf16 units on {self.device} (CPU: AVX512-BF16 or "
                "AMX); this machine has none: use 'auto' or 'fp32'"
            )
        self.precision = precision
        # None: per call, 16384 on CUDA, 2048 on CPU. With ``fused`` (the default) the
        # chunk only bounds the (chunk, K, 7) inputs and the per-patch fits; the
        # per-point MLP runs over blocks of ``block`` patches (32 on CPU, so its
        # activations stay in cache; the whole chunk on CUDA). The unfused
        # reference (``fused=False``) runs whole chunks through the module.
        self.chunk = chunk
        self.fused = fused
        self.block = block
        self.k = model.config.k
        self._executor: ThreadPoolExecutor | None = None
        self._executor_size = 0
        self._executor_pid = 0
        self.last_call: dict[str, int] = {"queries": 0, "point_slots": 0}
        self._fast = (
            FusedUDF(
                self.model,
                dtype=torch.bfloat16 if precision == "bf16" else torch.float32,
                block=block or (32 if self.device.type == "cpu" else 1 << 30),
            )
            if fused
            else None
        )
        self.info: dict[str, Any] = {
            "name": "untitled",
            "params": count_params(model),
            "flops_per_query": flops_per_query(model.config),
            "weights": None,
            "sha256": None,
            **(info or {}),
            "device": str(self.device),
            "chunk": chunk or "auto",
            "precision": precision,
            "fused": fused,
            "k": self.k,
        }

    def _auto_chunk(self) -> int:
        if self.device.type == "cuda":
            return 16384
        if self.fused:
            return 2048
        return 512 if torch.get_num_threads() == 1 else 8192

    def _workers(self) -> int:
        """Worker threads for the fused CPU path: as many as torch has threads. Each
        runs whole chunks on one torch thread, so the many small products of the
        cache-sized blocks never wait at a thread barrier (an OpenMP team over a
        32-patch block spent most of its time synchronising: 2 threads were 3x
        slower than 1 on the shared 2-core box)."""
        if self._fast is None or self.device.type != "cpu":
            return 1
        return max(1, torch.get_num_threads())

    def _pool(self, workers: int) -> ThreadPoolExecutor:
        # a forked child (tiling workers) inherits the pool object but not its threads
        if self._executor is not None and self._executor_pid != os.getpid():
            self._executor = None
        if self._executor is None or self._executor_size != workers:
            if self._executor is not None:
                self._executor.shutdown()
            self._executor_pid = os.getpid()
            self._executor = ThreadPoolExecutor(
                workers, thread_name_prefix="udf", initializer=torch.set_num_threads, initargs=(1,)
            )
            self._executor_size = workers
        return self._executor

    def _run(
        self,
        q: np.ndarray,
        p: np.ndarray,
        w: np.ndarray | None,
        out: np.ndarray,
        start: int,
        stop: int,
    ) -> int:
        """Values of rows [start, stop) into ``out`` (inference and autocast are
        thread-local: entered here, in whichever thread runs the chunk); returns
        the point slots the per-point MLP ran on."""
        autocast = torch.autocast(
            self.device.type,
            dtype=torch.bfloat16,
            enabled=self.precision == "bf16" and self._fast is None,
        )
        with torch.inference_mode(), autocast:
            qt = torch.from_numpy(q[start:stop]).to(self.device)
            pt = torch.from_numpy(p[start:stop]).to(self.device)
            wt = None
            if w is not None:  # the chunk's rows are sorted by used slots: cut to them
                wc = w[start:stop]
                used = int(np.flatnonzero(wc.any(axis=0)).max(initial=0)) + 1
                wt = torch.from_numpy(np.ascontiguousarray(wc[:, :used])).to(self.device)
                pt = pt[:, :used]
            if self._fast is not None:
                u, slots = self._fast.evaluate(qt, pt, wt)
            else:
                qn, pn, scale = normalise_patches(qt, pt, weights=wt)
                u, slots = self.model(qn, pn, wt) * scale, pt.shape[0] * pt.shape[1]
            out[start:stop] = u.float().cpu().numpy()
        return slots

    def predict(
        self,
        queries: np.ndarray,
        patches: np.ndarray,
        *,
        weights: np.ndarray | None = None,
        progress: Callable[[float], None] | None = None,
    ) -> np.ndarray:
        """UDF at each query, in the world units of the inputs.

        Parameters
        ----------
        queries : (m, 3) float32
        patches : (m, K, 3) float32
            The K points of each query's patch (neighbours within r, resampled);
            with ``weights``, (m, s, 3), s <= K: each patch as a weighted set.
        weights : (m, s) float32, optional
            Copies of each slot (rows sum to K; 0 after a row's last point), as
            :func:`pipeline.patches.build_sets` makes them: the same values as
            the K-slot patches they expand to, with the per-point work done
            once per distinct point.
        progress : callable(fraction), optional
            Called after each chunk with the fraction done; may raise to abort.

        Returns
        -------
        (m,) float32
        """
        q = np.ascontiguousarray(queries, dtype=np.float32)
        p = np.asarray(patches, dtype=np.float32)
        if q.ndim != 2 or q.shape[1] != 3:
            raise ValueError(f"queries must be (m, 3), got {q.shape}")
        width = p.shape[1] if p.ndim == 3 else -1
        ok = width == self.k if weights is None else 1 <= width <= self.k
        if p.ndim != 3 or p.shape[2] != 3 or not ok or p.shape[0] != q.shape[0]:
            want = f"(m, {self.k}, 3)" if weights is None else f"(m, s <= {self.k}, 3)"
            raise ValueError(f"patches must be {want} with m = {q.shape[0]}, got {p.shape}")
        m = q.shape[0]
        w = None
        order = None
        if weights is not None:
            w = np.asarray(weights, dtype=np.float32)
            if w.shape != p.shape[:2]:
                raise ValueError(f"weights must be {p.shape[:2]}, got {w.shape}")
            # rows sorted by used slots, so that each chunk is cut to few of them
            used = np.where(w > 0, np.arange(1, w.shape[1] + 1, dtype=np.int32), 0).max(axis=1)
            order = np.argsort(used, kind="stable")
            q, p, w = q[order], p[order], w[order]
        p = np.ascontiguousarray(p)
        out = np.empty(m, dtype=np.float32)
        chunk = self.chunk or self._auto_chunk()
        workers = self._workers()
        slots = 0
        if workers > 1:  # one chunk per worker thread, each on one torch thread
            pool = self._pool(workers)
            step = chunk * workers
            for start in range(0, m, step):
                stop = min(start + step, m)
                size = -(-(stop - start) // workers)  # the last step split evenly too
                ends = [(a, min(a + size, stop)) for a in range(start, stop, size)]
                futures = [pool.submit(self._run, q, p, w, out, a, b) for a, b in ends]
                for f, (_, b) in zip(futures, ends, strict=True):
                    slots += f.result()
                    if progress is not None:
                        progress(b / m)
        else:
            for start in range(0, m, chunk):
                stop = min(start + chunk, m)
                slots += self._run(q, p, w, out, start, stop)
                if progress is not None:
                    progress(stop / m)
        if m == 0 and progress is not None:
            progress(1.0)
        # what the last call cost: read by the pipeline's report (the FLOPs of a
        # weighted set follow its slots, pipeline.udf.flops_per_query)
        self.last_call = {"queries": m, "point_slots": slots}
        if order is not None:
            unsorted = np.empty_like(out)
            unsorted[order] = out
            out = unsorted
        return out


def bf16_is_fast(device: torch.device) -> bool:
    """Whether bfloat16 matmuls run on native units here: CUDA with bf16 support, or a
    CPU that oneDNN runs bf16 on natively (AVX512-BF16 / AMX; elsewhere it emulates
    them, slower than fp32)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type != "cpu" or not torch.backends.mkldnn.is_available():
        return False
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def load_predictor(
    weights: str | Path | None = None,
    *,
    device: str = "auto",
    chunk: int | None = None,
    precision: str = "auto",
    fused: bool = True,
    block: int | None = None,
) -> UDFPredictor:
    """The predictor for a weights file; ``None`` loads the shipped checkpoint.

    Parameters
    ----------
    weights : path, optional
        A file written by :func:`pipeline.udf.checkpoint.save_weights` or a training
        checkpoint (``step-*.ckpt``).
    device : str
        ``"auto"`` (CUDA when present, else CPU), ``"cpu"`` or ``"cuda[:i]"``.
    chunk : int
        Queries per forward pass; default: 16384 on CUDA, 2048 on CPU (fused; the
        unfused reference: 512 with one torch thread, 8192 with more).
    precision : {"auto", "fp32", "bf16"}
        ``"bf16"`` runs the per-point MLP and the attention products in bfloat16
        (fp32 accumulation; the normalisation, the geometric fits, the query
        token and the head stay fp32); ``"auto"`` (default) picks it where the
        hardware has bf16 units (:func:`bf16_is_fast`), else fp32. Its cost in
        accuracy and its speed are in ``benchmarks/bench_udf.py``.
    fused : bool
        The cache-blocked, folded inference path (:class:`~pipeline.udf.model.FusedUDF`,
        default) or the plain module forward (the reference).
    block : int, optional
        Patches per block of the fused per-point MLP (default 32 on CPU).
    """
    path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
    model, meta = load_weights(path)
    info = {
        "name": meta["name"],
        "weights": str(path),
        "sha256": sha256(path),
        "trained": meta.get("meta", {}),
    }
    return UDFPredictor(
        model,
        device=device,
        chunk=chunk,
        precision=precision,
        fused=fused,
        block=block,
        info=info,
    )
