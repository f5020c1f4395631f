"""Service figures on this machine: upload throughput, job latency, cancel latency, bulk zip,
status-poll latency under 200 concurrent pollers, the API's peak memory on hostile uploads.

Starts its own stack (SeaweedFS on free ports, Redis DB 14 with its own key
prefix, one CPU Celery worker, the API) exactly as the tests do, prints one
table per figure and stops everything. Run:

    .venv/bin/python benchmarks/bench_service.py [--upload-mib 64] [--resolution 64]
    .venv/bin/python benchmarks/bench_service.py --only polls,memory   # the issue-16 figures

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
        "GEOLA_RATE_LIMIT_RPS": "0",  # one tenant, 200 pollers: measure latency, not 429s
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


def _percentiles(values: list[float]) -> list[str]:
    a = np.sort(np.asarray(values)) * 1000
    return [f"{np.percentile(a, q):.1f}" for q in (50, 95, 99)] + [f"{a[-1]:.1f}"]


def poll_latency(c: httpx.Client, *, pollers: int, seconds: float, interval: float) -> list:
    """``pollers`` clients each GET /v1/jobs/{id} every ``interval`` s for ``seconds`` while a
    resolution-256 job computes; returns one table row (ms).

    The pollers are keep-alive HTTP/1.1 connections driven by plain asyncio streams,
    not httpx: 200 httpx clients in one process spend more CPU than the API answering
    them, and a starved client inflates the latency it measures."""
    import asyncio

    data = (SCANS / "laspy_autzen_trim.laz").read_bytes()
    job_id = c.post("/v1/jobs", files={"file": ("a.laz", data)}, data={"resolution": "256"}).json()[
        "id"
    ]
    _wait(c, job_id, ("running",), poll=0.05)
    host, port = c.base_url.host, c.base_url.port
    request = (
        f"GET /v1/jobs/{job_id} HTTP/1.1\r\nHost: {host}:{port}\r\n"
        f"X-API-Key: {c.headers['X-API-Key']}\r\n\r\n"
    ).encode()
    lat: list[float] = []
    errors: list[str] = []
    states: set[str] = set()

    async def get(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> tuple[int, bytes]:
        writer.write(request)
        head = await reader.readuntil(b"\r\n\r\n")
        status = int(head.split(b" ", 2)[1])
        length = next(
            int(line.split(b":", 1)[1])
            for line in head.split(b"\r\n")
            if line.lower().startswith(b"content-length:")
        )
        return status, await reader.readexactly(length)

    async def poller(offset: float) -> None:
        await asyncio.sleep(offset)
        reader, writer = await asyncio.open_connection(host, port)
        end = time.perf_counter() + seconds
        try:
            while time.perf_counter() < end:
                t = time.perf_counter()
                try:
                    status, body = await asyncio.wait_for(get(reader, writer), 30)
                    lat.append(time.perf_counter() - t)
                    if status != 200:
                        errors.append(str(status))  # 429s would mean the rate limit is on
                    else:
                        states.add(json.loads(body)["state"])
                except (OSError, asyncio.IncompleteReadError, TimeoutError) as exc:
                    errors.append(type(exc).__name__)
                    writer.close()
                    reader, writer = await asyncio.open_connection(host, port)
                await asyncio.sleep(max(0.0, interval - (time.perf_counter() - t)))
        finally:
            writer.close()

    async def run() -> None:
        await asyncio.gather(*(poller(interval * i / pollers) for i in range(pollers)))

    asyncio.run(run())
    c.post(f"/v1/jobs/{job_id}/cancel")
    return [pollers, f"{interval:g}", len(lat), len(errors), ",".join(sorted(states)),
            *_percentiles(lat)]  # fmt: skip


def _vm_hwm_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _big_npy(path: Path, gib: float) -> int:
    """A synthetic NPY cloud of about ``gib`` GiB, written in chunks (little memory here)."""
    n = int(gib * 1024**3) // 24
    with open(path, "wb") as f:
        np.lib.format.write_array_header_2_0(
            f, {"descr": "<f8", "fortran_order": False, "shape": (n, 3)}
        )
        rng = np.random.default_rng(0)
        step = 4_000_000
        for i in range(0, n, step):
            f.write((rng.random((min(step, n - i), 3)) * 100).tobytes())
    return path.stat().st_size


def api_memory(c: httpx.Client, api_pid: int, tmp: Path, *, gib: float) -> list[list]:
    """The API's peak RSS (VmHWM) after a ``gib`` GiB NPY upload and after forged-count LAS."""
    sys.path.insert(0, str(REPO / "tests" / "service"))
    from test_validation import _forged_las

    rows = [
        ["start (after start-up and the sections before)", "", "", f"{_vm_hwm_mib(api_pid):.0f}"]
    ]
    big = tmp / "huge.npy"
    size = _big_npy(big, gib)
    with open(big, "rb") as f:
        t = time.perf_counter()
        r = c.post("/v1/jobs", files={"file": ("huge.npy", f)}, data={"resolution": "16"})
        wall = time.perf_counter() - t
    if r.status_code == 202:
        c.post(f"/v1/jobs/{r.json()['id']}/cancel")
    big.unlink()
    rows.append([f"POST {size / 2**30:.2f} GiB NPY", r.status_code, f"{wall:.1f}",
                 f"{_vm_hwm_mib(api_pid):.0f}"])  # fmt: skip
    for count in (150_000_000, 2**32 - 1):
        p = _forged_las(tmp, count)
        t = time.perf_counter()
        r = c.post("/v1/jobs", files={"file": ("forged.las", p.read_bytes())})
        rows.append([f"POST LAS claiming {count:,} points ({p.stat().st_size} B)", r.status_code,
                     f"{time.perf_counter() - t:.2f}", f"{_vm_hwm_mib(api_pid):.0f}"])  # fmt: skip
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--upload-mib", type=int, default=64, help="size of the synthetic NPY upload")
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pollers", type=int, default=200)
    ap.add_argument("--poll-seconds", type=float, default=15.0)
    ap.add_argument("--poll-interval", type=float, default=1.0, help="s between one poller's GETs")
    ap.add_argument("--big-gib", type=float, default=2.0, help="size of the large upload")
    ap.add_argument(
        "--only", default="", help="comma list of sections: uploads,jobs,cancel,zip,polls,memory"
    )
    args = ap.parse_args()
    only = set(filter(None, args.only.split(",")))
    want = lambda name: not only or name in only  # noqa: E731

    tmp = Path(tempfile.mkdtemp(prefix="geola-bench-"))
    procs: list = []
    env = None
    try:
        c, env = start_stack(tmp, procs)

        if want("uploads"):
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
                        httpx.put(
                            p["url"], content=f.read(up_r["part_size"]), timeout=600
                        ).status_code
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

        if want("jobs"):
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

        if want("cancel"):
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

        if want("zip"):
            # 5. bulk zip of the finished jobs
            ids = [
                j["id"]
                for j in c.get("/v1/jobs", params={"state": "succeeded", "limit": 200}).json()[
                    "items"
                ]
            ]
            t = time.perf_counter()
            r = c.post("/v1/downloads", json={"ids": ids, "formats": ["ply"]})
            wall = time.perf_counter() - t
            zf = zipfile.ZipFile(io.BytesIO(r.content))
            assert zf.testzip() is None
            _table("Bulk zip (stored, streamed)", ["jobs", "members", "MiB", "seconds"],
                   [[len(ids), len(zf.namelist()), f"{len(r.content) / 2**20:.2f}", f"{wall:.2f}"]])  # fmt: skip
        if want("polls"):
            rows = [poll_latency(c, pollers=args.pollers, seconds=args.poll_seconds,
                                 interval=args.poll_interval)]  # fmt: skip
            _table(f"Status polls while a resolution-256 job computes (ms; {args.pollers} pollers, "
                   f"each one GET per interval; worker at nice {env.get('GEOLA_WORKER_NICE', 10)})",
                   ["pollers", "interval s", "GETs", "errors", "states", "p50", "p95", "p99", "max"],
                   rows)  # fmt: skip
        if want("memory"):
            rows = api_memory(c, procs[-1].pid, tmp, gib=args.big_gib)
            _table("API peak memory (VmHWM of the uvicorn process, MiB, cumulative)",
                   ["upload", "status", "seconds", "VmHWM MiB"], rows)  # fmt: skip
        print(f"load average at the end: {os.getloadavg()}")
        print(
            f"\nmachine: {os.cpu_count()} CPUs, {os.uname().nodename}; worker -c 1 prefork, OMP_NUM_THREADS=1"
        )
    finally:
        stop_all(procs, env, tmp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
