"""End to end on a real photo: the bundled model registers a pair of the real validation split (TUM fr1/rpy,
a room and a camera never trained on) with the right pose.

The pair is built here from ``../shared/realdata`` exactly as ``m23d data real`` builds the real val split (its
first 50 converted frames: two fragments of 25 frames with five images each), and the one with the largest
overlap is registered through the public API, from the image alone and, as an RGB-D camera would, with its depth
(``depth_pose``). Skips without ``../shared`` (a user's checkout has none).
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


@pytest.fixture(scope="module")
def real_val_pair(tmp_path_factory):
    from m23d.data.realdata import RealDataConfig, build_real
    from m23d_infer.dataset import load_pair, metadata_root, read_metadata

    root = tmp_path_factory.mktemp("real")
    build_real(SHARED, root, RealDataConfig(max_frames=50, val_kitchen=False), progress=False)
    pkl = root / "metadata" / "val.pkl"
    entry = max(read_metadata(pkl), key=lambda e: e["overlap"])
    return entry, load_pair(entry, metadata_root(pkl))


def _register_right(entry_pair, options: dict) -> None:
    from m23d_infer import Registrar
    from m23d_infer.metrics import MetricConfig, rmse

    entry, pair = entry_pair
    depth = pair.depth if options.get("depth_pose") else None
    reg = Registrar().register(pair.image, pair.cloud, pair.K, depth=depth, **options)
    assert reg.success, reg.reason
    error = rmse(pair.cloud, reg.T_cam_from_cloud, pair.T_cam_from_cloud)
    assert error < MetricConfig.rmse_threshold, f"RMSE {error:.3f} m on {entry['image_file']}"
