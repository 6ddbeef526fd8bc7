"""Own-depth pairs (m23d.data.own_depth): every frame's cloud is its own depth, in its block's first camera frame."""

import numpy as np
import pytest
from typer.testing import CliRunner

from m23d.data.own_depth import build_own_depth
from m23d.data.prepare import PrepareConfig, backproject_image, prepare
from m23d_infer.dataset import load_pair, metadata_root, read_metadata
from m23d_infer.errors import DataError
from m23d_infer.preprocess.pyramid import voxel_downsample
from tests.test_prepare import H, K, W, _translation, _write_frame

FRAMES, BLOCK = 5, 2  # blocks {0, 1}, {2, 3}, {4}


@pytest.fixture()
def prepared(tmp_path):
    """A wall 2 m ahead (its left half 2.5 m), the camera moving 0.1 m along x per frame; prepared in blocks of 2."""
    s = tmp_path / "raw" / "scene"
    s.mkdir(parents=True)
    np.savetxt(s / "camera-intrinsics.txt", K)
    (s / "TrainSplit.txt").write_text("sequence1\n")
    (s / "TestSplit.txt").write_text("")
    depth = np.full((H, W), 2.0)
    depth[:, : W // 2] = 2.5
    for i in range(FRAMES):
        _write_frame(s / "seq-01", i, depth, _translation(0.1 * i))
    cfg = PrepareConfig(frames_per_fragment=BLOCK, image_offset=0)
    prepare(tmp_path / "raw", tmp_path / "out", cfg, progress=False)
    return tmp_path / "out", tmp_path / "raw", cfg


def test_every_frame_gets_its_own_surface_in_its_blocks_first_camera_frame(prepared):
    root, raw, cfg = prepared
    assert len({e["image_file"] for e in read_metadata(root / "metadata" / "train.pkl")}) < FRAMES
    path = build_own_depth(root, "train", raw, cfg)
    assert path == root / "metadata" / "train_own.pkl"
    own = read_metadata(path)
    assert [o["image_frame"] for o in own] == list(range(FRAMES))  # every frame, not only the prepared images
    link = root / "metadata-own" / "train.pkl"  # a metadata folder of its own, its paths still relative to root
    assert metadata_root(link) == root.resolve()
    assert [o["cloud_file"] for o in read_metadata(link)] == [o["cloud_file"] for o in own]
    for o in own:
        i = o["image_frame"]
        ref = (i // BLOCK) * BLOCK
        assert o["fragment_frames"] == [ref, min(ref + BLOCK, FRAMES) - 1] and o["overlap"] == 1.0
        # x_cam_i = inv(T_world_from_i) T_world_from_ref x_ref: the camera moved 0.1 m per frame along x
        np.testing.assert_allclose(o["cloud_to_image"], _translation(-0.1 * (i - ref)), atol=1e-12)
        pair = load_pair(o, root)
        T = pair.T_cam_from_cloud
        cam = pair.cloud @ T[:3, :3].T + T[:3, 3]  # back in the image's camera: exactly its depth surface
        expected = voxel_downsample(backproject_image(pair.depth, pair.K, cfg.max_depth), cfg.voxel_size)
        np.testing.assert_allclose(cam, expected, atol=1e-5)


def test_missing_split_frames_or_depth_raise_data_error(prepared, tmp_path):
    root, raw, cfg = prepared
    with pytest.raises(DataError, match="val.pkl does not exist"):
        build_own_depth(root, "val", raw, cfg)
    with pytest.raises(DataError, match="no frames of scene"):
        build_own_depth(root, "train", tmp_path / "elsewhere", cfg)
    with pytest.raises(DataError, match="depth points"):
        build_own_depth(root, "train", raw, PrepareConfig(max_depth=1.0))  # the wall is 2 m away


def test_cli_own_depth(prepared):
    from m23d.cli.app import app

    root, raw, _ = prepared
    (root / "raw").symlink_to(raw, target_is_directory=True)  # where m23d data real keeps its frames
    r = CliRunner().invoke(app, ["data", "own-depth", str(root), "--split", "train"])
    assert r.exit_code == 0, r.output
    assert f"train_own.pkl: {FRAMES} pairs" in r.output
    elsewhere = ["data", "own-depth", str(root), "--split", "train", "--raw", str(raw)]
    assert CliRunner().invoke(app, elsewhere).exit_code == 0
    r = CliRunner().invoke(app, ["data", "own-depth", str(root), "--split", "nope"])
    assert r.exit_code == 2 and "nope.pkl does not exist" in r.output
