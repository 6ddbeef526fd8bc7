"""The bundled sample examples/synth-sample is small, readable, and its pose agrees with its image."""

import json
from pathlib import Path

import numpy as np
import pytest

from m23d.data.prepare import FragmentIndex, backproject_image, compute_overlap
from m23d_infer.config import small_config
from m23d_infer.dataset import read_depth, read_intrinsics, read_pose

SAMPLE = Path(__file__).resolve().parents[1] / "examples" / "synth-sample"


def test_sample_files_small_and_readable():
    from m23d_infer.io.readers import read_cloud, read_image

    names = {"image.png", "cloud.ply", "K.txt", "gt_pose.txt"}
    assert names <= {p.name for p in SAMPLE.iterdir()}
    assert sum(p.stat().st_size for p in SAMPLE.iterdir()) < 1_000_000
    img = read_image(SAMPLE / "image.png")
    cfg = small_config()
    assert img.shape[:2] == (cfg.image_height, cfg.image_width)
    pts = read_cloud(SAMPLE / "cloud.ply")
    assert pts.dtype == np.float64 and len(pts) > 1000
    assert (SAMPLE / "cloud.ply").read_bytes().startswith(b"ply\nformat binary_little_endian")
    T = read_pose(SAMPLE / "gt_pose.txt")
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)


def test_sample_pose_agrees_with_its_depth():
    from m23d_infer.io.readers import read_cloud

    K = read_intrinsics(SAMPLE / "K.txt")
    T = read_pose(SAMPLE / "gt_pose.txt")  # T_cam_from_cloud
    depth = read_depth(SAMPLE / "depth.png")
    cloud = read_cloud(SAMPLE / "cloud.ply")
    info = json.loads((SAMPLE / "sample.json").read_text())
    # the overlap recomputed from the files is the one recorded
    ov = compute_overlap(backproject_image(depth, K, 6.0, 2), np.linalg.inv(T), FragmentIndex(cloud, 0.0375))
    assert ov == pytest.approx(info["overlap"], abs=1e-3) and ov >= 0.5
    # cloud points that project into the image mostly land on the depth they should
    pc = cloud @ T[:3, :3].T + T[:3, 3]
    uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    u, v = np.rint(uv).astype(int).T
    H, W = depth.shape
    ok = (pc[:, 2] > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    d = depth[v[ok], u[ok]]
    agree = np.abs(d - pc[ok, 2]) < 0.05
    assert ok.mean() > 0.2 and agree[d > 0].mean() > 0.5
