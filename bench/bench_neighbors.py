"""Neighbour search backends for the point pyramid: Open3D core.nns vs scipy cKDTree.

    python bench/bench_neighbors.py [--repeats 5]

Cloud: the six faces of a box (4:3:2.5) sampled densely and voxelised at the
stage-0 voxel (2.5 cm), box sized so that the faces are fully occupied (about
20 neighbours at r_0, like a depth-fused fragment), cut to 20k and 50k points. Prints the median time of
(a) one stage-0 self query at r_0 with K_0, (b) the whole build_point_pyramid
(all stages, one index per level), (c) partition_points, per backend.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from m23d_infer.config import paper_config
from m23d_infer.preprocess import patches, pyramid


def room_cloud(n_target: int, voxel: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    shape = np.array([4.0, 3.0, 2.5])
    area = 2 * (shape[0] * shape[1] + shape[0] * shape[2] + shape[1] * shape[2])
    size = shape * np.sqrt(1.1 * n_target * voxel**2 / area)  # walls fully occupied at the voxel size
    m = n_target * 20
    p = rng.uniform(0, 1, (m, 3)) * size
    axis = rng.integers(0, 3, m)
    p[np.arange(m), axis] = rng.choice([0.0, 1.0], m) * size[axis]
    v = pyramid.voxel_downsample(p, voxel)
    return v[rng.permutation(len(v))[:n_target]]


def median_ms(fn, repeats):
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1000 * float(np.median(ts))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    cfg = paper_config()
    pc = cfg.points
    r0 = pc.radii()[0]
    print(
        f"{'points':>7} {'backend':>8} {'self r0 ms':>11} {'pyramid ms':>11} {'partition ms':>13}  limits  N_i  mean K0"
    )
    for n in (20_000, 50_000):
        p0 = room_cloud(n, pc.voxel_size)
        limits = pyramid.calibrate_neighbor_limits([p0], pc)
        for backend in ("open3d", "scipy"):
            t_self = median_ms(lambda: pyramid.radius_neighbors(p0, p0, r0, limits[0], backend=backend), args.repeats)
            t_pyr = median_ms(lambda: pyramid.build_point_pyramid(p0, pc, limits, backend=backend), args.repeats)
            pp = pyramid.build_point_pyramid(p0, pc, limits, backend=backend)
            t_part = median_ms(lambda: patches.partition_points(p0, pp.points[-1], cfg.patches), args.repeats)
            k0 = float((pp.neighbors[0] < len(p0)).sum(1).mean())
            print(
                f"{len(p0):>7} {backend:>8} {t_self:>11.1f} {t_pyr:>11.1f} {t_part:>13.1f}  "
                f"{limits} {pp.lengths()} {k0:.1f}"
            )


if __name__ == "__main__":
    main()
