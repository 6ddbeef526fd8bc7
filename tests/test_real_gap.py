"""bench/real_gap.py: the alignment measure reads a cloud's distance from the image's own surface."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from m23d.bench.real_gap import _Thickened, alignment_cm, own_depth_case, own_surface, photo_ncc, pose_fit, thin
from m23d.train.toy_data import write_box_room_split
from m23d_infer.dataset import load_pair
from m23d_infer.evaluate import checked_entries


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    return write_box_room_split(tmp_path_factory.mktemp("gap"), num_train=1, num_val=1, num_points=4000, seed=3)


@pytest.fixture(scope="module")
def pair(split):
    entries, root = checked_entries(split / "val.pkl", None, 1, None, None)
    return load_pair(entries[0], root, {})


def _shifted(T, dx):
    out = np.array(T, np.float64)
    out[0, 3] += dx
    return out


def _painted(pair):
    """The pair with a colour texture on its cloud and, as its photo, that cloud rendered under the ground truth."""
    from m23d_infer.preprocess.render import point_spacing, render_cloud

    p = np.asarray(pair.cloud, np.float64)
    stripes = (np.floor(p / 0.15).astype(int).sum(axis=1) % 2) * 150 + 50  # a 15 cm 3-D checkerboard
    rgba = np.column_stack([stripes, 255 - stripes, stripes, np.full(len(p), 255)]).astype(np.uint8)
    view = render_cloud(p, rgba[:, :3], pair.T_cam_from_cloud, pair.K, pair.image.shape[:2], point_spacing(p))
    return replace(pair, cloud_colors=rgba, image=view.rgb)


def test_photo_fit_is_highest_under_the_pose_the_photo_was_taken_from(pair):
    painted = _painted(pair)
    T = painted.T_cam_from_cloud
    right, *shifted = photo_ncc(painted, [T, _shifted(T, 0.02), _shifted(T, 0.1)])
    assert right > 0.5  # below 1: the 160 px photo is compared at PHOTO_FIT_WIDTH (320 px), with its own splats
    assert all(v < 0.2 for v in shifted)
    assert photo_ncc(painted, [_shifted(T, 0.1)]) == shifted[1:]  # each pose scored alone as among others


def test_pose_fit_compares_the_record_poses_with_the_ground_truth(split, pair, tmp_path, capsys):
    import json

    T_est = _shifted(pair.T_cam_from_cloud, 0.05)
    rec = {
        "pairs": [
            {
                "image_file": pair.image_file,
                "cloud_file": pair.cloud_file,
                "T_est": T_est.tolist(),
                "rmse": 0.05,
                "registered": False,
                "registrar_success": True,
            }
        ]
    }
    (tmp_path / "rec.json").write_text(json.dumps(rec))
    assert pose_fit(str(split / "val.pkl"), 1, None, str(tmp_path / "rec.json"), str(tmp_path / "out.json")) == 0
    row = json.loads((tmp_path / "out.json").read_text())["pairs"][0]
    assert row["group"] == "accepted wrong" and "photo_gt" not in row  # the toy cloud has no colours
    assert row["depth_gt_cm"] == pytest.approx(alignment_cm(pair)) and row["depth_est_cm"] > row["depth_gt_cm"]
    assert "accepted wrong" in capsys.readouterr().out
    rec["pairs"][0]["image_file"] = "other.png"
    (tmp_path / "rec.json").write_text(json.dumps(rec))
    with pytest.raises(SystemExit, match="same --every"):
        pose_fit(str(split / "val.pkl"), 1, None, str(tmp_path / "rec.json"))


def test_alignment_is_zero_for_the_own_surface_and_follows_a_shift(pair):
    own = replace(pair, cloud=own_surface(pair).astype(np.float32), T_cam_from_cloud=np.eye(4))
    assert alignment_cm(own) < 0.05
    shifted = np.eye(4)
    shifted[2, 3] = 0.05  # 5 cm along the optical axis: about 5 cm from a surface facing the camera
    assert 2.0 < alignment_cm(replace(own, T_cam_from_cloud=shifted)) < 5.5
    assert alignment_cm(pair) < 2.0  # the toy pair's own cloud lies on its surface


def test_thickened_registrar_adds_seeded_noise_of_the_asked_sigma():
    seen = []

    class _Echo:
        info = None

        def register(self, image, cloud, K, **kwargs):
            seen.append(np.asarray(cloud, np.float64))

    cloud = np.random.default_rng(0).uniform(0, 3, (5000, 3))
    thick = _Thickened(_Echo(), 0.02)
    thick.register(None, cloud, None)
    thick.register(None, cloud, None)
    assert np.array_equal(seen[0], seen[1])  # the same cloud gets the same noise
    assert abs((seen[0] - cloud).std() - 0.02) < 0.001


def test_thin_flattens_a_noisy_plane_and_keeps_it_in_place():
    rng = np.random.default_rng(1)
    plane = np.column_stack([rng.uniform(0, 1, 4000), rng.uniform(0, 1, 4000), np.zeros(4000)])
    noisy = plane + np.column_stack([np.zeros((4000, 2)), rng.normal(0, 0.02, 4000)])
    flat = thin(noisy, 48)
    assert flat[:, 2].std() < 0.4 * noisy[:, 2].std()  # a 48-point plane fit leaves about sqrt(3/48) of the noise
    sideways = np.linalg.norm(flat[:, :2] - noisy[:, :2], axis=1)
    assert abs(flat[:, 2].mean()) < 0.005 and np.median(sideways) < 0.005  # along the normal, where it was


@pytest.mark.parametrize("frame", ["random", "stored", "camera"])
def test_own_depth_case_gives_the_surface_back_under_its_ground_truth(pair, frame):
    surface = own_surface(pair)[::50]
    cloud, T_gt = own_depth_case(surface, pair, frame, np.random.default_rng(0))
    np.testing.assert_allclose(cloud @ T_gt[:3, :3].T + T_gt[:3, 3], surface, atol=1e-4)
    if frame == "camera":
        assert np.array_equal(T_gt, np.eye(4))
    elif frame == "stored":
        assert np.array_equal(T_gt, pair.T_cam_from_cloud)
    else:
        assert not np.allclose(T_gt, np.eye(4))
    with pytest.raises(ValueError, match="frame must be one of"):
        own_depth_case(surface, pair, "world", np.random.default_rng(0))


def test_color_icp_reruns_the_coloured_icp_from_the_record_poses(tmp_path, capsys):

    import cv2

    from m23d.bench.real_gap import color_icp
    from m23d_infer.dataset import colors_path

    split = write_box_room_split(tmp_path / "s", num_train=1, num_val=1, num_points=20000, seed=3)
    entries, root = checked_entries(split / "val.pkl", None, 1, None, None)
    with pytest.raises(SystemExit, match="no colours"):
        color_icp(
            str(split / "val.pkl"),
            1,
            None,
            str(_record(tmp_path, load_pair(entries[0], root, {}))),
            ["0.02,0.04,0.968"],
        )
    painted = _painted(load_pair(entries[0], root, {}))  # its photo: the coloured cloud rendered under the truth
    np.save(colors_path(root / entries[0]["cloud_file"]), painted.cloud_colors)
    cv2.imwrite(str(root / entries[0]["image_file"]), cv2.cvtColor(painted.image, cv2.COLOR_RGB2BGR))
    rec = _record(tmp_path, painted)
    assert color_icp(str(split / "val.pkl"), 1, None, str(rec), ["0.02,0.04,0.968", "0.02,0.04,1"]) == 0
    out = capsys.readouterr().out
    assert out.count("accepted") == 2 and "1 -> 1" in out  # right before, right after, under both settings
    with pytest.raises(SystemExit, match="VOXEL,DISTANCE"):
        color_icp(str(split / "val.pkl"), 1, None, str(rec), ["0.02,0.04"])


def _record(tmp_path, pair, dx: float = 0.02):
    """An `m23d eval --out` record of one accepted pose, ``dx`` m off the ground truth."""
    import json

    path = tmp_path / "rec.json"
    rec = {"image_file": pair.image_file, "cloud_file": pair.cloud_file, "rmse": dx, "registrar_success": True}
    rec["T_est"] = _shifted(pair.T_cam_from_cloud, dx).tolist()
    path.write_text(json.dumps({"pairs": [rec]}))
    return path
