"""Tiled reconstruction of a large scan: tiler time and memory, per-tile time,
worker memory, and throughput with 1 and 2 worker processes.

The scan is a procedural bridge (deck slab, four I-girders, eight pier columns
with caps, railings with posts), sampled uniformly by area with 4 mm Gaussian
noise and 0.05 % outliers, georeferenced (UTM-like offsets), written as LAZ in
1M-point chunks to ``.cache/bench_tiling/`` (git-ignored) on the first run.

    .venv/bin/python benchmarks/bench_tiling.py                  # 20M points, 2 cm, R 256
    .venv/bin/python benchmarks/bench_tiling.py --points 2000000 --recon-tiles 2   # quick

The tiler runs on the whole scan (and on a quarter of it, to show that its
peak memory does not grow with the scan); the reconstruction runs on the
``--recon-tiles`` most populated tiles of the same plan, once with one worker
process and once with two, in the same run. Peak RSS is each process's own
``ru_maxrss``. Timings on a shared machine are noisy: compare the two worker
counts as a ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CACHE = REPO / ".cache" / "bench_tiling"
GEOREF = np.array([512_000.0, 6_100_000.0, 50.0])
MB = 1024.0  # ru_maxrss is in KiB on Linux


# ---------------------------------------------------------------- the bridge


def _rect(o, u, v):
    return ("rect", np.asarray(o, float), np.asarray(u, float), np.asarray(v, float))


def _cyl(c, axis, h, r):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    return ("cyl", np.asarray(c, float), a * h, float(r))


def bridge_primitives() -> list[tuple]:
    """Surfaces of a 60 m x 10 m two-lane girder bridge (local metres, z up)."""
    p: list[tuple] = []
    L, W = 60.0, 10.0
    z0, z1 = 8.0, 8.4  # deck slab
    p += [
        _rect([0, -W / 2, z1], [L, 0, 0], [0, W, 0]),
        _rect([0, -W / 2, z0], [L, 0, 0], [0, W, 0]),
    ]
    p += [_rect([0, y, z0], [L, 0, 0], [0, 0, z1 - z0]) for y in (-W / 2, W / 2)]
    p += [_rect([x, -W / 2, z0], [0, W, 0], [0, 0, z1 - z0]) for x in (0.0, L)]
    for yg in (-3.6, -1.2, 1.2, 3.6):  # I-girders: web faces and bottom flange
        p += [_rect([0, yg + s, 6.6], [L, 0, 0], [0, 0, z0 - 6.6]) for s in (-0.01, 0.01)]
        p += [_rect([0, yg - 0.25, 6.6], [L, 0, 0], [0, 0.5, 0])]
        p += [_rect([0, yg - 0.25, 6.64], [L, 0, 0], [0, 0.5, 0])]
        p += [_rect([0, yg + s, 6.6], [L, 0, 0], [0, 0, 0.04]) for s in (-0.25, 0.25)]
    for px in (12.0, 24.0, 36.0, 48.0):  # piers: two columns and a cap beam
        p += [_cyl([px, y, 0.0], [0, 0, 1], 6.0, 0.6) for y in (-3.0, 3.0)]
        p += [_rect([px - 0.7, -4.5, 6.0], [1.4, 0, 0], [0, 9.0, 0])]
        p += [_rect([px + s, -4.5, 6.0], [0, 9.0, 0], [0, 0, 0.6]) for s in (-0.7, 0.7)]
        p += [_rect([px - 0.7, y, 6.0], [1.4, 0, 0], [0, 0, 0.6]) for y in (-4.5, 4.5)]
    for y in (-4.85, 4.85):  # railings: posts every 2 m, top and middle rails
        p += [_cyl([x, y, z1], [0, 0, 1], 1.1, 0.04) for x in np.arange(0.0, L + 0.1, 2.0)]
        p += [_cyl([0, y, z], [1, 0, 0], L, r) for z, r in ((9.5, 0.05), (9.0, 0.03))]
    return p


def _area(prim) -> float:
    if prim[0] == "rect":
        return float(np.linalg.norm(np.cross(prim[2], prim[3])))
    _, _, h, r = prim
    return float(2 * np.pi * r * np.linalg.norm(h))


def _sample(prim, n: int, rng: np.random.Generator) -> np.ndarray:
    if prim[0] == "rect":
        _, o, u, v = prim
        ab = rng.random((n, 2))
        return o + ab[:, :1] * u + ab[:, 1:] * v
    _, c, h, r = prim
    a = h / np.linalg.norm(h)
    e1 = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    t = rng.random(n)[:, None]
    th = rng.uniform(0, 2 * np.pi, n)[:, None]
    return c + t * h + r * (np.cos(th) * e1 + np.sin(th) * e2)


def build_bridge(path: Path, n_points: int, *, seed: int = 0, chunk: int = 1_000_000) -> float:
    """Write the bridge scan as LAZ chunk by chunk; returns seconds."""
    import laspy

    t0 = time.perf_counter()
    prims = bridge_primitives()
    areas = np.array([_area(p) for p in prims])
    prob = areas / areas.sum()
    rng = np.random.default_rng(seed)
    header = laspy.LasHeader(point_format=0, version="1.2")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = GEOREF
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.laz")
    lo, hi = np.array([-1.0, -6.0, -1.0]), np.array([61.0, 6.0, 10.5])
    with laspy.open(tmp, mode="w", header=header) as writer:
        left = n_points
        while left > 0:
            n = min(chunk, left)
            counts = rng.multinomial(n, prob)
            pts = np.concatenate(
                [_sample(p, c, rng) for p, c in zip(prims, counts, strict=True) if c]
            )
            pts += rng.normal(scale=0.004, size=pts.shape)
            out = rng.random(n) < 5e-4
            pts[out] = rng.uniform(lo, hi, size=(int(out.sum()), 3))
            pts = pts[rng.permutation(n)] + GEOREF
            rec = laspy.ScaleAwarePointRecord.zeros(n, header=header)
            rec.x, rec.y, rec.z = pts[:, 0], pts[:, 1], pts[:, 2]
            writer.write_points(rec)
            left -= n
    os.replace(tmp, path)
    return time.perf_counter() - t0


# ------------------------------------------------------------- measured jobs


def _tiler_job(src: str, out: str, voxel: float, resolution: int) -> dict:
    from pipeline.config import ReconstructConfig
    from pipeline.tiling import tile_scan

    t0 = time.perf_counter()
    m = tile_scan(src, out, voxel=voxel, config=ReconstructConfig.from_flat(resolution=resolution))
    return {
        "seconds": time.perf_counter() - t0,
        "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / MB,
        "tiles": len(m.tiles),
        "n_read": m.n_read,
        "tile_points": sum(e.n_points for e in m.tiles),
        "timings": m.timings,
        "shape": list(m.plan.shape),
        "core_m": m.plan.core_size,
    }


def _tile_job(tiles_dir: str, name: str, out_dir: str, resolution: int, device: str) -> dict:
    from pipeline.config import ReconstructConfig
    from pipeline.tiling.run import PipelineTile, reconstruct_tile

    recon = PipelineTile(ReconstructConfig.from_flat(resolution=resolution, device=device))
    r = reconstruct_tile(tiles_dir, name, reconstructor=recon, out_dir=out_dir)
    return {
        "name": name,
        "n_points": r.n_points,
        "seconds": r.seconds,
        "faces": r.report.get("counts", {}).get("faces", 0),
        "empty": r.report.get("empty"),
        "timings": r.report.get("timings", {}),
        "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / MB,
    }


def connected_subset(man, k: int) -> list[str]:
    """k face-adjacent tiles: start at the most populated, keep adding the most
    populated face neighbour of the set (so the merge has real seams)."""
    by_index = {tuple(e.index): e for e in man.tiles}
    start = max(man.tiles, key=lambda e: e.n_points)
    chosen = [tuple(start.index)]
    while len(chosen) < k:
        cand = {}
        for c in chosen:
            for ax in range(3):
                for d in (-1, 1):
                    n = list(c)
                    n[ax] += d
                    n = tuple(n)
                    if n in by_index and n not in chosen:
                        cand[n] = by_index[n].n_points
        if not cand:
            break
        chosen.append(max(cand, key=cand.get))
    return [by_index[c].name for c in chosen]


def open_inner_seams(man, merged, names: list[str]) -> tuple[int, int]:
    """Open edges (and seam vertices) on core faces between two reconstructed tiles."""
    from pipeline.tiling.merge import _seam_planes, boundary_edges

    plan = man.plan
    done = {tuple(man.entry(n).index) for n in names}
    v = merged.vertices - plan.offset
    shape = np.asarray(plan.shape)

    def between(points):
        planes = _seam_planes(plan, points, 1e-6 * plan.voxel)
        n_k = planes.shape[1] // 3
        ok = np.zeros(len(points), bool)
        cell = np.clip(np.floor(points / plan.core_size), 0, shape - 1).astype(int)
        for ax in range(3):
            for kk in range(1, n_k):
                on = np.flatnonzero(planes[:, ax * n_k + kk])
                if len(on) == 0:
                    continue
                lo, hi = cell[on].copy(), cell[on].copy()
                lo[:, ax], hi[:, ax] = kk - 1, kk
                both = [tuple(x) in done and tuple(y) in done for x, y in zip(lo, hi, strict=True)]
                ok[on] |= np.array(both)
        return ok

    be = boundary_edges(merged.faces)
    on_edges = between(v[be[:, 0]]) & between(v[be[:, 1]])
    return int(on_edges.sum()), int(between(v).sum())


def _init(threads: int) -> None:
    from pipeline.tiling.run import _pool_init

    _pool_init(threads)


def run_tiles(
    tiles_dir: Path, names: list[str], workers: int, resolution: int, device: str, out_dir: Path
) -> dict:
    threads = max(1, (os.cpu_count() or 1) // workers)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(
        workers, mp_context=get_context("spawn"), initializer=_init, initargs=(threads,)
    ) as pool:
        futs = [
            pool.submit(_tile_job, str(tiles_dir), n, str(out_dir), resolution, device)
            for n in names
        ]
        res = [f.result() for f in futs]
    wall = time.perf_counter() - t0
    return {"workers": workers, "threads": threads, "wall": wall, "tiles": res}


# ------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=20_000_000)
    ap.add_argument("--voxel", type=float, default=0.02)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--recon-tiles", type=int, default=4)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--skip-recon", action="store_true")
    ap.add_argument("--tiles", type=Path, help="reuse this tiler output (skips the tiler part)")
    ap.add_argument("--order", default="1,2", help="worker counts to run, in this order")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    a = ap.parse_args(argv)

    ctx = get_context("spawn")
    scan = CACHE / f"bridge_{a.points}.laz"
    if not scan.exists():
        s = build_bridge(scan, a.points)
        print(f"built {scan.relative_to(REPO)}: {a.points:,} points in {s:.1f} s")
    quarter = CACHE / f"bridge_{a.points // 4}.laz"
    if not quarter.exists():
        build_bridge(quarter, a.points // 4, seed=1)
    figures: dict = {
        "scan": str(scan.relative_to(REPO)),
        "points": a.points,
        "voxel": a.voxel,
        "resolution": a.resolution,
        "cpu_count": os.cpu_count(),
    }

    run_dir = CACHE / f"run_{os.getpid()}"
    tiles_dir = a.tiles if a.tiles is not None else run_dir / "full"
    if a.tiles is None:
        print(
            f"\n## Tiler (streaming, LAZ chunks of 1M) - voxel {a.voxel} m, resolution {a.resolution}"
        )
        print("| scan | points | size MB | tiles | tile points | time s | Mpts/s | peak RSS MB |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        for path, tag in ((quarter, "quarter"), (scan, "full")):
            with ProcessPoolExecutor(1, mp_context=ctx) as pool:
                r = pool.submit(
                    _tiler_job, str(path), str(run_dir / tag), a.voxel, a.resolution
                ).result()
            figures[f"tiler_{tag}"] = r
            print(
                f"| {path.name} | {r['n_read']:,} | {path.stat().st_size / 2**20:.0f} | "
                f"{r['tiles']} | {r['tile_points']:,} | {r['seconds']:.1f} | "
                f"{r['n_read'] / r['seconds'] / 1e6:.2f} | {r['rss_mb']:.0f} |"
            )
        full = figures["tiler_full"]
        print(
            f"\nplan: {full['shape']} tiles of core {full['core_m']:.2f} m; tiler steps (s): "
            + ", ".join(f"{k} {v:.1f}" for k, v in full["timings"].items())
        )

    if not a.skip_recon:
        from pipeline.tiling.tiler import TileManifest

        man = TileManifest.load(tiles_dir)
        if man.sigma_percentiles is None:  # what the local run and the fan-out do after tiling
            from pipeline.config import ReconstructConfig
            from pipeline.tiling.schedule import share_scan_schedule

            figures["schedule_s"] = share_scan_schedule(
                man, ReconstructConfig.from_flat(resolution=a.resolution, device=a.device)
            )
            print(f"\nscan-wide radius schedule from 4 sample tiles: {figures['schedule_s']:.1f} s")
        names = connected_subset(man, a.recon_tiles)
        print(
            f"\n## Reconstruction of {len(names)} neighbouring tiles (of {len(man.tiles)}; "
            f"grown from the most populated), resolution {a.resolution}"
        )
        print(
            "| workers | threads each | wall s | s per tile (mean) | tiles/h | Mpts/h | "
            "worker peak RSS MB |"
        )
        print("|---:|---:|---:|---:|---:|---:|---:|")
        runs = []
        for w in (int(x) for x in a.order.split(",")):
            r = run_tiles(man.directory, names, w, a.resolution, a.device, run_dir / f"meshes_w{w}")
            runs.append(r)
            pts = sum(t["n_points"] for t in r["tiles"])
            per = np.mean([t["seconds"] for t in r["tiles"]])
            print(
                f"| {w} | {r['threads']} | {r['wall']:.1f} | {per:.1f} | "
                f"{3600 * len(names) / r['wall']:.1f} | {3600 * pts / r['wall'] / 1e6:.1f} | "
                f"{max(t['rss_mb'] for t in r['tiles']):.0f} |"
            )
        figures["recon"] = runs
        ref = next((r for r in runs if r["workers"] == 1), runs[0])
        print(f"\nper tile ({ref['workers']} worker(s)):")
        print("| tile | points | s | patch | udf | extract | faces |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for t in ref["tiles"]:
            tm = t["timings"]
            print(
                f"| {t['name']} | {t['n_points']:,} | {t['seconds']:.1f} | "
                f"{tm.get('patch', 0):.1f} | {tm.get('udf', 0):.1f} | "
                f"{tm.get('extract', 0):.1f} | {t['faces']:,} |"
                + (f" empty: {t['empty']}" if t["empty"] else "")
            )
        from pipeline.tiling.run import TileResult, merge_tile_results

        t0 = time.perf_counter()
        res = [
            TileResult(
                t["name"],
                t["n_points"],
                t["seconds"],
                1,
                run_dir / f"meshes_w{ref['workers']}" / f"{t['name']}.mesh.npz",
            )
            for t in ref["tiles"]
        ]
        merged = merge_tile_results(man, res)
        ms = time.perf_counter() - t0
        figures["merge"] = {
            "seconds": ms,
            **{k: v for k, v in merged.info.items() if k != "faces_kept"},
        }
        inner, seam_v = open_inner_seams(man, merged, names)
        figures["merge"]["open_inner_seam_edges"] = inner
        print(
            f"\nmerge of those tiles: {ms:.1f} s, {len(merged.faces):,} faces; open edges on "
            f"seams between two reconstructed tiles: {inner} (seam vertices there: {seam_v})"
        )
        per_tile = np.mean([t["seconds"] for t in ref["tiles"]])
        est = len(man.tiles) * per_tile
        print(
            f"\nwhole scan estimate at {ref['workers']} worker(s): {len(man.tiles)} tiles x "
            f"{per_tile:.0f} s = {est / 3600:.1f} h plus the tiler; the most populated "
            "tiles were measured, so this is an upper estimate"
        )
    if a.json:
        a.json.write_text(json.dumps(figures, indent=1, default=str))
    import shutil

    shutil.rmtree(run_dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
