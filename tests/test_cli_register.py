"""`m23d register` and `m23d info` end to end on a random-initialised model: well-formed output."""

import json

import cv2
import numpy as np
from typer.testing import CliRunner

from m23d.cli.app import app
from m23d_infer.io.readers import write_cloud_ply

KEYS = {"success", "reason", "T_cam_from_cloud", "num_correspondences", "num_inliers", "timings"}


def _write_inputs(tmp_path, scene):
    image, cloud, K = scene
    cv2.imwrite(str(tmp_path / "img.png"), image[:, :, ::-1])
    write_cloud_ply(tmp_path / "cloud.ply", cloud)
    np.savetxt(tmp_path / "K.txt", K)
    return tmp_path / "img.png", tmp_path / "cloud.ply", tmp_path / "K.txt"


def test_register_prints_well_formed_json_and_writes_files(tmp_path, tiny_model_path, tiny_scene):
    img, cloud, K = _write_inputs(tmp_path, tiny_scene)
    out_json, overlay = tmp_path / "r.json", tmp_path / "overlay.png"
    res = CliRunner().invoke(
        app,
        [
            "register",
            str(img),
            str(cloud),
            "--intrinsics",
            str(K),
            "--model",
            str(tiny_model_path),
            "--json",
            str(out_json),
            "--overlay",
            str(overlay),
        ],
    )
    assert res.exit_code in (0, 1), res.output  # 1 = no trustworthy pose (random weights)
    printed = json.loads(res.stdout)
    assert KEYS <= set(printed) and printed == json.loads(out_json.read_text())
    T = np.asarray(printed["T_cam_from_cloud"])
    assert T.shape == (4, 4) and np.isfinite(T).all()
    assert printed["success"] == (res.exit_code == 0)
    if not printed["success"]:
        assert printed["reason"]
    for stage in ("preprocess", "graph", "postprocess", "pnp", "total"):
        assert printed["timings"][stage] >= 0
    picture = cv2.imread(str(overlay))
    assert picture is not None and picture.shape == tiny_scene[0].shape


def test_info_prints_the_metadata(tiny_model_path):
    res = CliRunner().invoke(app, ["info", str(tiny_model_path), "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    assert info["config"]["name"] == "tiny" and len(info["neighbor_limits"]) == 4


def test_register_refuses_an_overlay_it_cannot_write_before_registering(tmp_path, tiny_model_path, tiny_scene):
    img, cloud, K = _write_inputs(tmp_path, tiny_scene)
    for name in ("overlay.foo", "overlay"):
        res = CliRunner().invoke(
            app,
            [
                "register",
                str(img),
                str(cloud),
                "--intrinsics",
                str(K),
                "--model",
                str(tiny_model_path),
                "--overlay",
                str(tmp_path / name),
            ],
        )
        assert res.exit_code == 2 and "--overlay" in res.stderr and res.stdout == "", res.output


def test_register_refuses_a_camera_json_of_another_image_size(tmp_path, tiny_model_path, tiny_scene):
    img, cloud, _ = _write_inputs(tmp_path, tiny_scene)
    K = tiny_scene[2]
    h, w = tiny_scene[0].shape[:2]
    camera = {"width": 2 * w, "height": 2 * h, "intrinsic_matrix": list(K.T.reshape(-1))}
    (tmp_path / "camera.json").write_text(json.dumps(camera))
    args = [
        "register",
        str(img),
        str(cloud),
        "--intrinsics",
        str(tmp_path / "camera.json"),
        "--model",
        str(tiny_model_path),
    ]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2 and f"{2 * w}x{2 * h} image" in res.stderr, res.output
    camera.update(width=w, height=h)  # its own size: runs
    (tmp_path / "camera.json").write_text(json.dumps(camera))
    assert CliRunner().invoke(app, args).exit_code in (0, 1)


def test_overlay_draws_no_cloud_without_a_pose_and_uses_the_distortion(tiny_scene):
    from m23d_infer.overlay import draw_overlay
    from m23d_infer.result import Registration

    image, cloud, K = tiny_scene
    T = np.eye(4)
    T[2, 3] = 0.5
    kw = dict(pixels=np.zeros((0, 2)), points=np.zeros((0, 3)), scores=np.zeros(0), inliers=np.zeros(0, bool))
    none = draw_overlay(image, cloud, K, Registration(T_cam_from_cloud=np.eye(4), success=False, reason="x", **kw))
    dimmed = (image.astype(np.float32) * 0.6).astype(np.uint8)
    np.testing.assert_array_equal(none[30:], dimmed[30:])  # below the label: the image alone
    posed = Registration(T_cam_from_cloud=T, success=False, reason="x", pose_found=True, **kw)
    plain = draw_overlay(image, cloud, K, posed)
    assert (plain[30:] != dimmed[30:]).any()
    np.testing.assert_array_equal(draw_overlay(image, cloud, K, posed, dist=np.zeros(5)), plain)
    assert (draw_overlay(image, cloud, K, posed, dist=np.array([0.3, 0.1, 0, 0, 0])) != plain).any()


def test_user_errors_turn_a_file_system_refusal_into_one_line(capsys):
    import pytest
    import typer

    from m23d.cli.common import USER_ERROR_EXIT, user_errors

    @user_errors
    def write_somewhere():
        raise PermissionError(13, "Permission denied", "/read-only/out.json")

    with pytest.raises(typer.Exit) as info:
        write_somewhere()
    assert info.value.exit_code == USER_ERROR_EXIT
    assert capsys.readouterr().err.strip() == "error: /read-only/out.json: Permission denied"
