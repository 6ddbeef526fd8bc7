"""bench/big_map.py: the room-scale map is the frames' depths fused in the world frame, and the queries are
registered with a perturbed prior (tiny model, a tiny written sequence)."""

from __future__ import annotations

import json

import cv2
import numpy as np

from m23d.bench import big_map
from m23d.data.prepare import backproject_image
from m23d_infer.preprocess.pyramid import voxel_downsample
from m23d_infer.prior import axis_angle_matrix


def _write_sequence(root, tiny_scene, n=4):
    """n frames of the tiny scene's cloud from slightly different poses: colour, depth (mm), pose (cam-to-world)."""
    image, cloud, K = tiny_scene
    seq = root / "seq-01"
    seq.mkdir(parents=True)
    np.savetxt(root / "camera-intrinsics.txt", K)
    h, w = image.shape[:2]
    poses = []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = axis_angle_matrix((0.0, 1.0, 0.0), 3.0 * i)
        T[:3, 3] = (0.05 * i, 0.0, 0.0)
        cam = (cloud - T[:3, 3]) @ T[:3, :3]  # world -> camera of this pose
        uv = cam @ K.T
        u, v = (uv[:, 0] / uv[:, 2]).round().astype(int), (uv[:, 1] / uv[:, 2]).round().astype(int)
        ok = (cam[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        depth = np.zeros((h, w), np.uint16)
        depth[v[ok], u[ok]] = (cam[ok, 2] * 1000).round().astype(np.uint16)
        stem = seq / f"frame-{i:06d}"
        cv2.imwrite(f"{stem}.color.jpg", image[:, :, ::-1])
        cv2.imwrite(f"{stem}.depth.png", depth)
        np.savetxt(f"{stem}.pose.txt", T)
        poses.append((T, depth))
    return seq, poses


def test_the_map_is_the_frames_depth_fused_in_the_world_frame(tmp_path, tiny_scene):
    seq, poses = _write_sequence(tmp_path, tiny_scene)
    K = tiny_scene[2]
    world = big_map.fuse_map([seq / "frame-000000", seq / "frame-000002"], K)
    pts = []
    for T, depth in (poses[0], poses[2]):
        cam = backproject_image(depth.astype(np.float32) / 1000.0, K, big_map.MAX_DEPTH)
        pts.append(cam @ T[:3, :3].T + T[:3, 3])
    expected = voxel_downsample(np.concatenate(pts), big_map.FRAGMENT_VOXEL)
    assert world.shape == expected.shape and np.allclose(world, expected, atol=1e-5)


def test_the_queries_are_frames_outside_the_map_and_every_one_is_reported(tmp_path, tiny_scene, tiny_model_path):
    seq, _ = _write_sequence(tmp_path, tiny_scene)
    out = tmp_path / "big_map.json"
    big_map.main(
        [
            "--sequence",
            str(seq),
            "--model",
            str(tiny_model_path),
            "--map-every",
            "2",
            "--queries",
            "2",
            "--out",
            str(out),
        ]
    )
    rep = json.loads(out.read_text())
    assert rep["summary"]["map_frames"] == 2 and rep["summary"]["queries"] == 2
    assert [q["frame"] for q in rep["queries"]] == ["frame-000001", "frame-000003"]  # not fused into the map
    for q in rep["queries"]:
        assert q["prior_points"] > 0 and q["right"] == (q["rmse_m"] < 0.1)
    assert rep["summary"]["accepted_wrong"] <= rep["summary"]["accepted"] <= 2
