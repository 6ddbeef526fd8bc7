"""The pose prior: ``Registrar.register(..., T_init=P)`` and ``m23d register --init-pose``.

The registrar moves the cloud into the prior camera's frame, crops it to the widened view frustum, registers
and composes the pose back: exact composition, the crop, the moved-from-prior report, every bad prior, the
empty-frustum reason, the CLI and the batch manifest's ``init_pose``. Tiny random-weight model: plumbing,
not accuracy."""

from __future__ import annotations

import copy
import json
import math

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from m23d.cli.app import app
from m23d_infer.config import ConfigError, MatcherConfig, MatchingConfig, get_config
from m23d_infer.errors import InputShapeError, PriorPoseError
from m23d_infer.io.readers import write_cloud_ply
from m23d_infer.prior import (
    axis_angle_matrix,
    camera_centre,
    check_prior,
    from_frame,
    frustum_mask,
    pose_difference,
    rotation_angle_deg,
    to_frame,
)
from m23d_infer.protocols import invert


def _pose(axis=(0.3, -1.0, 0.2), deg=35.0, t=(0.4, -1.2, 2.5)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = axis_angle_matrix(np.asarray(axis, float), deg)
    T[:3, 3] = t
    return T


def _with_matching(registrar, **changes):
    """A shallow copy of a Registrar (same ONNX session) whose MatchingConfig has ``changes``."""
    r = copy.copy(registrar)
    r.config = registrar.config.with_matching(**changes)
    return r


# --------------------------------------------------------------------------- check_prior: every bad prior
def test_a_rigid_prior_is_kept_bit_for_bit_and_a_nearly_rigid_one_is_made_rigid():
    T = _pose()
    assert np.array_equal(check_prior(T), T) and np.array_equal(check_prior(T.tolist()), T)
    noisy = T.copy()
    noisy[:3, :3] += 2e-4 * np.random.default_rng(0).standard_normal((3, 3))  # a pose printed with 4 decimals
    fixed = check_prior(noisy)
    R = fixed[:3, :3]
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12 and np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    assert np.abs(R - noisy[:3, :3]).max() < 1e-3 and np.array_equal(fixed[:3, 3], T[:3, 3])


def _bad_priors():
    T = _pose()
    scaled, sheared, reflected, last_row, nan, inf = (T.copy() for _ in range(6))
    scaled[:3, :3] *= 1.1
    sheared[0, 1] += 0.2
    reflected[:, 0] *= -1  # det -1
    reflected[3] = (0, 0, 0, 1)
    last_row[3] = (0, 0, 0.5, 1)
    nan[1, 2] = np.nan
    inf[0, 3] = np.inf
    return [
        ("3x4", T[:3], "append the row 0 0 0 1"),
        ("flat", T.reshape(-1), "must be 4x4"),
        ("3x3", T[:3, :3], "must be 4x4"),
        ("words", [["a"] * 4] * 4, "not a numeric array"),
        ("ragged", [[1, 0, 0], [0, 1]], "not a numeric array"),
        ("NaN", nan, "NaN or Inf"),
        ("Inf", inf, "NaN or Inf"),
        ("last row", last_row, "last row"),
        ("scaled", scaled, "not a rotation"),
        ("sheared", sheared, "not a rotation"),
        ("reflection", reflected, "reflection"),
    ]


@pytest.mark.parametrize("name,bad,words", _bad_priors(), ids=[b[0] for b in _bad_priors()])
def test_every_bad_prior_is_a_prior_pose_error_that_says_what_to_fix(name, bad, words):
    with pytest.raises(PriorPoseError, match=words) as info:
        check_prior(bad)
    assert isinstance(info.value, InputShapeError) and "camera-from-cloud" in str(info.value)


def test_register_refuses_a_bad_prior_before_any_work(tiny_registrar, tiny_scene):
    image, cloud, K = tiny_scene
    for _, bad, words in _bad_priors():
        with pytest.raises(PriorPoseError, match=words):
            tiny_registrar.register(image, cloud, K, T_init=bad)


# --------------------------------------------------------------------------- geometry helpers
def test_frustum_mask_keeps_the_points_in_the_widened_view_and_drops_the_rest():
    K = np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]])
    hw = (120, 160)
    half_x = math.atan(80 / 100)  # the right edge (pixel 159.5) is 80 px from cx = 79.5

    def at(deg_x, deg_y=0.0, r=2.0):
        a, b = math.radians(deg_x), math.radians(deg_y)
        return np.array([math.tan(a), math.tan(b), 1.0]) / np.linalg.norm([math.tan(a), math.tan(b), 1.0]) * r

    edge = math.degrees(half_x)
    pts = np.stack(
        [
            at(0),
            at(edge - 1),
            at(edge + 5),
            at(edge + 12),  # centre, inside, in the 10-degree margin, beyond it
            at(-edge - 5),
            at(0, math.degrees(math.atan(60.5 / 100)) + 11),  # left margin; beyond the bottom margin
            at(0, r=7.9),
            at(0, r=8.1),  # range
            np.array([0.0, 0.0, -2.0]),
            np.array([0.3, 0.1, -0.5]),  # behind the camera
        ]
    )
    got = frustum_mask(pts, K, hw, margin_deg=10.0, max_range=8.0)
    assert got.tolist() == [True, True, True, False, True, False, True, False, False, False]
    # margin 0: exactly the points in front that project into the image's pixel area
    rng = np.random.default_rng(1)
    q = rng.uniform(-3, 3, (20000, 3))
    uv = q[:, :2] / q[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    truth = (q[:, 2] > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= hw[1] - 0.5)
    truth &= (uv[:, 1] >= -0.5) & (uv[:, 1] <= hw[0] - 0.5)
    truth &= np.linalg.norm(q, axis=1) <= 4.0
    assert np.array_equal(frustum_mask(q, K, hw, 0.0, 4.0), truth)
    assert frustum_mask(q, K, hw, 180.0, 100.0).all()


def test_pose_difference_is_the_rotation_angle_and_the_camera_centre_distance_in_any_frame():
    T = _pose()
    d = np.eye(4)
    d[:3, :3] = axis_angle_matrix(np.array([1.0, 2.0, 0.5]), 12.0)
    moved = d @ T
    c = camera_centre(T) + np.array([0.3, 0.0, -0.4])
    moved[:3, 3] = -moved[:3, :3] @ c
    deg, m = pose_difference(moved, T)
    assert deg == pytest.approx(12.0, abs=1e-9) and m == pytest.approx(0.5, abs=1e-12)
    G = _pose((1, 1, 0), 80.0, (5.0, -3.0, 1.0))
    assert pose_difference(moved @ G, T @ G) == pytest.approx((deg, m), abs=1e-9)
    assert rotation_angle_deg(axis_angle_matrix(np.array([0, 0, 1.0]), 180.0)) == pytest.approx(180.0)
    pts = np.random.default_rng(0).normal(size=(10, 3))
    assert np.allclose(from_frame(T, to_frame(T, pts)), pts, atol=1e-12)


# --------------------------------------------------------------------------- the registrar with a prior
def test_registration_with_a_prior_is_the_registration_of_the_moved_cloud_composed(tiny_registrar, tiny_scene):
    """A cloud in any frame A with prior P: exactly the registration of P's camera-frame cloud, composed with P."""
    image, cloud, K = tiny_scene
    P = _pose()
    cloud_a = from_frame(P, cloud)  # the scene in frame A: P maps it in front of the camera again
    with_prior = tiny_registrar.register(image, cloud_a, K, T_init=P)
    moved = tiny_registrar.register(image, to_frame(P, cloud_a), K, T_init=np.eye(4))
    assert with_prior.pose_found == moved.pose_found and with_prior.success == moved.success
    assert with_prior.reason == moved.reason and with_prior.prior_points == moved.prior_points > 0
    assert np.array_equal(with_prior.pixels, moved.pixels) and np.array_equal(with_prior.inliers, moved.inliers)
    assert np.array_equal(with_prior.points, from_frame(P, moved.points))
    if moved.pose_found:
        assert np.array_equal(with_prior.T_cam_from_cloud, moved.T_cam_from_cloud @ P)
        assert with_prior.moved_from_prior_deg == pytest.approx(moved.moved_from_prior_deg, abs=1e-6)
        assert with_prior.moved_from_prior_m == pytest.approx(moved.moved_from_prior_m, abs=1e-9)
    # no crop (margin 180 deg, range 1 km) and the identity prior: the registration without a prior, bit for bit
    wide = _with_matching(tiny_registrar, prior_margin_deg=180.0, prior_max_range=1000.0)
    plain, ident = tiny_registrar.register(image, cloud, K), wide.register(image, cloud, K, T_init=np.eye(4))
    assert ident.prior_points == len(cloud) and plain.prior_used is False and ident.prior_used is True
    for name in ("T_cam_from_cloud", "pixels", "points", "scores", "inliers"):
        assert np.array_equal(getattr(plain, name), getattr(ident, name)), name
    assert (plain.success, plain.reason, plain.pose_found) == (ident.success, ident.reason, ident.pose_found)


def test_the_composed_pose_and_the_moved_from_prior_report(tiny_registrar, tiny_scene, monkeypatch):
    """With a known pose out of PnP (in the prior camera's frame): T = T_c @ P, and the report is T_c's size."""
    from m23d_infer import registrar as registrar_module
    from m23d_infer.postprocess.pnp import PnPResult

    image, cloud, K = tiny_scene
    T_c = _pose((0.0, 1.0, 0.3), 7.0, (0.05, -0.02, 0.1))

    def fake_pnp(pixels, points, K_model, dist, cfg, seed):
        n = len(pixels)
        return PnPResult(success=True, R=T_c[:3, :3].copy(), t=T_c[:3, 3].copy(), inliers=np.ones(n, bool), reason="")

    monkeypatch.setattr(registrar_module, "solve_pnp", fake_pnp)
    r = _with_matching(tiny_registrar, refine_radius_px=0.0, min_inliers=0, min_inlier_ratio=0.0, min_correspondences=0)
    P = _pose()
    reg = r.register(image, from_frame(P, cloud), K, T_init=P)
    assert reg.pose_found and np.allclose(reg.T_cam_from_cloud, T_c @ P, atol=1e-12)
    assert reg.moved_from_prior_deg == pytest.approx(7.0, abs=1e-6)
    assert reg.moved_from_prior_m == pytest.approx(np.linalg.norm(camera_centre(T_c)), abs=1e-9)
    d = reg.to_dict()
    assert d["prior_used"] is True and d["prior_points"] == reg.prior_points
    assert d["moved_from_prior_deg"] == pytest.approx(7.0, abs=1e-6) and json.loads(json.dumps(d)) == d


def test_the_crop_keeps_the_frustum_and_a_room_scale_map_is_accepted(tiny_registrar, tiny_scene):
    """Far points (a map far bigger than the 100 m extent limit) are cropped away before the extent check."""
    image, cloud, K = tiny_scene
    rng = np.random.default_rng(2)
    far = np.concatenate([rng.uniform(-150, 150, (3000, 3)), rng.uniform(-1, 1, (500, 3)) + [0, 0, -3.0]])
    big = np.concatenate([cloud, far]).astype(np.float64)
    with pytest.raises(InputShapeError, match="spans"):
        tiny_registrar.register(image, big, K)
    P = _pose((1, 0, 0), 20.0, (0.2, 0.1, -0.3))
    big_a = from_frame(P, big)
    reg = tiny_registrar.register(image, big_a, K, T_init=P)
    m = tiny_registrar.config.matching
    h, w = tiny_registrar.config.image_size()
    assert image.shape[:2] == (h, w)  # the model's K is the image's
    want = frustum_mask(to_frame(P, big_a), K, (h, w), m.prior_margin_deg, m.prior_max_range)
    assert reg.prior_points == int(want.sum()) and want[: len(cloud)].mean() > 0.95 and not want[-500:].any()
    assert reg.prior_points < len(cloud) + 100  # the far points are gone


def test_an_empty_or_thin_frustum_is_a_failure_with_a_reason_not_an_exception(tiny_registrar, tiny_scene):
    image, cloud, K = tiny_scene
    away = np.eye(4)
    away[:3, :3] = axis_angle_matrix(np.array([0.0, 1.0, 0.0]), 180.0)  # looking away from the scene
    reg = tiny_registrar.register(image, cloud, K, T_init=away)
    assert reg.success is False and reg.pose_found is False and reg.prior_points == 0
    assert "view frustum" in reg.reason and f"holds 0 of the cloud's {len(cloud)} points" in reg.reason
    assert np.array_equal(reg.T_cam_from_cloud, np.eye(4)) and reg.moved_from_prior_deg is None
    d = reg.to_dict()
    assert d["prior_used"] is True and d["moved_from_prior_m"] is None and not d["success"]
    # too few points: a threshold above the cloud's size
    thin = _with_matching(tiny_registrar, prior_min_points=5000)
    reg = thin.register(image, cloud, K, T_init=np.eye(4))
    assert not reg.success and "at least 5000 are needed" in reg.reason and reg.prior_points > 1000
    # a camera pose in the cloud (cloud-from-camera) given instead of camera-from-cloud: the reason says so
    Q = _pose((0.0, 1.0, 0.0), 90.0, (0.0, 0.0, 4.0))
    cloud_a = from_frame(Q, cloud)
    reg = tiny_registrar.register(image, cloud_a, K, T_init=invert(Q))
    assert not reg.success and "pass its inverse" in reg.reason, reg.reason


def test_prior_settings_are_matching_settings_checked_and_serialised_like_the_others():
    m = MatchingConfig()
    assert (m.prior_margin_deg, m.prior_max_range, m.prior_min_points) == (20.0, 8.0, 100)
    cfg = get_config("tiny").with_matching(prior_margin_deg=30.0, prior_max_range=12.5, prior_min_points=50)
    assert MatcherConfig.from_json(cfg.to_json()) == cfg
    old = get_config("tiny").to_dict()  # a model exported before the prior settings existed
    for key in ("prior_margin_deg", "prior_max_range", "prior_min_points"):
        del old["matching"][key]
    assert MatcherConfig.from_dict(old).matching.prior_max_range == 8.0
    for bad in (
        {"prior_margin_deg": -1.0},
        {"prior_margin_deg": 181.0},
        {"prior_max_range": 0.0},
        {"prior_max_range": float("nan")},
        {"prior_min_points": 0},
        {"prior_min_points": 2.5},
    ):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            MatchingConfig(**bad)


# --------------------------------------------------------------------------- the CLI and the batch manifest
def _write_inputs(tmp_path, scene, cloud=None):
    image, pts, K = scene
    cv2.imwrite(str(tmp_path / "img.png"), image[:, :, ::-1])
    write_cloud_ply(tmp_path / "cloud.ply", pts if cloud is None else cloud)
    np.savetxt(tmp_path / "K.txt", K)
    return [str(tmp_path / "img.png"), str(tmp_path / "cloud.ply"), "--intrinsics", str(tmp_path / "K.txt")]


def test_cli_init_pose(tmp_path, tiny_model_path, tiny_scene):
    P = _pose()
    args = _write_inputs(tmp_path, tiny_scene, from_frame(P, tiny_scene[1])) + ["--model", str(tiny_model_path)]
    np.savetxt(tmp_path / "prior.txt", P, fmt="%.12f")
    res = CliRunner().invoke(
        app, ["register", *args, "--init-pose", str(tmp_path / "prior.txt"), "--json", str(tmp_path / "r.json")]
    )
    assert res.exit_code in (0, 1), res.output
    out = json.loads(res.stdout)
    assert out == json.loads((tmp_path / "r.json").read_text())
    assert out["prior_used"] is True and out["prior_points"] > 1000
    assert (out["moved_from_prior_deg"] is None) == (not out["pose_found"])
    # no prior: the prior keys say so
    res = CliRunner().invoke(app, ["register", *args])
    assert res.exit_code in (0, 1) and json.loads(res.stdout)["prior_used"] is False, res.output
    # a prior looking away: success false with the reason, exit 1
    away = np.diag([-1.0, 1.0, -1.0, 1.0])
    np.savetxt(tmp_path / "away.txt", away)
    res = CliRunner().invoke(
        app,
        [
            "register",
            *args,
            "--init-pose",
            str(tmp_path / "away.txt"),
            "--prior-margin-deg",
            "5",
            "--prior-max-range",
            "4",
        ],
    )
    assert res.exit_code == 1, res.output
    out = json.loads(res.stdout)
    assert not out["success"] and "prior_margin_deg=5" in out["reason"] and "prior_max_range=4" in out["reason"]


@pytest.mark.parametrize(
    "text,words",
    [
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", "4x4"),
        ("1.2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "rotation"),
        ("nan 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "NaN"),
    ],
)
def test_cli_refuses_a_bad_init_pose_in_one_line(tmp_path, tiny_model_path, tiny_scene, text, words):
    args = _write_inputs(tmp_path, tiny_scene) + ["--model", str(tiny_model_path)]
    (tmp_path / "bad.txt").write_text(text)
    res = CliRunner().invoke(app, ["register", *args, "--init-pose", str(tmp_path / "bad.txt")])
    assert res.exit_code == 2 and words in res.stderr and "Traceback" not in res.output, res.output


def test_cli_prior_settings_need_an_init_pose(tmp_path, tiny_model_path, tiny_scene):
    args = _write_inputs(tmp_path, tiny_scene) + ["--model", str(tiny_model_path)]
    res = CliRunner().invoke(app, ["register", *args, "--prior-max-range", "5"])
    assert res.exit_code == 2 and "--init-pose" in res.stderr, res.output
    np.savetxt(tmp_path / "prior.txt", np.eye(4))
    res = CliRunner().invoke(
        app, ["register", *args, "--init-pose", str(tmp_path / "prior.txt"), "--prior-margin-deg", "-3"]
    )
    assert res.exit_code == 2 and "prior_margin_deg" in res.stderr, res.output


def test_a_manifest_init_pose_reaches_the_registrar(tmp_path, tiny_model_path, tiny_scene):
    from m23d_infer.batch import BatchItem, PairWorker, RegistrarSpec

    P = _pose()
    _write_inputs(tmp_path, tiny_scene, from_frame(P, tiny_scene[1]))
    worker = PairWorker(RegistrarSpec(model=str(tiny_model_path), num_threads=1))
    common = dict(
        image=str(tmp_path / "img.png"), cloud=str(tmp_path / "cloud.ply"), intrinsics=str(tmp_path / "K.txt")
    )
    with_prior = worker.register(BatchItem(id="a", init_pose=P.tolist(), **common))
    assert with_prior["error"] is None and with_prior["prior_used"] is True and with_prior["prior_points"] > 1000
    from m23d_infer.io.readers import read_cloud, read_image

    direct = worker.registrar.register(
        read_image(common["image"]), read_cloud(common["cloud"]), tiny_scene[2], T_init=P
    )
    assert with_prior["T_cam_from_cloud"] == direct.T_cam_from_cloud.tolist()
    without = worker.register(BatchItem(id="b", **common))
    assert without["prior_used"] is False and without["prior_points"] is None
