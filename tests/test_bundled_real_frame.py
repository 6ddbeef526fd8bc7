"""End to end on a real photo: the bundled model registers a pair of the real validation split (TUM fr1/rpy,
a room and a camera never trained on) with the right pose.

The pair is built here from ``../shared/realdata`` exactly as ``m23d data real`` builds the real val split (its
first 50 converted frames: two fragments of 25 frames with five images each), and the one with the largest
overlap is registered through the public API, from the image alone and, as an RGB-D camera would, with its depth
(``depth_pose``), also with the cloud's colours (its coloured ICP). The colour pose (``color_pose``) registers the
photo alone against a fragment of *other* frames coloured by ``m23d data colors`` (no image of the split colours
any fragment), on TUM and on RedKitchen (whose photos come from a camera of their own). Skips without ``../shared``
(a user's checkout has none).
"""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared" / "realdata"
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not (SHARED / "tum-fr1-rpy" / "rgb.txt").is_file(), reason=f"no real data at {SHARED}"),
]


@pytest.mark.xfail(
    strict=True,
    reason="not reached yet: on the real val split the bundled model has RR 0 % (docs/TRAINING.md); "
    "strict, so the suite fails as soon as it passes and this marker must go",
)
def test_bundled_model_registers_a_real_val_frame(real_val_pair):
    _register_right(real_val_pair, {})


def test_rgbd_pose_registers_a_real_val_frame(real_val_pair):
    _register_right(real_val_pair, {"depth_pose": True})


def test_rgbd_pose_with_the_cloud_colours_registers_a_real_val_frame(real_val_root, real_val_pair):
    from m23d.data.fragment_colors import build_fragment_colors
    from m23d_infer.dataset import load_pair

    build_fragment_colors(real_val_root, ["val"], progress=False)
    entry, _ = real_val_pair
    pair = load_pair(entry, real_val_root)  # now with the colours of its fragment's other frames
    reg = _register_right((entry, pair), {"depth_pose": True, "cloud_colors": pair.cloud_colors})
    assert reg.depth_color_shift_m is not None  # the coloured ICP ran


@pytest.mark.xfail(
    strict=True,
    reason="a near miss: the colour pose is 3-4 deg (RMSE 0.23 m; 0.19 m before its direct refinement) off the "
    "ground truth on this pair, as on most pairs of the sequence's first 50 frames (docs/BENCHMARKS.md, Photos and "
    "coloured clouds); a real val photo "
    "it registers right is examples/tum-color (tests/test_readme.py). Strict: the marker goes once it passes",
)
def test_color_pose_registers_a_real_val_photo_without_depth(real_val_root):
    from m23d.data.fragment_colors import build_fragment_colors
    from m23d_infer.dataset import load_pair, read_metadata

    build_fragment_colors(real_val_root, ["val"], progress=False)
    entries = read_metadata(real_val_root / "metadata" / "val.pkl")
    outside = [e for e in entries if not e["fragment_frames"][0] <= e["image_frame"] <= e["fragment_frames"][1]]
    entry = max(outside, key=lambda e: e["overlap"])  # a photo of another moment than the fragment's frames
    pair = load_pair(entry, real_val_root)
    _register_right((entry, pair), {"cloud_colors": pair.cloud_colors, "color_pose": True})


def test_color_pose_registers_a_redkitchen_photo_in_its_colour_camera(real_val_root):
    """A RedKitchen photo (its colour camera's K, the depth warped into it by ``m23d data real``) registers right
    against a fragment of other frames coloured through that camera. (This pair registers under the depth camera's K
    too; that the colour camera is the better model is checked in test_realdata.py.)"""
    from m23d.data.fragment_colors import build_fragment_colors
    from m23d_infer.dataset import load_pair, read_metadata

    build_fragment_colors(real_val_root, ["train"], progress=False)
    entries = read_metadata(real_val_root / "metadata" / "train.pkl")
    outside = [e for e in entries if not e["fragment_frames"][0] <= e["image_frame"] <= e["fragment_frames"][1]]
    entry = max(outside, key=lambda e: e["overlap"])
    pair = load_pair(entry, real_val_root)
    assert pair.K[0, 0] != 585.0  # the colour camera's K, not the depth camera's
    _register_right((entry, pair), {"cloud_colors": pair.cloud_colors, "color_pose": True})


@pytest.fixture(scope="module")
def real_val_root(tmp_path_factory):
    from m23d.data.realdata import RealDataConfig, build_real

    root = tmp_path_factory.mktemp("real")
    build_real(SHARED, root, RealDataConfig(max_frames=50, val_kitchen=False), progress=False)
    return root


@pytest.fixture(scope="module")
def real_val_pair(real_val_root):
    from m23d_infer.dataset import load_pair, metadata_root, read_metadata

    pkl = real_val_root / "metadata" / "val.pkl"
    entry = max(read_metadata(pkl), key=lambda e: e["overlap"])
    return entry, load_pair(entry, metadata_root(pkl))


def _register_right(entry_pair, options: dict):
    from m23d_infer import Registrar
    from m23d_infer.metrics import MetricConfig, rmse

    entry, pair = entry_pair
    depth = pair.depth if options.get("depth_pose") else None
    reg = Registrar().register(pair.image, pair.cloud, pair.K, depth=depth, **options)
    assert reg.success, reg.reason
    error = rmse(pair.cloud, reg.T_cam_from_cloud, pair.T_cam_from_cloud)
    assert error < MetricConfig.rmse_threshold, f"RMSE {error:.3f} m on {entry['image_file']}"
    return reg
