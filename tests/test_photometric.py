"""The colour pose's direct refinement (m23d_infer.postprocess.photometric): a pose pulled in against a photo of
a smoothly textured room ray-cast exactly, brightness-invariant, never pushed away, self-occlusion, sampling."""

from __future__ import annotations

import numpy as np
import pytest
from stubs import rigid_pose

from m23d_infer.config import MatchingConfig
from m23d_infer.errors import ConfigError
from m23d_infer.metrics import rmse
from m23d_infer.postprocess import photometric
from m23d_infer.postprocess.photometric import refine_photometric

K = np.array([[400.0, 0.0, 159.5], [0.0, 400.0, 119.5], [0.0, 0.0, 1.0]])
HW = (240, 320)
# the room corner of tests/test_color_pose.py: back wall z = 3.2, floor y = 1.6, left wall x = -2.4 (cloud frame, m)
PLANES = ((2, 3.2), (1, 1.6), (0, -2.4))
BOUNDS = np.array([[-2.4, 2.4], [-1.6, 1.6], [0.6, 3.2]])


def _texture(p: np.ndarray) -> np.ndarray:
    """A smooth intensity in [0.1, 0.9] of points (N, 3) m: sinusoids of 25-60 cm wavelength."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    s = np.sin(11 * x + 2 * z) + np.sin(13 * y - 3 * x) + np.sin(17 * z + 5 * y) + np.sin(23 * (x + y + z))
    return 0.5 + 0.1 * s


def _room_points(step: float = 0.02) -> np.ndarray:
    a, b, c = (np.arange(lo, hi + 1e-9, step) for lo, hi in BOUNDS)
    wall = np.stack(np.meshgrid(a, b, [3.2], indexing="ij"), -1).reshape(-1, 3)
    floor = np.stack(np.meshgrid(a, [1.6], c, indexing="ij"), -1).reshape(-1, 3)
    side = np.stack(np.meshgrid([-2.4], b, c, indexing="ij"), -1).reshape(-1, 3)
    return np.concatenate([wall, floor, side])


def _photo(T: np.ndarray) -> np.ndarray:
    """(H, W) float32: the room's texture seen by camera T (camera-from-cloud), ray-cast per pixel centre."""
    v, u = np.mgrid[0 : HW[0], 0 : HW[1]]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1).reshape(-1, 3)
    R, t = T[:3, :3], T[:3, 3]
    origin, dirs = -R.T @ t, rays @ R  # cloud frame: o + s d
    best = np.full(len(dirs), np.inf)
    for axis, value in PLANES:
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (value - origin[axis]) / dirs[:, axis]
        hit = origin + s[:, None] * dirs
        inside = (s > 0) & np.all((hit >= BOUNDS[:, 0] - 1e-9) & (hit <= BOUNDS[:, 1] + 1e-9), axis=1)
        best = np.where(inside & (s < best), s, best)
    assert np.isfinite(best).all(), "every pixel sees the room"
    return _texture(origin + best[:, None] * dirs).reshape(HW).astype(np.float32)


@pytest.fixture(scope="module")
def scene():
    pts = _room_points()
    T_gt = rigid_pose(12.0, (0.2, 1.0, 0.1), (0.08, -0.04, 0.1))
    return pts, _texture(pts), T_gt, _photo(T_gt)


def test_a_pose_a_few_pixels_off_is_pulled_in(scene):
    pts, values, T_gt, photo = scene
    T0 = rigid_pose(1.0, (1.0, -0.5, 0.3), (0.02, -0.01, 0.007)) @ T_gt  # ~7 px and 6 cm RMSE off
    out = refine_photometric(T0, photo, K, pts, values, 3, 15)
    assert rmse(pts, T0, T_gt) > 0.04
    assert rmse(pts, out.T_cam_from_cloud, T_gt) < 0.001
    assert out.levels == 3 and out.shift_m > 0.01
    assert out.correlation[1] > out.correlation[0] and out.correlation[1] > 0.99
    again = refine_photometric(T0, photo, K, pts, values, 3, 15)
    assert np.array_equal(again.T_cam_from_cloud, out.T_cam_from_cloud)  # deterministic


def test_the_photo_s_brightness_and_contrast_do_not_matter(scene):
    pts, values, T_gt, photo = scene
    T0 = rigid_pose(1.0, (1.0, -0.5, 0.3), (0.02, -0.01, 0.007)) @ T_gt
    plain = refine_photometric(T0, photo, K, pts, values, 3, 15)
    dim = refine_photometric(T0, 0.6 * photo + 0.2, K, pts, values, 3, 15)
    assert rmse(pts, dim.T_cam_from_cloud, plain.T_cam_from_cloud) < 1e-3


def test_a_refinement_the_photo_does_not_confirm_returns_the_start_pose(scene, monkeypatch):
    pts, values, T_gt, photo = scene
    far = rigid_pose(4.0, (1.0, -0.5, 0.3), (0.08, -0.04, 0.02)) @ T_gt  # too far to be pulled in: not pushed away
    out = refine_photometric(far, photo, K, pts, values, 3, 15)
    assert out.correlation[1] >= out.correlation[0] and rmse(pts, out.T_cam_from_cloud, T_gt) <= rmse(pts, far, T_gt)
    T0 = rigid_pose(1.0, (1.0, -0.5, 0.3), (0.02, -0.01, 0.007)) @ T_gt

    # the photo, as judged by the final check, agreeing better with the start pose than with the refined one
    def correlation(P, V, T, img, Ks, cell):
        return 1.0 if np.array_equal(T, T0) else 0.5

    monkeypatch.setattr(photometric, "_correlation", correlation)
    out = refine_photometric(T0, photo, K, pts, values, 3, 15)
    assert np.array_equal(out.T_cam_from_cloud, T0) and out.shift_m == 0.0


def test_nothing_in_view_and_levels_zero_leave_the_pose(scene):
    pts, values, T_gt, photo = scene
    away = rigid_pose(180.0, (0.0, 1.0, 0.0), (0.0, 0.0, 0.0)) @ T_gt  # the camera turned round: no point in front
    out = refine_photometric(away, photo, K, pts, values, 3, 15)
    assert np.array_equal(out.T_cam_from_cloud, away) and out.shift_m == 0.0 and out.levels == 0
    off = refine_photometric(T_gt, photo, K, pts, values, 0, 15)
    assert np.array_equal(off.T_cam_from_cloud, T_gt) and off.levels == 0


def test_points_behind_the_visible_surface_do_not_count():
    uv = np.array([[10.2, 10.1], [11.0, 12.0], [10.5, 10.5], [50.0, 50.0]])
    z = np.array([1.0, 1.04, 1.5, 3.0])  # the third lies 0.5 m behind the first, in the same 8-px cell
    assert photometric._visible(z, uv, 320, 8).tolist() == [True, True, False, True]


def test_sampling_many_points_is_bilinear():
    """cv2.remap takes maps narrower than 2**15: more points than that are laid out in rows."""
    rng = np.random.default_rng(0)
    img = rng.random((60, 80)).astype(np.float32)
    uv = np.concatenate([rng.uniform(0, 78, (40000, 1)), rng.uniform(0, 58, (40000, 1))], axis=1)
    (got,) = photometric._sample([img], uv)
    u0, v0 = np.floor(uv).astype(int).T
    fu, fv = (uv - np.floor(uv)).T
    want = (
        img[v0, u0] * (1 - fu) * (1 - fv)
        + img[v0, u0 + 1] * fu * (1 - fv)
        + img[v0 + 1, u0] * (1 - fu) * fv
        + img[v0 + 1, u0 + 1] * fu * fv
    )
    assert got.shape == (40000,) and np.abs(got - want).max() < 1e-3  # OpenCV's fixed-point bilinear weights


def test_direct_refinement_settings_are_checked():
    MatchingConfig(color_direct_levels=0)
    with pytest.raises(ConfigError, match="color_direct_levels"):
        MatchingConfig(color_direct_levels=-1)
    with pytest.raises(ConfigError, match="color_direct_iterations"):
        MatchingConfig(color_direct_iterations=0)
