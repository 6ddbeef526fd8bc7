"""PnP + RANSAC variants on synthetic correspondences (the measurement behind MatchingConfig.pnp_method).

    python bench/bench_pnp.py [--trials 10] [--n 2000] [--iterations N] [--methods usac_magsac,p3p,...]

Scene: 640x480 camera, K fx=fy=525; points 1.5-6 m in front of a random pose;
inliers = projections + 1 px Gaussian noise, outliers = random pixels paired
with random points. Every method runs through ``solve_pnp`` (RANSAC + LM
refinement on inliers) with the config's threshold (8 px), 50,000 iterations
and confidence 0.99999. A trial fails when success is False or the rotation
error > 1 deg or the translation error > 5 cm. Prints failures/trials, median
ms and median rotation / translation error of the successes.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from m23d_infer.config import MatchingConfig
from m23d_infer.postprocess.pnp import PNP_METHODS, solve_pnp

K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def synthetic(n, outlier_ratio, rng, noise_px=1.0, hw=(480, 640)):
    """(pixels (n,2), points (n,3), R, t, is_inlier (n,)) for a random pose."""
    h, w = hw
    R, t = random_rotation(rng), rng.uniform(-1, 1, 3)
    uv = rng.uniform([0, 0], [w - 1, h - 1], (n, 2))
    z = rng.uniform(1.5, 6.0, n)
    cam = np.concatenate([(uv - K[:2, 2]) / K[[0, 1], [0, 1]] * z[:, None], z[:, None]], axis=1)
    pts = (cam - t) @ R  # R^T (x - t)
    pix = uv + rng.normal(scale=noise_px, size=(n, 2))
    out = rng.random(n) < outlier_ratio
    pix[out] = rng.uniform([0, 0], [w - 1, h - 1], (out.sum(), 2))
    return pix, pts, R, t, ~out


def pose_errors(R, t, R_gt, t_gt):
    c = np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1, 1)
    return float(np.degrees(np.arccos(c))), float(np.linalg.norm(t - t_gt))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--ratios", default="0.7,0.8,0.9")
    ap.add_argument("--iterations", type=int, default=None, help="override MatchingConfig.pnp_iterations")
    ap.add_argument("--methods", default="usac_magsac,usac_default,usac_accurate,p3p,ap3p,epnp,iterative,sqpnp")
    args = ap.parse_args()
    cfg = MatchingConfig()
    if args.iterations:
        cfg = MatchingConfig(pnp_iterations=args.iterations)
    ratios = [float(r) for r in args.ratios.split(",")]
    methods = [m for m in args.methods.split(",") if m in PNP_METHODS]
    print(
        f"n={args.n}, trials={args.trials}, thr={cfg.pnp_reprojection_px}px, iters={cfg.pnp_iterations}, "
        f"conf={cfg.pnp_confidence}"
    )
    head = "".join(f" | {int(r * 100)}% out: fail  ms  rot° ".ljust(33) for r in ratios)
    print(f"{'method':<14}{head}")
    for m in methods:
        row = f"{m:<14}"
        for r in ratios:
            rng = np.random.default_rng(1234)
            fails, ms, re_, te = 0, [], [], []
            for _ in range(args.trials):
                pix, pts, R, t, _ = synthetic(args.n, r, rng)
                t0 = time.perf_counter()
                res = solve_pnp(pix, pts, K, None, cfg, seed=0, method=m)
                ms.append(1000 * (time.perf_counter() - t0))
                er, et = pose_errors(res.R, res.t, R, t)
                if not res.success or er > 1.0 or et > 0.05:
                    fails += 1
                else:
                    re_.append(er)
                    te.append(et)
            rot = f"{np.median(re_):.3f}" if re_ else "-"
            row += f" | {fails:>2}/{args.trials} {np.median(ms):>8.1f} {rot:>7}".ljust(33)
        print(row, flush=True)


if __name__ == "__main__":
    main()
