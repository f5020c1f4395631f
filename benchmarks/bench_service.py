"""Service figures on this machine: upload throughput, job latency, cancel latency, bulk zip.

Starts its own stack (SeaweedFS on free ports, Redis DB 14 with its own key
prefix, one CPU Celery worker, the API) exactly as the tests do, prints one
table per figure and stops everything. Run:

    .venv/bin/python benchmarks/bench_service.py [--upload-mib 64] [--resolution 64]

Timings on shared machines are noisy: compare rows of one run, not runs.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import secrets
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service import stack  # noqa: E402
from tests.paths import SCANS  # noqa: E402


def _wait(c: httpx.Client, job_id: str, states=("succeeded", "failed", "cancelled"), poll=0.05):
    while True:
        job = c.get(f"/v1/jobs/{job_id}").json()
        if job["state"] in states:
            return job
        time.sleep(poll)


def _table(title: str, header: list[str], rows: list[list]) -> None:
    print(f"\n{title}")
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows, strict=True)]
    fmt = "  ".join(f"{{:>{w}}}" for w in widths)
    print(fmt.format(*header))
    for r in rows:
        print(fmt.format(*r))


def start_stack(
    tmp: Path, procs: list, *, worker_env: dict | None = None
) -> tuple[httpx.Client, dict]:
    """SeaweedFS, one CPU Celery worker and the API on free ports, as the tests
    run them; the servers go into ``procs`` for :func:`stop_all`. Returns a
    client of the API with the bench tenant's key, and the settings."""
    tag = secrets.token_hex(3)
    key = "gk_bench_" + secrets.token_hex(8)
    sw = stack.start_seaweed(tmp / "sw", access_key="bench" + tag, secret_key=secrets.token_hex(16))
    env = {
        "GEOLA_STORAGE_BACKEND": "s3", "GEOLA_S3_ENDPOINT_URL": sw.endpoint,
        "GEOLA_S3_BUCKET": f"bench-{tag}", "GEOLA_S3_ACCESS_KEY": sw.access_key,
        "GEOLA_S3_SECRET_KEY": sw.secret_key, "GEOLA_REDIS_URL": "redis://127.0.0.1:6379/14",
        "GEOLA_REDIS_PREFIX": f"geola-bench-{tag}:", "GEOLA_QUEUE_GPU": f"gpu-b{tag}",
        "GEOLA_QUEUE_CPU": f"cpu-b{tag}", "GEOLA_DEVICE": "cpu", "GEOLA_TEMP_DIR": str(tmp),
        "GEOLA_API_KEYS": json.dumps({hashlib.sha256(key.encode()).hexdigest(): "bench"}),
        "GEOLA_MAX_UPLOAD_BYTES": str(4 * 1024**3), "GEOLA_PROGRESS_WRITE_INTERVAL_S": "0.5",
        "GEOLA_UPLOAD_PART_BYTES": str(8 * 1024**2),
        "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
    }  # fmt: skip
    procs.append(sw)
    stack.ensure_redis("redis://127.0.0.1:6379/0")
    procs.append(
        stack.start_worker(
            {**env, **(worker_env or {})},
            queues=[env["GEOLA_QUEUE_GPU"], env["GEOLA_QUEUE_CPU"]],
            name=f"bench{tag}@%h",
            log=tmp / "worker.log",
        )
    )
    port = stack.free_port()
    procs.append(stack.start_api(env, port=port, log=tmp / "api.log"))
    c = httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"X-API-Key": key}, timeout=600)
    while c.get("/readyz").json()["workers"]["count"] < 1:
        time.sleep(0.5)
    return c, env


def stop_all(procs: list, env: dict | None, tmp: Path) -> None:
    """Stop the API and worker, then SeaweedFS; drop the bench's Redis keys and files."""
    import shutil
    import subprocess

    import redis

    for p in reversed(procs):
        if isinstance(p, subprocess.Popen):
            stack.stop(p, grace=15)
        else:
            p.stop()
    if env is not None:
        r = redis.Redis.from_url(env["GEOLA_REDIS_URL"])
        keys = list(r.scan_iter(match=env["GEOLA_REDIS_PREFIX"] + "*"))
        if keys:
            r.delete(*keys)
    shutil.rmtree(tmp, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--upload-mib", type=int, default=64, help="size of the synthetic NPY upload")
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="geola-bench-"))
    procs: list = []
    env = None
    try:
        c, env = start_stack(tmp, procs)

        # 1. streamed multipart upload of a synthetic NPY cloud (parsed by read_points)
        n = args.upload_mib * 1024**2 // 24
        pts = np.random.default_rng(0).random((n, 3))
        big = tmp / "big.npy"
        np.save(big, pts)
        size = big.stat().st_size
        rows = []
        with open(big, "rb") as f:
            t = time.perf_counter()
            r = c.post("/v1/jobs", files={"file": ("big.npy", f)}, data={"resolution": "16"})
            wall = time.perf_counter() - t
        assert r.status_code == 202, r.text
        job = r.json()
        c.post(f"/v1/jobs/{job['id']}/cancel")
        up, val = job["timings"]["upload"], job["timings"]["validate"]
        rows.append(
            [
                "POST /v1/jobs (multipart)",
                f"{size / 2**20:.0f}",
                f"{wall:.2f}",
                f"{size / 2**20 / wall:.0f}",
                f"{up:.2f}",
                f"{val:.2f}",
            ]
        )
        # 2. presigned multipart: client -> S3 direct; API time = create + complete (validation)
        t = time.perf_counter()
        up_r = c.post(
            "/v1/uploads", json={"filename": "big.npy", "size": size, "resolution": 16}
        ).json()
        api1 = time.perf_counter() - t
        t = time.perf_counter()
        with open(big, "rb") as f:
            for p in up_r["parts"]:
                assert (
                    httpx.put(p["url"], content=f.read(up_r["part_size"]), timeout=600).status_code
                    == 200
                )
        put_s = time.perf_counter() - t
        t = time.perf_counter()
        r = c.post(f"/v1/uploads/{up_r['upload_id']}/complete")
        api2 = time.perf_counter() - t
        assert r.status_code == 202, r.text
        c.post(f"/v1/jobs/{up_r['upload_id']}/cancel")
        total = api1 + put_s + api2
        rows.append(
            [
                "presigned parts + complete",
                f"{size / 2**20:.0f}",
                f"{total:.2f}",
                f"{size / 2**20 / total:.0f}",
                f"PUTs {put_s:.2f}",
                f"API {api1 + api2:.2f}",
            ]
        )
        _table("Upload (S3 backend on SeaweedFS; validate = read_points parse of the whole file)",
               ["path", "MiB", "wall s", "MiB/s", "upload s", "validate s"], rows)  # fmt: skip

        # 3. job latency at the test resolution
        rows = []
        for scan in ("laspy_simple.las", "pcl_lamppost.pcd", "laspy_autzen_trim.laz"):
            for _ in range(args.repeats):
                data = (SCANS / scan).read_bytes()
                t = time.perf_counter()
                r = c.post(
                    "/v1/jobs",
                    files={"file": (scan, data)},
                    data={"resolution": str(args.resolution)},
                )
                job = _wait(c, r.json()["id"])
                wall = time.perf_counter() - t
                tm = job["timings"]
                d = job["metrics"].get("input_to_mesh", {})
                rows.append([scan, job["state"], f"{wall:.2f}", f"{tm.get('queue_wait', 0):.2f}", f"{tm.get('total', 0):.2f}",
                             f"{tm.get('patch', 0):.2f}", f"{tm.get('udf', 0):.2f}", f"{tm.get('extract', 0):.2f}",
                             f"{tm.get('metrics', 0):.2f}", f"{tm.get('store', 0):.2f}", job["counts"].get("faces", 0),
                             f"{d.get('p95', float('nan')):.3g}"])  # fmt: skip
        _table(f"Job latency, resolution {args.resolution}, 1 CPU worker (seconds; p95 = input->mesh distance, input units)",
               ["scan", "state", "submit->done", "queue", "pipeline", "patch", "udf", "extract", "metrics", "store", "faces", "p95"], rows)  # fmt: skip

        # 4. cancel latency on a long job
        rows = []
        for _ in range(args.repeats):
            data = (SCANS / "laspy_autzen_trim.laz").read_bytes()
            job_id = c.post(
                "/v1/jobs", files={"file": ("a.laz", data)}, data={"resolution": "256"}
            ).json()["id"]
            _wait(c, job_id, ("running",), poll=0.02)
            time.sleep(1.0)
            t = time.perf_counter()
            c.post(f"/v1/jobs/{job_id}/cancel")
            job = _wait(c, job_id, poll=0.02)
            rows.append([job["state"], f"{time.perf_counter() - t:.2f}"])
        _table(
            "Cancel a running job (resolution 256): cancel POST -> state cancelled",
            ["state", "seconds"],
            rows,
        )

        # 5. bulk zip of the finished jobs
        ids = [
            j["id"]
            for j in c.get("/v1/jobs", params={"state": "succeeded", "limit": 200}).json()["items"]
        ]
        t = time.perf_counter()
        r = c.post("/v1/downloads", json={"ids": ids, "formats": ["ply"]})
        wall = time.perf_counter() - t
        zf = zipfile.ZipFile(io.BytesIO(r.content))
        assert zf.testzip() is None
        _table("Bulk zip (stored, streamed)", ["jobs", "members", "MiB", "seconds"],
               [[len(ids), len(zf.namelist()), f"{len(r.content) / 2**20:.2f}", f"{wall:.2f}"]])  # fmt: skip
        print(
            f"\nmachine: {os.cpu_count()} CPUs, {os.uname().nodename}; worker -c 1 prefork, OMP_NUM_THREADS=1"
        )
    finally:
        stop_all(procs, env, tmp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
