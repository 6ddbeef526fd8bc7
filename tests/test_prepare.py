"""Pair preparation: fusion, overlap, pair selection, the metadata written, bad input."""

import numpy as np
import pytest
from typer.testing import CliRunner

from m23d.data.prepare import (
    FragmentIndex,
    PrepareConfig,
    VoxelAccumulator,
    compute_overlap,
    fuse_fragment,
    fuse_fragment_tsdf,
    prepare,
)
from m23d.data.synth.camera import backproject_depth, intrinsics_for_size
from m23d_infer.dataset import load_pair, read_metadata
from m23d_infer.errors import DataError
from m23d_infer.preprocess.pyramid import voxel_downsample

H, W = 24, 32
K = intrinsics_for_size(H, W)  # fx = 26.25, cx = 15.5


def _write_frame(seq, i, depth_m, T, color=True):
    import cv2

    seq.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(seq / f"frame-{i:06d}.depth.png"), np.round(depth_m * 1000).astype(np.uint16))
    if color:
        cv2.imwrite(str(seq / f"frame-{i:06d}.color.png"), np.full((H, W, 3), 100, np.uint8))
    np.savetxt(seq / f"frame-{i:06d}.pose.txt", T)


def _translation(x):
    T = np.eye(4)
    T[0, 3] = x
    return T


def _plane_scene(root, shift, frames_per_block=2, blocks=2, name="scene"):
    """A wall at world z = 2 seen by cameras at the origin (block 0) and shifted by `shift` m along x (block 1)."""
    s = root / name
    s.mkdir(parents=True)
    np.savetxt(s / "camera-intrinsics.txt", K)
    (s / "TrainSplit.txt").write_text("sequence1\n")
    (s / "TestSplit.txt").write_text("")
    depth = np.full((H, W), 2.0)
    for b in range(blocks):
        for k in range(frames_per_block):
            _write_frame(s / "seq-01", b * frames_per_block + k, depth, _translation(shift * b))
    return s


def test_overlap_hand_built_half_covered_image():
    # image: a plane at z = 2; fragment: the back-projection of its columns u <= 15 only (same camera)
    depth = np.full((H, W), 2.0)
    pts, uv = backproject_depth(depth, K)
    frag = pts[uv[:, 0] <= 15]
    # pixel pitch at 2 m is 2 / 26.25 = 7.6 cm > 3.75 cm, so exactly the columns u <= 15 are covered;
    # the overlap samples every 2nd pixel: even u in 0..30 (16 values), covered: 0..14 (8 values)
    img_pts, _ = backproject_depth(depth, K, stride=2)
    ov = compute_overlap(img_pts, np.eye(4), FragmentIndex(frag, 0.0375))
    assert ov == pytest.approx(8 / 16)
    # the same fragment expressed in another frame, with the matching transform: same overlap
    T = np.eye(4)
    T[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    T[:3, 3] = [0.3, -1.0, 5.0]
    frag_other = frag @ T[:3, :3].T + T[:3, 3]
    assert compute_overlap(img_pts, T, FragmentIndex(frag_other, 0.0375)) == pytest.approx(0.5)
    assert compute_overlap(np.zeros((0, 3)), np.eye(4), FragmentIndex(frag, 0.0375)) == 0.0


def test_voxel_accumulator_equals_voxel_downsample():
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 1.5, (20000, 3))
    acc = VoxelAccumulator(0.1)
    for chunk in np.array_split(pts, 7):
        acc.add(chunk)
    np.testing.assert_allclose(acc.result(), voxel_downsample(pts, 0.1), atol=1e-6)
    # fused fragments are already on the runtime's voxel grid: re-voxelising changes nothing
    again = voxel_downsample(acc.result(), 0.1)
    np.testing.assert_allclose(again, acc.result(), atol=1e-6)


def test_fragment_is_in_the_first_frames_camera_frame():
    depth = np.full((H, W), 2.0)
    T0 = _translation(5.0)
    pts = fuse_fragment([depth, depth], [T0, T0 @ _translation(0.1)], K, 0.025, 6.0)
    assert np.allclose(pts[:, 2], 2.0, atol=1e-6)  # the wall is 2 m in front of camera 0
    half = (W - 1) / 2 / K[0, 0] * 2.0
    assert pts[:, 0].min() == pytest.approx(-half, abs=0.03) and pts[:, 0].max() == pytest.approx(half + 0.1, abs=0.03)


@pytest.mark.parametrize("min_overlap, expected_pairs", [(0.6, 2), (0.3, 4)])
def test_pair_selection_hand_built(tmp_path, min_overlap, expected_pairs):
    shift = 16 * 2.0 / K[0, 0]  # 16 pixel pitches at 2 m: block 1 sees half of what block 0 sees
    _plane_scene(tmp_path / "raw", shift=shift)
    cfg = PrepareConfig(frames_per_fragment=2, image_offset=0, min_overlap=min_overlap)
    rep = prepare(tmp_path / "raw", tmp_path / "out", cfg, progress=False)
    rows = read_metadata(tmp_path / "out" / "metadata" / "train.pkl")
    assert rep.pairs == {"train": expected_pairs} and len(rows) == expected_pairs  # TestSplit.txt is empty
    by = {(r["cloud_file"], r["image_file"]): r for r in rows}
    diag = by[("scene/seq-01/fragment-000.npy", "scene/seq-01/frame-000000.color.png")]
    assert diag["overlap"] == pytest.approx(1.0)
    assert np.allclose(diag["cloud_to_image"], np.eye(4))
    if expected_pairs == 4:
        cross = by[("scene/seq-01/fragment-000.npy", "scene/seq-01/frame-000002.color.png")]
        # even columns u = 0..14 of image 1 (8 of 16) fall on fragment 0's points
        assert cross["overlap"] == pytest.approx(0.5)
        # cloud_to_image = inv(T_world_from_image) @ T_world_from_fragment
        assert np.allclose(cross["cloud_to_image"], np.linalg.inv(_translation(shift)))
    # the output is self-contained and loads
    p = load_pair(diag, tmp_path / "out")
    assert p.image.shape == (H, W, 3) and np.allclose(p.depth, 2.0) and np.allclose(p.K, K)
    assert not list((tmp_path / "out").rglob("*.tmp"))


def test_missing_and_corrupt_depth_are_skipped_and_reported(tmp_path):
    s = _plane_scene(tmp_path / "raw", shift=0.0, frames_per_block=3)
    (s / "seq-01" / "frame-000001.depth.png").unlink()
    (s / "seq-01" / "frame-000004.depth.png").write_bytes(b"not a png")
    rep = prepare(
        tmp_path / "raw", tmp_path / "out", PrepareConfig(frames_per_fragment=3, image_offset=0), progress=False
    )
    files = [x["file"] for x in rep.skipped]
    assert any(f.endswith("frame-000001.depth.png") for f in files)
    assert any(f.endswith("frame-000004.depth.png") for f in files)
    assert rep.pairs["train"] == 4


def test_not_a_layout_names_the_expected_file(tmp_path):
    with pytest.raises(DataError, match="frame-000000.pose.txt"):
        prepare(tmp_path, tmp_path / "out", progress=False)
    s = _plane_scene(tmp_path / "raw", shift=0.0)
    (s / "camera-intrinsics.txt").unlink()
    with pytest.raises(DataError, match="camera-intrinsics.txt"):
        prepare(tmp_path / "raw", tmp_path / "out", progress=False)
    np.savetxt(s / "camera-intrinsics.txt", K)
    (s / "TrainSplit.txt").unlink()
    (s / "TestSplit.txt").unlink()
    with pytest.raises(DataError, match="TrainSplit.txt"):
        prepare(tmp_path / "raw", tmp_path / "out", progress=False)
    assert not (tmp_path / "out" / "metadata").exists()  # nothing half-written


def test_cli_prepare_bad_input_exit_code_2(tmp_path):
    from m23d.cli.data_cmds import data_app

    res = CliRunner().invoke(data_app, ["prepare", str(tmp_path), str(tmp_path / "out"), "--quiet"])
    assert res.exit_code == 2
    assert "frame-000000.pose.txt" in res.output and "Traceback" not in res.output
    _plane_scene(tmp_path / "raw", shift=0.1)
    res = CliRunner().invoke(data_app, ["prepare", str(tmp_path / "raw"), str(tmp_path / "o2"), "--fusion", "mesh"])
    assert res.exit_code == 2 and "--fusion must be one of voxel, tsdf" in res.output
    res = CliRunner().invoke(data_app, ["real", str(tmp_path / "o3"), "--shared", str(tmp_path), "--fusion", "mesh"])
    assert res.exit_code == 2 and "--fusion must be one of voxel, tsdf" in res.output


def test_tiny_benchmark_recipe_builds_all_splits(tmp_path):
    import json

    from m23d.data.benchmark import BenchmarkRecipe, build_benchmark

    recipe = BenchmarkRecipe(name="tiny-bench", scenes=(1, 1, 1), frames_per_sequence=50, height=24, width=32)
    info = build_benchmark(tmp_path / "b", recipe, progress=False)
    assert set(info["pairs"]) == {"train", "val", "test"} and all(v > 0 for v in info["pairs"].values())
    assert not (tmp_path / "b" / "raw").exists()
    assert json.loads((tmp_path / "b" / "tiny-bench.json").read_text())["scenes"]["val"] == ["val-000"]
    for split in ("train", "val", "test"):
        rows = read_metadata(tmp_path / "b" / "metadata" / f"{split}.pkl")
        assert {r["scene_name"].split("-")[0] for r in rows} == {split}
    with pytest.raises(DataError, match="already holds a build"):
        build_benchmark(tmp_path / "b", recipe, progress=False)


def test_tsdf_fusion_gives_one_surface_where_voxel_fusion_keeps_two():
    # two views of a wall at z = 2.004 (off the TSDF's cell planes, where an exact zero has no sign change), the
    # second one's depth 3 cm too far (sensor bias or a pose error)
    depth = np.full((H, W), 2.004)
    poses = [np.eye(4), _translation(0.05)]
    voxel = fuse_fragment([depth, depth + 0.03], poses, K, 0.01, 6.0)
    tsdf = fuse_fragment_tsdf([depth, depth + 0.03], poses, K, 0.01, 6.0, 0.01)
    assert np.ptp(voxel[:, 2]) > 0.025  # both shells kept
    assert np.ptp(tsdf[:, 2]) < 0.02 and abs(np.median(tsdf[:, 2]) - 2.019) < 0.01  # one surface between them
    # in the first camera's frame: where both cameras see the wall (the second is 5 cm to its right, x right)
    half = (W - 1) / 2 / K[0, 0] * 2.0
    assert -half <= tsdf[:, 0].min() and tsdf[:, 0].max() <= half + 0.05 and np.ptp(tsdf[:, 0]) > half
    # re-voxelising at the fragment voxel changes nothing, as for the voxel fusion
    np.testing.assert_allclose(voxel_downsample(tsdf, 0.01), tsdf, atol=1e-6)


def test_fusion_is_checked():
    with pytest.raises(DataError, match="--fusion must be one of voxel, tsdf"):
        PrepareConfig(fusion="mesh").check()
    with pytest.raises(DataError, match="TSDF voxel"):
        PrepareConfig(fusion="tsdf", tsdf_voxel=0.0).check()
