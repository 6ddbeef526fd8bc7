"""The renderer's geometry: OpenCV rays, depth on the mesh, poses/intrinsics vs the image."""

import numpy as np
import open3d as o3d
import pytest

from m23d.data.synth.camera import camera_ray_directions, intrinsics_for_size, project
from m23d.data.synth.geometry import MeshBuilder, box
from m23d.data.synth.layout import SceneLayout
from m23d.data.synth.render import Renderer
from m23d.data.synth.sensor import ColourSensorConfig, DepthSensorConfig
from m23d.data.synth.shading import Lighting
from m23d.data.synth.textures import Material
from m23d.data.synth.trajectory import look_at
from m23d.data.synth.writer import SynthConfig, render_scene
from m23d_infer.dataset import read_color, read_depth, read_intrinsics, read_pose

H, W = 60, 80


def test_rays_pass_through_integer_pixels_like_shifted_open3d_pinhole():
    K = intrinsics_for_size(H, W)
    ours = camera_ray_directions(K, H, W)
    Ks = K.copy()
    Ks[0, 2] += 0.5  # Open3D's create_rays_pinhole shoots through u + 0.5, v + 0.5
    Ks[1, 2] += 0.5
    o3d_rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(Ks), o3d.core.Tensor(np.eye(4)), W, H
    ).numpy()
    np.testing.assert_allclose(ours, o3d_rays[..., 3:], atol=1e-6)
    # and pixel (cx, cy) looks straight ahead
    assert np.allclose(ours[int(K[1, 2] - 0.5), int(K[0, 2] - 0.5), :2], [-0.5 / K[0, 0], -0.5 / K[1, 1]])


def _box_layout():
    """One 0.6 m white box on a dark background (no room), ambient light only."""
    white = Material(np.ones((8, 8, 3), np.float32), (1.0, 1.0), "white")
    b = MeshBuilder()
    b.extend(box((0.6, 0.6, 0.6), 0).transformed(np.eye(3), (0.0, 0.0, 0.0)))
    lighting = Lighting(lights=(), ambient=np.ones(3), exposure=1.0)
    return SceneLayout(
        mesh=b.build(), materials=[white], lighting=lighting, room=(1, 1, 1), footprints=[], targets=np.zeros((1, 3))
    )


def test_rendered_box_corners_project_where_K_T_says(tmp_path):
    layout = _box_layout()
    r = Renderer(layout, shadows=False)
    K = intrinsics_for_size(H, W)
    T_wc = look_at(np.array([0.9, -2.4, 1.3]), np.array([0.05, 0.0, 0.25]), roll=0.1)
    # round-trip the pose through the 7-Scenes pose file format
    from m23d.data.synth.writer import _pose_text

    (tmp_path / "pose.txt").write_text(_pose_text(T_wc))
    T_file = read_pose(tmp_path / "pose.txt")
    fr = r.render(T_file, K, H, W, np.random.default_rng(0), DepthSensorConfig.ideal(), ColourSensorConfig.ideal())
    corners = np.array([[x, y, z] for x in (-0.3, 0.3) for y in (-0.3, 0.3) for z in (0.0, 0.6)])
    uv, z = project(corners, T_file, K)
    assert np.all(z > 0)
    for img in (fr.color[..., 0] > 128, fr.depth_mm > 0):
        v, u = np.nonzero(img)
        # the silhouette's extreme pixel centres lie within one pixel of the projected corners
        assert abs(u.min() - uv[:, 0].min()) <= 1.0 and abs(u.max() - uv[:, 0].max()) <= 1.0
        assert abs(v.min() - uv[:, 1].min()) <= 1.0 and abs(v.max() - uv[:, 1].max()) <= 1.0
    # the nearest corner's pixel sees (almost) the corner's depth
    i = int(np.argmin(z))
    u0, v0 = np.rint(uv[i]).astype(int)
    patch = fr.depth_mm[v0 - 1 : v0 + 2, u0 - 1 : u0 + 2] / 1000.0
    assert np.abs(patch[patch > 0] - z[i]).min() < 0.03


@pytest.fixture(scope="module")
def ideal_scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    cfg = SynthConfig(
        height=H,
        width=W,
        frames_per_sequence=3,
        sequences=1,
        test_sequences=0,
        depth=DepthSensorConfig.ideal(),
        colour=ColourSensorConfig.ideal(),
    )
    render_scene(out, "scene", 123, cfg)
    from m23d.data.synth.writer import build_scene

    return out / "scene", build_scene(123)


def test_depth_backprojects_onto_the_mesh_sub_mm(ideal_scene):
    scene_dir, layout = ideal_scene
    K = read_intrinsics(scene_dir / "camera-intrinsics.txt")
    mesh = o3d.t.geometry.RaycastingScene()
    mesh.add_triangles(o3d.core.Tensor(layout.mesh.vertices), o3d.core.Tensor(layout.mesh.triangles))
    for i in range(3):
        d = read_depth(scene_dir / "seq-01" / f"frame-{i:06d}.depth.png")
        T = read_pose(scene_dir / "seq-01" / f"frame-{i:06d}.pose.txt")
        v, u = np.nonzero(d > 0)
        assert len(u) > 0.5 * d.size
        x = (u - K[0, 2]) / K[0, 0] * d[v, u]
        y = (v - K[1, 2]) / K[1, 1] * d[v, u]
        pc = np.stack([x, y, d[v, u]], 1)
        pw = pc @ T[:3, :3].T + T[:3, 3]
        dist = mesh.compute_distance(o3d.core.Tensor(pw.astype(np.float32))).numpy()
        assert dist.max() < 1e-3, dist.max()  # mm rounding only (<= 0.5 mm along z)


def test_colour_image_matches_depth_size_and_is_not_blank(ideal_scene):
    scene_dir, _ = ideal_scene
    c = read_color(scene_dir / "seq-01" / "frame-000000.color.png")
    d = read_depth(scene_dir / "seq-01" / "frame-000000.depth.png")
    assert c.shape == (H, W, 3) and d.shape == (H, W)
    assert c.std() > 5
