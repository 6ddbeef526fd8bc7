"""Which pinhole camera took 7-Scenes' colour images? Photo-consistency of RedKitchen's colour frames.

    python bench/kitchen_color_camera.py --raw ../shared/realdata/7scenes-redkitchen \
        --out bench/results/kitchen_color_camera.json

7-Scenes ships one K (fx = fy = 585, cx = 320, cy = 240), the depth camera's, and says its colour and depth cameras
are not calibrated to each other. This measures the colour camera: for pairs of frames ``--gap`` frames apart, the
points of the first frame's depth (back-projected with the depth K, moved by the two ground-truth poses) are looked
up in both colour images under a candidate colour camera (fx = fy = f, cx, cy; the same pose as the depth camera),
and the cost is 1 - the correlation of the two grey values, averaged over the pairs. The right colour camera puts
each point on the same surface in both photos, so it has the lowest cost. Only the frames of the first
``--frames`` (default: RedKitchen's training part, the frames ``m23d data real`` puts in ``train``) are read.

The record holds every candidate's cost and the best one; ``m23d.data.realdata.RealDataConfig.kitchen_color_camera``
is set from it (its focal; the principal point stays at the image centre: see docs/DATA.md).
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

from m23d_infer.dataset import DEPTH_SCALE, read_color
from m23d_infer.io.readers import read_depth, read_intrinsics
from m23d_infer.metrics import backproject_pixels
from m23d_infer.postprocess.photometric import _sample


def grey(path: Path) -> np.ndarray:
    """(H, W) float32 grey values of a colour image."""
    return (read_color(path).astype(np.float64) @ np.array([0.299, 0.587, 0.114])).astype(np.float32)


def frame_pairs(stems: list[Path], gap: int, step: int, points: int, K_depth: np.ndarray, seed: int = 0) -> list:
    """(points of frame a in camera a (N, 3) m, the same in camera b, grey a, grey b) per pair (a, a + gap) of
    ``stems`` (``.../frame-XXXXXX``, in time order; poses camera-to-world)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(0, len(stems) - gap, step):
        sa, sb = stems[i], stems[i + gap]
        depth = read_depth(f"{sa}.depth.png", DEPTH_SCALE)
        v, u = np.nonzero(depth > 0)
        pick = rng.choice(len(u), min(points, len(u)), replace=False)
        X = backproject_pixels(np.stack([u[pick], v[pick]], 1), depth[v[pick], u[pick]], K_depth)
        T = np.linalg.inv(np.loadtxt(f"{sb}.pose.txt")) @ np.loadtxt(f"{sa}.pose.txt")
        out.append((X, X @ T[:3, :3].T + T[:3, 3], grey(Path(f"{sa}.color.jpg")), grey(Path(f"{sb}.color.jpg"))))
    return out


def consistency_cost(pairs, f: float, cx: float, cy: float) -> float:
    """Mean over the pairs of 1 - corr(grey a, grey b) at the points' projections under the camera (f, cx, cy)."""
    costs = []
    for Xa, Xb, ga, gb in pairs:
        ua, ub = (np.stack([f * X[:, 0] / X[:, 2] + cx, f * X[:, 1] / X[:, 2] + cy], 1) for X in (Xa, Xb))
        h, w = ga.shape
        ok = np.all((ua >= 0) & (ua <= [w - 1, h - 1]) & (ub >= 0) & (ub <= [w - 1, h - 1]), axis=1)
        (A,), (B,) = _sample([ga], ua[ok]), _sample([gb], ub[ok])
        costs.append(1.0 - float(np.corrcoef(A, B)[0, 1]))
    return float(np.mean(costs))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--raw", default="../shared/realdata/7scenes-redkitchen", help="the 7-Scenes RedKitchen folder")
    p.add_argument("--frames", type=int, default=None, help="frames read (default: the training part's)")
    p.add_argument("--gap", type=int, default=5, help="frames between the two of a pair (stored frames)")
    p.add_argument("--step", type=int, default=12, help="frames between pairs")
    p.add_argument("--points", type=int, default=20000, help="depth points per pair")
    p.add_argument("--focal", default="505,515,520,525,530,535,545,565,585", help="candidate fx = fy")
    p.add_argument("--cx", default="305,310,315,320,325", help="candidate cx")
    p.add_argument("--cy", default="230,235,240,245", help="candidate cy")
    p.add_argument("--out", default=None, help="JSON record")
    a = p.parse_args(argv)
    from m23d.data.realdata import RealDataConfig, _kitchen_frames, kitchen_layout

    raw = Path(a.raw)
    K_depth = read_intrinsics(raw / "camera-intrinsics.txt")
    stored = _kitchen_frames(raw)
    n = a.frames if a.frames is not None else kitchen_layout(len(stored), RealDataConfig())[0]
    stems = [raw / "seq-01" / f"frame-{fr:06d}" for fr in stored[:n]]
    pairs = frame_pairs(stems, a.gap, a.step, a.points, K_depth)
    rows = []
    depth_k = (float(K_depth[0, 0]), float(K_depth[0, 2]), float(K_depth[1, 2]))
    candidates = list(itertools.product(*(map(float, s.split(",")) for s in (a.focal, a.cx, a.cy))))
    for f, cx, cy in [depth_k, *candidates]:
        rows.append({"f": f, "cx": cx, "cy": cy, "cost": round(consistency_cost(pairs, f, cx, cy), 5)})
    best = min(rows[1:], key=lambda r: r["cost"])
    by_focal = {}
    for r in rows[1:]:
        if r["f"] not in by_focal or r["cost"] < by_focal[r["f"]]["cost"]:
            by_focal[r["f"]] = r
    print(f"{len(pairs)} frame pairs, {a.gap} stored frames apart, of the first {n}")
    print(f"depth camera's K (f {depth_k[0]:g}, c {depth_k[1]:g}, {depth_k[2]:g}): cost {rows[0]['cost']:.4f}")
    for f, r in sorted(by_focal.items()):
        print(f"f {f:g}: best cost {r['cost']:.4f} at c {r['cx']:g}, {r['cy']:g}")
    print(f"best: f {best['f']:g}, c {best['cx']:g}, {best['cy']:g}, cost {best['cost']:.4f}")
    if a.out:
        record = {"raw": str(raw), "frames": n, "gap": a.gap, "step": a.step, "pairs": len(pairs)}
        record.update({"points": a.points, "depth_camera": rows[0], "best": best, "candidates": rows[1:]})
        Path(a.out).write_text(json.dumps(record, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
