"""``m23d data real`` on the real frames of ../shared/realdata: a few frames of each set converted and prepared,
the splits, the pair poses checked against the depth, and the pairs loaded as training samples.

The whole module skips when ../shared/realdata is absent (a user's checkout has no ../shared). The parts that
need no real data (timestamp association, interpolation, the depth warp, the typed errors) are in
test_realdata_sync.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from m23d.data.realdata import KITCHEN_DIR, TUM_DIR

SHARED = Path(__file__).resolve().parents[2] / "shared" / "realdata"
if not ((SHARED / KITCHEN_DIR / "seq-01").is_dir() and (SHARED / TUM_DIR / "rgb.txt").is_file()):
    pytest.skip(f"the real RGB-D frames are not here ({SHARED} is absent)", allow_module_level=True)

from m23d.data.realdata import (  # noqa: E402
    KITCHEN,
    KITCHEN_TAIL,
    TUM,
    TUM_K,
    RealDataConfig,
    build_real,
    convert_kitchen,
)
from m23d_infer.dataset import check_files, load_pair, metadata_root, read_metadata  # noqa: E402
from m23d_infer.io.readers import read_depth  # noqa: E402
from m23d_infer.metrics import backproject_pixels  # noqa: E402

F = 4  # frames per fragment of the small build
CFG = RealDataConfig(max_frames=16, frames_per_fragment=F, images_per_fragment=1)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """16 frames of each set: RedKitchen train 8 (2 fragments), gap 4, val_kitchen 4; TUM 16 (4 fragments)."""
    out = tmp_path_factory.mktemp("real")
    info = build_real(SHARED, out, CFG, progress=False)
    return out, info


def test_splits_scenes_and_files(small):
    out, info = small
    assert info["kitchen"]["counts"] == {"train": 8, "gap": 4, "tail": 4}
    # RedKitchen ships every 2nd frame: train = recorded 0..14, gap 16..22, tail 24..30
    assert info["kitchen"]["train_frames"] == [0, 14] and info["kitchen"]["tail_frames"] == [24, 30]
    assert info["tum"]["converted"] == 16 and info["tum"]["abs_capture_dt_s"]["max"] < CFG.max_time_difference
    scenes = {"train": {KITCHEN}, "val_kitchen": {KITCHEN_TAIL}, "val": {TUM}}
    for split, want in scenes.items():
        rows = read_metadata(out / "metadata" / f"{split}.pkl")
        assert rows and info["pairs"][split] == len(rows)
        assert {r["scene_name"] for r in rows} == want
        assert all(r["overlap"] >= CFG.min_overlap and r["image_file"].endswith(".color.jpg") for r in rows)
        check_files(rows, out)
    # the intrinsics: RedKitchen's colour camera (its depth warped into it), the ROS default for TUM
    k_tum = np.loadtxt(out / TUM / "camera-intrinsics.txt")
    fx, fy, cx, cy = CFG.kitchen_color_camera
    k_kitchen = np.loadtxt(out / KITCHEN / "camera-intrinsics.txt")
    assert np.allclose(k_tum, TUM_K) and np.allclose(k_kitchen, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    # the tail's frames are recorded frames 24.. (its converted frame 0 is RedKitchen frame 24)
    src = (out / "raw" / KITCHEN_TAIL / "sources.txt").read_text().split("\n")
    assert src[1] == "frame-000000 seq-01/frame-000024"


def test_kitchen_depth_warped_into_the_colour_camera(small, tmp_path):
    """The converted depth shows the source depth's surface through the colour camera's K; without a colour camera
    (kitchen_color_camera=None) the frames are copied byte for byte under 7-Scenes' one K."""
    out, _ = small
    K_src = np.loadtxt(SHARED / KITCHEN_DIR / "camera-intrinsics.txt")
    K_dst = np.loadtxt(out / KITCHEN / "camera-intrinsics.txt")
    src = read_depth(SHARED / KITCHEN_DIR / "seq-01" / "frame-000000.depth.png", 1000.0)
    dst = read_depth(out / "raw" / KITCHEN / "seq-01" / "frame-000000.depth.png", 1000.0)
    assert (dst > 0).mean() > 0.5 * (src > 0).mean()
    # each converted pixel's point, projected back into the depth camera, meets the source depth there
    v, u = np.nonzero(dst > 0)
    pts = backproject_pixels(np.stack([u, v], 1), dst[v, u], K_dst)
    us = np.rint(K_src[0, 0] * pts[:, 0] / pts[:, 2] + K_src[0, 2]).astype(int)
    vs = np.rint(K_src[1, 1] * pts[:, 1] / pts[:, 2] + K_src[1, 2]).astype(int)
    ok = (us >= 0) & (us < src.shape[1]) & (vs >= 0) & (vs < src.shape[0])
    assert ok.mean() > 0.99
    close = np.abs(src[vs[ok], us[ok]] - pts[ok, 2]) < 0.02
    assert close.mean() > 0.9
    info = convert_kitchen(
        SHARED / KITCHEN_DIR,
        tmp_path,
        RealDataConfig(max_frames=4, frames_per_fragment=4, val_kitchen=False, kitchen_color_camera=None),
        progress=False,
    )
    assert np.allclose(info["K"], K_src) and not info["depth_warped_to_color_camera"]
    copied = tmp_path / KITCHEN / "seq-01" / "frame-000000.depth.png"
    assert copied.read_bytes() == (SHARED / KITCHEN_DIR / "seq-01" / "frame-000000.depth.png").read_bytes()


def test_kitchen_colour_camera_is_more_photo_consistent_than_the_depth_camera():
    """The measurement behind ``RealDataConfig.kitchen_color_camera`` (bench/kitchen_color_camera.py) on a few
    training frames: one frame's depth points agree better in two frames' photos under the colour camera than under
    7-Scenes' one K."""
    from bench.kitchen_color_camera import consistency_cost, frame_pairs
    from m23d.data.realdata import _kitchen_frames
    from m23d_infer.io.readers import read_intrinsics

    K_depth = read_intrinsics(SHARED / KITCHEN_DIR / "camera-intrinsics.txt")
    stems = [SHARED / KITCHEN_DIR / "seq-01" / f"frame-{fr:06d}" for fr in _kitchen_frames(SHARED / KITCHEN_DIR)[:120]]
    pairs = frame_pairs(stems, gap=5, step=24, points=5000, K_depth=K_depth)
    fx, _, cx, cy = RealDataConfig().kitchen_color_camera
    colour = consistency_cost(pairs, fx, cx, cy)
    depth = consistency_cost(pairs, K_depth[0, 0], K_depth[0, 2], K_depth[1, 2])
    assert len(pairs) == 5 and colour < 0.8 * depth, (colour, depth)


def _depth_consistency(pair, T: np.ndarray, n: int = 300, window: int = 2, seed: int = 0) -> float:
    """Share of n random fragment points, moved by T and projected into the image, whose z agrees with the
    image's depth within max(5 cm, 3 % of z) at some pixel of a (2*window+1)^2 neighbourhood.

    The window allows for 7-Scenes' colour and depth cameras, whose offset the conversion does not model (only
    the colour camera's K: the image and its depth are aligned within a few pixels) and for depth edges."""
    rng = np.random.default_rng(seed)
    c = pair.cloud @ T[:3, :3].T + T[:3, 3]
    p = c @ pair.K.T
    u = np.round(p[:, 0] / p[:, 2]).astype(int)
    v = np.round(p[:, 1] / p[:, 2]).astype(int)
    h, w = pair.depth.shape
    inside = np.nonzero((c[:, 2] > 0.1) & (u >= window) & (u < w - window) & (v >= window) & (v < h - window))[0]
    inside = inside[pair.depth[v[inside], u[inside]] > 0]
    assert len(inside) >= n, "too few fragment points land on the image"
    idx = rng.choice(inside, n, replace=False)
    best = np.full(n, np.inf)
    for du in range(-window, window + 1):
        for dv in range(-window, window + 1):
            d = pair.depth[v[idx] + dv, u[idx] + du]
            best = np.minimum(best, np.where(d > 0, np.abs(c[idx, 2] - d), np.inf))
    return float(np.mean(best < np.maximum(0.05, 0.03 * c[idx, 2])))


def _perturbed(T: np.ndarray, deg: float = 5.0, shift: float = 0.1) -> np.ndarray:
    a = np.radians(deg)
    D = np.eye(4)
    D[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    D[0, 3] = shift
    return D @ T


@pytest.mark.parametrize("split", ["train", "val_kitchen", "val"])
def test_ground_truth_maps_fragment_points_onto_the_image_depth(small, split):
    out, _ = small
    rows = read_metadata(out / "metadata" / f"{split}.pkl")
    # the well-overlapping pairs (a fragment point outside the image's view is not expected to agree)
    rows = [r for r in rows if r["overlap"] >= 0.7][:6]
    assert rows
    cache: dict = {}
    for r in rows:
        pair = load_pair(r, out, cache)
        assert pair.image.shape == (480, 640, 3) and pair.depth.shape == (480, 640)
        good = _depth_consistency(pair, pair.T_cam_from_cloud)
        bad = _depth_consistency(pair, _perturbed(pair.T_cam_from_cloud))
        # measured on this build: >= 0.99 (RedKitchen), >= 0.96 (TUM); 5 deg + 10 cm off: <= 0.33, <= 0.67.
        # (On the full build's 25-frame fragments: median 0.88 / 0.82 / 0.74, TUM's lowest 0.65: occlusion, depth
        # noise at 3-4 m, and ground-truth / rolling-shutter error under TUM rpy's fast rotation.)
        assert good >= 0.75, (r["image_file"], r["cloud_file"], good)
        assert good >= bad + 0.2, (r["image_file"], r["cloud_file"], good, bad)


def test_pairs_load_as_lite_training_samples(small):
    pytest.importorskip("torch")
    from m23d.train.config import TrainConfig
    from m23d.train.dataset import PairDataset
    from m23d_infer.config import lite_config
    from m23d_infer.preprocess.pyramid import calibrate_neighbor_limits

    out, _ = small
    cfg = lite_config()
    train = PairDataset(out / "metadata" / "train.pkl", cfg, TrainConfig(), augment=True)
    assert metadata_root(train.metadata) == out.resolve()
    limits = calibrate_neighbor_limits(train.calibration_clouds(2), cfg.points)
    for split in ("train", "val"):
        ds = PairDataset(
            out / "metadata" / f"{split}.pkl", cfg, TrainConfig(), neighbor_limits=limits, augment=split == "train"
        )
        s = ds.load(0)
        assert tuple(s.image.shape) == (1, 1, cfg.image_height, cfg.image_width)  # 480x640 -> 120x160
        assert s.img_node_valid.mean() > 0.5 and len(s.fine_gt) > 100 and len(s.coarse_gt) > 5
