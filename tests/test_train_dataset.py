"""Training samples: augmentation keeps the ground truth consistent; randomness is reproducible."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from m23d.train.config import TrainConfig
from m23d.train.dataset import PairDataset, augmentation_transform, find_split, rotation_matrix, thicken
from m23d.train.toy_data import write_box_room_split
from m23d_infer.config import get_config


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_box_room_split(tmp_path_factory.mktemp("toyds"), num_train=2, num_val=1, num_points=1500, seed=4)


def test_augmentation_transform_is_rigid_about_the_centroid():
    cfg = TrainConfig(aug_translation_std=0.0)
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(100, 3)) + [3.0, -1.0, 2.0]
    A = augmentation_transform(cloud, cfg, rng)
    R = A[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    moved = cloud @ R.T + A[:3, 3]
    assert np.allclose(moved.mean(0), cloud.mean(0))  # rotation about the centroid, no translation here
    # at most 0.1*pi/sqrt(3) per axis
    lim = cfg.aug_rotation_rad
    for angles in ([lim, 0, 0], [0, -lim, 0], [0, 0, lim]):
        assert np.isclose(np.degrees(np.arccos((np.trace(rotation_matrix(np.array(angles))) - 1) / 2)), np.degrees(lim))


def test_augmented_sample_keeps_the_ground_truth(toy):
    cfg = get_config("tiny")
    tc = TrainConfig(points_cap=1500, aug_noise=0.0)
    plain = PairDataset(find_split(toy, "train"), cfg, tc, neighbor_limits=(4, 10, 26, 40), augment=False)
    aug = PairDataset(find_split(toy, "train"), cfg, tc, neighbor_limits=(4, 10, 26, 40), augment=True)
    a, b = plain.load(0, 0), aug.load(0, 0)
    assert not np.allclose(a.T_cam_from_cloud, b.T_cam_from_cloud)
    # the camera-frame cloud is (up to re-voxelisation) the same: GT pairs survive the augmentation
    assert len(b.fine_gt) > 0.8 * len(a.fine_gt) > 100
    assert len(b.coarse_gt) > 0.7 * len(a.coarse_gt) > 10
    cam_a = a.pcd_geom.points_cam.numpy()
    cam_b = b.pcd_geom.points_cam.numpy()
    assert np.allclose(cam_a.mean(0), cam_b.mean(0), atol=0.05)
    # same (seed, epoch, index) -> same sample; another epoch -> another augmentation
    again = aug.load(0, 0)
    assert np.array_equal(again.pyramid.points[0], b.pyramid.points[0])
    assert not np.array_equal(aug.load(0, 1).pyramid.points[0], b.pyramid.points[0])


def test_sample_inputs_fit_the_matcher(toy):
    from m23d.models import build_matcher

    cfg = get_config("tiny")
    ds = PairDataset(find_split(toy, "val"), cfg, TrainConfig(points_cap=1500), neighbor_limits=(4, 10, 26, 40))
    s = ds.load(0)
    assert s.image.shape == (1, 1, 160, 160)
    assert len(s.points) == cfg.points.num_stages and s.points[0].shape[0] <= 1500
    with torch.no_grad():
        img_coarse, img_fine, pcd_coarse, pcd_fine = build_matcher(cfg)(*s.graph_inputs())
    assert img_coarse.shape[0] == s.image_patches.num_nodes == len(s.img_node_valid)
    assert pcd_coarse.shape[0] == s.point_patches.num_nodes
    assert int(s.coarse_gt.img_nodes.max()) < img_coarse.shape[0]
    assert int(s.fine_gt.pixels.max()) < img_fine.shape[2] * img_fine.shape[3]
    assert int(s.fine_gt.points.max()) < pcd_fine.shape[0]


def test_capped_split_spreads_over_every_scene(tmp_path):
    from m23d_infer.errors import ConfigError

    # five pairs, one scene each: a cap of 3 takes the first, the middle and the last scene, not the first three
    toy5 = write_box_room_split(tmp_path / "toy5", num_train=5, num_val=0, height=64, width=64, num_points=300)
    cfg = get_config("tiny")
    capped = PairDataset(find_split(toy5, "train"), cfg, TrainConfig(), max_pairs=3)
    assert [e["scene_name"] for e in capped.entries] == ["scene-000", "scene-002", "scene-004"]
    assert len(PairDataset(find_split(toy5, "train"), cfg, TrainConfig(), max_pairs=50)) == 5
    with pytest.raises(ConfigError, match="max_pairs"):
        PairDataset(find_split(toy5, "train"), cfg, TrainConfig(), max_pairs=0)
    with pytest.raises(ConfigError, match="max_val_pairs"):
        TrainConfig(max_val_pairs=0)


def test_train_config_of_checkpoint_reads_the_saved_one_else_defaults(tiny_checkpoint, tmp_path):
    from m23d.models import load_checkpoint, save_checkpoint

    ck = load_checkpoint(tiny_checkpoint[0])  # weights only: the defaults, resolved for its matcher config
    assert TrainConfig.of_checkpoint(ck) == TrainConfig().resolve(ck.config)
    saved = TrainConfig(mask_strategy="none", lr=3e-5)
    path = save_checkpoint(
        tmp_path / "t.pt", ck.matcher, ck.neighbor_limits, train_state={"train_config": saved.to_dict()}
    )
    got = TrainConfig.of_checkpoint(load_checkpoint(path))
    assert got == saved.resolve(ck.config) and got.lr == 3e-5 and got.mask_strategy == "none"


def test_require_split_names_what_is_missing(tmp_path):
    from m23d.train.dataset import require_split
    from m23d_infer.errors import DataError

    (tmp_path / "metadata").mkdir()
    (tmp_path / "metadata" / "val.pkl").write_bytes(b"")
    assert require_split(tmp_path, "val") == tmp_path / "metadata" / "val.pkl"
    with pytest.raises(DataError, match=r"no train\.pkl in .* \(nor in .*metadata\)"):
        require_split(tmp_path, "train")


def test_heading_augmentation_turns_about_the_cloud_vertical_and_leaves_other_runs_unchanged():
    cloud = np.random.default_rng(1).normal(size=(200, 3)) + [0.5, 0.2, 2.0]
    plain = augmentation_transform(cloud, TrainConfig(), np.random.default_rng(7))
    same = augmentation_transform(cloud, TrainConfig(aug_yaw_rad=0.0), np.random.default_rng(7))
    assert np.array_equal(plain, same)  # no heading turn: the same draws as before the option existed
    still = TrainConfig(aug_rotation_rad=0.0, aug_translation_std=0.0, aug_yaw_rad=np.pi)
    yaws = []
    for seed in range(200):
        A = augmentation_transform(cloud, still, np.random.default_rng(seed))
        R = A[:3, :3]
        assert np.allclose(R @ [0, 1, 0], [0, 1, 0])  # a turn about y only
        assert np.allclose((cloud @ R.T + A[:3, 3]).mean(0), cloud.mean(0))  # about the centroid
        yaws.append(np.arctan2(R[0, 2], R[0, 0]))
    assert max(yaws) > 2.8 and min(yaws) < -2.8  # the whole circle of headings is drawn


def test_thickening_noise_has_a_sigma_drawn_per_cloud_and_is_off_by_default(toy):
    cloud = np.zeros((20000, 3))
    sigmas = [thicken(cloud, 0.02, np.random.default_rng(s)).std() for s in range(40)]
    assert 0.0 <= min(sigmas) < 0.005 and 0.015 < max(sigmas) <= 0.0202  # uniform in [0, 2 cm]
    cfg = get_config("tiny")
    base = dict(points_cap=1500, aug_noise=0.0, aug_translation_std=0.0, aug_rotation_rad=0.0)
    plain = PairDataset(
        find_split(toy, "train"), cfg, TrainConfig(**base), neighbor_limits=(4, 10, 26, 40), augment=True
    )
    thick = PairDataset(
        find_split(toy, "train"),
        cfg,
        TrainConfig(**base, aug_thickness_m=0.05),
        neighbor_limits=(4, 10, 26, 40),
        augment=True,
    )
    a, b = plain.load(0, 0), thick.load(0, 0)
    assert np.array_equal(a.T_cam_from_cloud, b.T_cam_from_cloud)  # the noise moves points, not the pose
    assert not np.array_equal(a.points[0].numpy(), b.points[0].numpy())
