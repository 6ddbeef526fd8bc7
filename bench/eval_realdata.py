"""Register the real TUM RGB-D frame in ../shared/realdata/tum-frame against its own depth,
moved by several random rigid transforms, and print IR / RMSE / RRE / RTE per transform.

    python bench/eval_realdata.py --model model.onnx [--transforms 5] [--seed 0]

Exits with status FRAME_MISSING when the frame's color.png or depth.png is not there (e.g. without ../shared).

The cloud is the frame's depth back-projected with the PrimeSense intrinsics (fx = fy = 525,
cx = 319.5, cy = 239.5; depth 5000 units per metre), voxelised at the model's voxel size, then
moved by T_rand (rotation up to --max-angle degrees about a random axis, translation up to
--max-shift metres); the ground truth T_cam_from_cloud is T_rand^-1.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from m23d.data.prepare import backproject_image
from m23d_infer import Registrar
from m23d_infer.io.readers import read_depth, read_image
from m23d_infer.metrics import pair_metrics
from m23d_infer.preprocess.pyramid import voxel_downsample

TUM = Path(__file__).resolve().parents[1].parent / "shared" / "realdata" / "tum-frame"
K_TUM = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
TUM_DEPTH_SCALE = 5000.0
FRAME_MISSING = 3  # exit status: no frame to register (scripts/evaluate_run.sh skips this step on it)


def random_transform(rng, max_angle_deg: float, max_shift: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(0, max_angle_deg))
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx
    T[:3, 3] = rng.uniform(-max_shift, max_shift, 3)
    return T


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=None, help="m23d ONNX model (default: the bundled one)")
    p.add_argument("--frame", default=str(TUM), help="folder with color.png and depth.png")
    p.add_argument("--transforms", type=int, default=5)
    p.add_argument("--max-angle", type=float, default=30.0)
    p.add_argument("--max-shift", type=float, default=0.5)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    frame = Path(args.frame)
    missing = [name for name in ("color.png", "depth.png") if not (frame / name).is_file()]
    if missing:
        print(f"no real frame to register: {', '.join(missing)} not found in {frame} (--frame)", file=sys.stderr)
        sys.exit(FRAME_MISSING)
    image = read_image(frame / "color.png")
    depth = read_depth(frame / "depth.png", TUM_DEPTH_SCALE)
    cam_points = backproject_image(depth, K_TUM, np.inf)
    registrar = Registrar(args.model)
    cam_points = voxel_downsample(cam_points, registrar.config.points.voxel_size)
    rng = np.random.default_rng(args.seed)
    print(f"{len(cam_points)} points; model {registrar.model_path}")
    print("transform | success | corr | inliers |    IR | RMSE (m) | RRE (deg) | RTE (m) | reason")
    for i in range(args.transforms):
        T_rand = random_transform(rng, args.max_angle, args.max_shift)
        cloud = (cam_points @ T_rand[:3, :3].T + T_rand[:3, 3]).astype(np.float32)
        T_gt = np.linalg.inv(T_rand)
        reg = registrar.register(image, cloud, K_TUM)
        m = pair_metrics(
            reg.pixels, reg.points, reg.T_cam_from_cloud if reg.pose_found else None, T_gt, cloud, depth, K_TUM
        )
        print(
            f"{i:9d} | {str(reg.success):7s} | {reg.num_correspondences:4d} | {reg.num_inliers:7d} | "
            f"{m.inlier_ratio:5.3f} | {m.rmse:8.3f} | {m.rre_deg:9.2f} | {m.rte_m:7.3f} | {reg.reason}"
        )


if __name__ == "__main__":
    main()
