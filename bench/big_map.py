"""Map localisation: real frames registered to a room-scale map with a pose prior 0.5 m and 15 deg off.

    python bench/big_map.py                                    # ../shared/realdata/7scenes-redkitchen
    python bench/big_map.py --sequence DIR --map-every 4 --queries 10 --out bench/results/big_map.json
    options: --map-ply map.ply (also write the map)  --prior-rotation-deg 15  --prior-translation-m 0.5  --seed 0

The map is every ``--map-every``-th depth frame of a 7-Scenes-layout sequence (``frame-XXXXXX.{color.jpg,
depth.png,pose.txt}`` + ``../camera-intrinsics.txt``; poses camera-to-world) fused in the world frame at the
matcher's 2.5 cm fragment voxel: the whole room, in the frame of the sequence's first camera. The queries are
``--queries`` frames spread over the sequence that are *not* in the map. Each is registered with
``Registrar.register(colour, map, K, T_init=prior)``, the prior being the query's true camera-from-world pose
turned by exactly ``--prior-rotation-deg`` about a random axis and its camera centre moved by exactly
``--prior-translation-m`` (seeded per query: :func:`m23d_infer.protocols.perturb_pose`). A pose is right when the
RMSE of the map points in the query's true view (its frustum up to the prior's range) under the found pose against
the true one is below 0.1 m (the RR threshold). Prints one line per query and a summary; ``--out`` writes them
as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DEFAULT_SEQUENCE = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "7scenes-redkitchen" / "seq-01"
FRAGMENT_VOXEL = 0.025  # m, the fragments' voxel (m23d.data.prepare.PrepareConfig.voxel_size)
MAX_DEPTH = 4.0  # m, depth beyond this is not fused (Kinect v1 range)


def _frames(seq: Path) -> list[Path]:
    frames = sorted(seq.glob("frame-*.pose.txt"))
    if not frames:
        raise SystemExit(f"{seq}: no frame-XXXXXX.pose.txt (a 7-Scenes-layout sequence folder)")
    return [f.with_name(f.name.replace(".pose.txt", "")) for f in frames]


def fuse_map(stems: list[Path], K: np.ndarray) -> np.ndarray:
    """(M, 3) float32 world-frame map: the frames' depths fused at FRAGMENT_VOXEL."""
    from m23d.data.prepare import VoxelAccumulator, backproject_image
    from m23d_infer.io.readers import read_depth, read_pose

    acc = VoxelAccumulator(FRAGMENT_VOXEL)
    for stem in stems:
        T = read_pose(f"{stem}.pose.txt")
        pts = backproject_image(read_depth(f"{stem}.depth.png", 1000.0), K, MAX_DEPTH)
        acc.add(pts @ T[:3, :3].T + T[:3, 3])
    return acc.result()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sequence", type=Path, default=DEFAULT_SEQUENCE)
    ap.add_argument("--model", default=None, help="ONNX model (default: the bundled one)")
    ap.add_argument("--map-every", type=int, default=4)
    ap.add_argument("--queries", type=int, default=10)
    ap.add_argument("--prior-rotation-deg", type=float, default=15.0)
    ap.add_argument("--prior-translation-m", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--map-ply", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)

    from m23d_infer import Registrar
    from m23d_infer.io.readers import read_image, read_intrinsics, read_pose, write_cloud_ply
    from m23d_infer.metrics import rmse
    from m23d_infer.prior import frustum_mask, pose_difference, to_frame
    from m23d_infer.protocols import EvalProtocol, invert, perturb_pose

    if not args.sequence.is_dir():
        raise SystemExit(f"{args.sequence}: not found (pass --sequence DIR, a 7-Scenes-layout sequence)")
    K = read_intrinsics(args.sequence.parent / "camera-intrinsics.txt")
    stems = _frames(args.sequence)
    in_map = set(range(0, len(stems), args.map_every))
    others = [i for i in range(len(stems)) if i not in in_map]
    queries = [others[int(j)] for j in np.linspace(0, len(others) - 1, args.queries).round().astype(int)]
    t = time.perf_counter()
    world = fuse_map([stems[i] for i in sorted(in_map)], K)
    extent = (world.max(0) - world.min(0)).tolist()
    print(
        f"map: {len(in_map)} frames fused, {len(world):,} points, {extent[0]:.1f} x {extent[1]:.1f} x "
        f"{extent[2]:.1f} m ({time.perf_counter() - t:.1f} s)"
    )
    if args.map_ply is not None:
        write_cloud_ply(args.map_ply, world)
    registrar = Registrar(model=args.model, num_threads=args.threads)
    m = registrar.config.matching
    draws = EvalProtocol("prior", seed=args.seed)
    rows = []
    for i in queries:
        stem = stems[i]
        T_gt = invert(read_pose(f"{stem}.pose.txt"))  # camera-from-world
        prior = perturb_pose(T_gt, args.prior_rotation_deg, args.prior_translation_m, draws.rng(stem.name))
        image = read_image(f"{stem}.color.jpg")
        t = time.perf_counter()
        reg = registrar.register(image, world, K, T_init=prior)
        seconds = time.perf_counter() - t
        seen = world[frustum_mask(to_frame(T_gt, world), K, image.shape[:2], 0.0, m.prior_max_range)]
        err = rmse(seen, reg.T_cam_from_cloud, T_gt) if reg.pose_found and len(seen) else float("nan")
        deg, metres = pose_difference(reg.T_cam_from_cloud, T_gt) if reg.pose_found else (float("nan"),) * 2
        row = {
            "frame": stem.name,
            "prior_points": reg.prior_points,
            "success": reg.success,
            "reason": reg.reason,
            "inliers": reg.num_inliers,
            "rmse_m": err,
            "right": bool(err < 0.1),
            "rotation_error_deg": deg,
            "centre_error_m": metres,
            "seconds": seconds,
        }
        rows.append(row)
        print(
            f"{stem.name}: crop {reg.prior_points} pts, success {reg.success}, {reg.num_inliers} inliers, "
            f"RMSE {err:.3f} m, {deg:.1f} deg / {metres:.2f} m off, {seconds:.2f} s"
            + ("" if reg.success else f" ({reg.reason})")
        )
    right = sum(r["right"] for r in rows)
    accepted = sum(r["success"] for r in rows)
    wrong = sum(r["success"] and not r["right"] for r in rows)
    summary = {
        "sequence": str(args.sequence),
        "map_frames": len(in_map),
        "map_points": len(world),
        "map_extent_m": extent,
        "prior": {"rotation_deg": args.prior_rotation_deg, "translation_m": args.prior_translation_m},
        "queries": len(rows),
        "right": right,
        "accepted": accepted,
        "accepted_wrong": wrong,
        "median_seconds": float(np.median([r["seconds"] for r in rows])),
    }
    print(
        f"{right} of {len(rows)} right (RR {100 * right / len(rows):.1f} %), {accepted} accepted, {wrong} of them "
        f"wrong; median {summary['median_seconds']:.2f} s per query"
    )
    if args.out is not None:
        args.out.write_text(json.dumps({"summary": summary, "queries": rows}, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
