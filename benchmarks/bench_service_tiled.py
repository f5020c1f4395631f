"""A large scan through the service: presigned upload, tiled job, merged mesh, per-tile report.

Builds (or reuses) the procedural bridge LAZ of ``bench_tiling.py`` (default
20 million points), starts the same stack as ``bench_service.py`` (SeaweedFS,
Redis, one CPU Celery worker, the API), uploads the file straight to S3 through
``POST /v1/uploads`` and its presigned part URLs, completes it as a tiled job
(``voxel``), polls until it ends, downloads the merged mesh and the report, and
prints one table for the job and one row per tile. Run:

    .venv/bin/python benchmarks/bench_service_tiled.py [--points 20000000] [--voxel 0.25] [--resolution 96]

The voxel and resolution set how many tiles there are and how long each takes
on CPU; the point of the run is the path (upload, tiling, fan-out, merge) at
full scan size, not the mesh's resolution.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_service import _table, start_stack, stop_all  # noqa: E402
from bench_tiling import build_bridge  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=20_000_000)
    ap.add_argument("--voxel", type=float, default=0.25, help="metres")
    ap.add_argument("--resolution", type=int, default=96, help="grid sites per tile axis")
    ap.add_argument("--cache", type=Path, default=REPO / ".cache" / "bench_tiling")
    ap.add_argument("--timeout-min", type=float, default=60.0)
    args = ap.parse_args()

    scan = args.cache / f"bridge_{args.points}.laz"
    if not scan.exists():
        print(f"building {scan} ...", flush=True)
        print(f"built in {build_bridge(scan, args.points):.1f} s", flush=True)
    size = scan.stat().st_size

    tmp = Path(tempfile.mkdtemp(prefix="geola-bench-tiled-"))
    procs: list = []
    env = None
    try:
        c, env = start_stack(tmp, procs)
        t0 = time.perf_counter()
        up = c.post(
            "/v1/uploads",
            json={
                "filename": scan.name,
                "size": size,
                "resolution": args.resolution,
                "voxel": args.voxel,
                "name": "bench-tiled",
            },
        )
        assert up.status_code == 201, up.text
        up = up.json()
        with open(scan, "rb") as f:
            for p in up["parts"]:
                r = httpx.put(p["url"], content=f.read(up["part_size"]), timeout=600)
                assert r.status_code == 200, r.text
        t_put = time.perf_counter() - t0
        r = c.post(f"/v1/uploads/{up['upload_id']}/complete")
        assert r.status_code == 202, r.text
        t_complete = time.perf_counter() - t0 - t_put
        job_id = up["upload_id"]
        deadline = time.monotonic() + 60 * args.timeout_min
        last = None
        while True:
            job = c.get(f"/v1/jobs/{job_id}").json()
            state = (job["state"], job["stage"], job["counts"].get("tiles_done"))
            if state != last:
                print(f"{time.perf_counter() - t0:7.1f} s  {job['state']:9s} {job['stage']:6s} "
                      f"{job['progress']:5.1f} %  tiles {job['counts'].get('tiles_done', '-')}"
                      f"/{job['counts'].get('tiles_total', '-')}", flush=True)  # fmt: skip
                last = state
            if job["state"] in ("succeeded", "failed", "cancelled"):
                break
            if time.monotonic() > deadline:
                c.post(f"/v1/jobs/{job_id}/cancel")
                raise SystemExit(
                    f"job still {job['state']} after {args.timeout_min} min: cancelled"
                )
            time.sleep(1.0)
        wall = time.perf_counter() - t0
        if job["state"] != "succeeded":
            raise SystemExit(f"job {job['state']}: {job['error']}")
        t = time.perf_counter()
        mesh = c.get(f"/v1/jobs/{job_id}/mesh", params={"redirect": False})
        t_mesh = time.perf_counter() - t
        report = c.get(f"/v1/jobs/{job_id}/report").json()
        tiles = report["tiles"]
        secs = [t["seconds"] for t in tiles]
        tm = job["timings"]
        _table(
            f"Tiled job through the service ({scan.name}, voxel {args.voxel} m, R = "
            f"{args.resolution}, 1 CPU worker, seconds)",
            ["points", "MiB", "PUT parts", "complete (validate)", "tile (fan-out)", "tiles",
             "tile mean", "tile max", "tiles sum", "merge", "submit->done", "faces",
             "open seam edges", "mesh MiB", "download"],
            [[job["counts"].get("points_read", job["input"].get("points")), f"{size / 2**20:.0f}",
              f"{t_put:.1f}", f"{t_complete:.1f}", f"{tm.get('tile', 0):.1f}", len(tiles),
              f"{sum(secs) / len(secs):.1f}", f"{max(secs):.1f}", f"{sum(secs):.1f}",
              f"{tm.get('merge', 0):.1f}", f"{wall:.1f}", job["counts"]["faces"],
              job["counts"]["seam_boundary_edges"], f"{len(mesh.content) / 2**20:.1f}",
              f"{t_mesh:.2f}"]],
        )  # fmt: skip
        _table(
            "Per tile (from GET /v1/jobs/{id}/report)",
            ["tile", "points", "seconds", "attempts", "patch", "udf", "extract", "faces"],
            [[t["name"], t["n_points"], f"{t['seconds']:.1f}", t["attempts"],
              *(f"{(t['report'].get('timings') or {}).get(k, 0):.1f}" for k in ("patch", "udf", "extract")),
              (t["report"].get("counts") or {}).get("faces", 0)] for t in tiles],
        )  # fmt: skip
        print(
            f"\nbench process peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB; "
            f"worker log {tmp / 'worker.log'} (removed at the end)"
        )
    finally:
        stop_all(procs, env, tmp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
