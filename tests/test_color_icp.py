"""Coloured ICP (m23d_infer.postprocess.color_icp): the tangent-plane intensity gradients, a slide along a textured
plane that geometry alone cannot see, and the registrar's RGB-D pose with the cloud's colours."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from m23d_infer.graph import DEFAULT_MODEL_PATH
from m23d_infer.io.readers import read_cloud, read_depth, read_image, read_intrinsics, read_pose
from m23d_infer.metrics import rmse
from m23d_infer.postprocess.color_icp import _local_planes, intensity, refine_with_colors
from m23d_infer.preprocess.pyramid import voxel_downsample, voxel_means

SAMPLE = Path(__file__).resolve().parents[1] / "examples" / "synth-sample"


def _plane(step: float = 0.01, half: float = 1.0) -> np.ndarray:
    g = np.arange(-half, half + 1e-9, step)
    x, y = np.meshgrid(g, g, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)


def _texture(p: np.ndarray) -> np.ndarray:
    return 0.5 + 0.3 * np.sin(2 * np.pi * p[:, 0] / 0.3) * np.cos(2 * np.pi * p[:, 1] / 0.25)


def _rgb(values: np.ndarray) -> np.ndarray:
    return np.repeat(np.clip(np.rint(values * 255), 0, 255).astype(np.uint8)[:, None], 3, axis=1)


def test_intensity_is_the_mean_of_the_channels_in_either_range():
    rgb = np.array([[255, 0, 0], [30, 60, 90]], np.uint8)
    np.testing.assert_allclose(intensity(rgb), [1 / 3, 60 / 255])
    np.testing.assert_allclose(intensity(rgb.astype(np.float64) / 255), [1 / 3, 60 / 255])


def test_voxel_means_average_values_over_the_voxels_of_voxel_downsample():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, (2000, 3))
    vals = pts[:, 0] * 2.0  # a linear value averages to the value at the centroid
    centroids, means = voxel_means(pts, vals, 0.2)
    np.testing.assert_allclose(centroids, voxel_downsample(pts, 0.2), atol=1e-6)
    np.testing.assert_allclose(means, centroids[:, 0] * 2.0, atol=1e-12)
    pair, _ = voxel_means(pts, None, 0.2)
    np.testing.assert_array_equal(pair, centroids)


def test_local_planes_recover_the_normal_and_a_linear_gradient():
    pts = _plane(0.02, 0.3)
    vals = 0.3 + 0.2 * pts[:, 0] - 0.1 * pts[:, 1]
    inner = np.flatnonzero(np.abs(pts[:, :2]).max(axis=1) < 0.2)
    normals, grads = _local_planes(pts, vals, cKDTree(pts), inner, 0.05)
    np.testing.assert_allclose(np.abs(normals[:, 2]), 1.0, atol=1e-9)
    np.testing.assert_allclose(grads, np.tile([0.2, -0.1, 0.0], (len(inner), 1)), atol=1e-9)


def test_colours_pin_a_slide_along_a_plane_that_geometry_cannot():
    cloud = _plane()
    colors = _rgb(_texture(cloud))
    R = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # the camera looks down at the plane from 2 m
    T_true = np.eye(4)
    T_true[:3, :3], T_true[:3, 3] = R, [0.0, 0.0, 2.0]
    view = np.abs(cloud[:, :2]).max(axis=1) < 0.6
    cam = cloud[view] @ R.T + T_true[:3, 3]
    T_start = T_true.copy()
    T_start[:3, 3] += [0.02, -0.015, 0.0]  # slid 2.5 cm along the plane
    geometric = refine_with_colors(T_start, cam, colors[view], cloud, colors, 0.02, 0.04, 1.0)
    colored = refine_with_colors(T_start, cam, colors[view], cloud, colors, 0.02, 0.04, 0.968)
    assert rmse(cam, geometric.T_cam_from_cloud, T_true) > 0.02  # point-to-plane alone leaves the slide
    assert rmse(cam, colored.T_cam_from_cloud, T_true) < 0.003
    assert 0.02 < colored.shift_m < 0.03
    again = refine_with_colors(T_start, cam, colors[view], cloud, colors, 0.02, 0.04, 0.968)
    np.testing.assert_array_equal(again.T_cam_from_cloud, colored.T_cam_from_cloud)  # deterministic


def test_too_little_overlap_keeps_the_start_pose():
    cloud = _plane(0.05, 0.5)
    colors = _rgb(_texture(cloud))
    T = np.eye(4)
    T[2, 3] = 50.0  # the depth lies 50 m from the cloud: no correspondence
    out = refine_with_colors(T, cloud[:100], colors[:100], cloud, colors, 0.02, 0.04, 0.968)
    np.testing.assert_array_equal(out.T_cam_from_cloud, T)
    assert out.shift_m == 0.0


@pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason="no bundled model")
def test_registrar_depth_pose_uses_the_cloud_colours():
    from m23d_infer import Registrar

    cloud, depth = read_cloud(SAMPLE / "cloud.ply"), read_depth(SAMPLE / "depth.png")
    image, K, T_gt = (
        read_image(SAMPLE / "image.png"),
        read_intrinsics(SAMPLE / "K.txt"),
        read_pose(SAMPLE / "gt_pose.txt"),
    )
    grey = np.full((len(cloud), 3), 128, np.uint8)  # no texture: the colour term is flat, the geometry decides
    reg = Registrar()
    plain = reg.register(image, cloud, K, depth=depth, depth_pose=True)
    colored = reg.register(image, cloud, K, depth=depth, depth_pose=True, cloud_colors=grey)
    assert plain.depth_color_shift_m is None and plain.to_dict()["depth_color_shift_m"] is None
    assert colored.success and colored.depth_color_shift_m is not None and colored.depth_color_shift_m < 0.02
    assert rmse(cloud, colored.T_cam_from_cloud, T_gt) < 0.05
    assert (colored.success, colored.depth_fitness) == (plain.success, plain.depth_fitness)  # the verdict is geometric


@pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason="no bundled model")
def test_cli_depth_pose_uses_a_coloured_ply_and_does_without_colours(tmp_path):
    from typer.testing import CliRunner

    from m23d.cli.app import app
    from m23d_infer.io.readers import write_cloud_ply

    cloud = read_cloud(SAMPLE / "cloud.ply")
    write_cloud_ply(tmp_path / "grey.ply", cloud, np.full((len(cloud), 3), 0.5))
    base = ["register", str(SAMPLE / "image.png"), "-k", str(SAMPLE / "K.txt"), "--depth", str(SAMPLE / "depth.png")]
    shifts = []
    for ply in (tmp_path / "grey.ply", SAMPLE / "cloud.ply"):
        out = tmp_path / f"{ply.stem}.json"
        res = CliRunner().invoke(app, base[:2] + [str(ply)] + base[2:] + ["--depth-pose", "--json", str(out)])
        assert res.exit_code == 0, res.output
        d = json.loads(out.read_text())
        assert d["success"]
        shifts.append(d["depth_color_shift_m"])
    assert shifts[0] is not None and shifts[1] is None  # the sample's own PLY has no colours
    out = tmp_path / "off.json"
    args = base[:2] + [str(tmp_path / "grey.ply")] + base[2:] + ["--depth-pose", "--no-color-icp", "--json", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert json.loads(out.read_text())["depth_color_shift_m"] is None


@pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason="no bundled model")
def test_the_coloured_icp_works_in_the_prior_and_the_recentred_frames():
    """The coloured cloud is moved into the frame the RGB-D pose is found in (a prior's camera, a re-centred cloud);
    a wrong frame would leave the colours 5 km or a prior's offset away and the stage could not run."""
    from m23d_infer import Registrar

    cloud, depth = read_cloud(SAMPLE / "cloud.ply"), read_depth(SAMPLE / "depth.png")
    image, K, T_gt = (
        read_image(SAMPLE / "image.png"),
        read_intrinsics(SAMPLE / "K.txt"),
        read_pose(SAMPLE / "gt_pose.txt"),
    )
    rng = np.random.default_rng(0)
    grey = np.repeat(rng.integers(60, 200, (len(cloud), 1)), 3, axis=1).astype(np.uint8)
    reg = Registrar()
    prior = T_gt.copy()
    prior[:3, 3] += [0.1, 0.0, 0.05]
    far = np.eye(4)
    far[:3, 3] = [5000.0, -3000.0, 200.0]  # cloud' = cloud + offset, so T' = T_gt @ inv(far)
    for points, T_true, extra in (
        (cloud, T_gt, {"T_init": prior}),
        (cloud + far[:3, 3], T_gt @ np.linalg.inv(far), {}),
    ):
        out = reg.register(image, points, K, depth=depth, depth_pose=True, cloud_colors=grey, **extra)
        assert out.success and 0.0 < out.depth_color_shift_m < 0.05  # 0.0 exactly: no cloud point near the depth
        assert rmse(points, out.T_cam_from_cloud, T_true) < 0.05
