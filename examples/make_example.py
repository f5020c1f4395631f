"""Generate the bundled example scan: an angle bracket with a pipe, as a LiDAR might see it.

The shape mixes what inspection scans contain and Poisson handles badly: open
plates with a sharp 90-degree fold (an L-angle), a thin open pipe, and free
boundaries everywhere. Deterministic (seed 0); about 240 KB as binary PLY.

Run: ``python examples/make_example.py`` (rewrites ``examples/angle_pipe.ply``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

N_POINTS = 20_000
NOISE = 0.0005  # metres, on a shape about 0.6 m long


def sample_angle_pipe(n: int = N_POINTS, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # areas: two legs of the angle (0.6 x 0.2 each), pipe (2 pi 0.05 x 0.5)
    a_leg = 0.6 * 0.2
    a_pipe = 2 * np.pi * 0.05 * 0.5
    w = np.array([a_leg, a_leg, a_pipe])
    counts = rng.multinomial(n, w / w.sum())
    u = rng.random((counts[0], 2))
    leg1 = np.c_[u[:, 0] * 0.6, u[:, 1] * 0.2, np.zeros(counts[0])]  # horizontal leg
    u = rng.random((counts[1], 2))
    leg2 = np.c_[u[:, 0] * 0.6, np.zeros(counts[1]), u[:, 1] * 0.2]  # vertical leg
    t = rng.random(counts[2]) * 2 * np.pi
    s = rng.random(counts[2]) * 0.5 + 0.05
    pipe = np.c_[s, 0.12 + 0.05 * np.cos(t), 0.12 + 0.05 * np.sin(t)]
    return np.concatenate([leg1, leg2, pipe]) + rng.normal(0, NOISE, (n, 3))


def main() -> None:
    pts = sample_angle_pipe()
    out = Path(__file__).with_name("angle_pipe.ply")
    trimesh.PointCloud(pts.astype(np.float32)).export(out)
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KB, {len(pts)} points)")


if __name__ == "__main__":
    main()
