"""The 2D3D-MATR metadata reader (runtime side, no torch)."""

import os
import pickle

import cv2
import numpy as np
import pytest

from m23d_infer.dataset import (
    METADATA_KEYS,
    check_files,
    load_pair,
    metadata_root,
    read_depth,
    read_metadata,
    write_metadata,
)
from m23d_infer.errors import DataError, InputFileError


def _entry(i=0, scene="chess"):
    T = np.eye(4)
    T[:3, 3] = [0.1 * i, 0.2, 0.3]
    return {
        "scene_name": scene,
        "image_file": f"{scene}/seq-01/frame-{i:06d}.color.png",
        "depth_file": f"{scene}/seq-01/frame-{i:06d}.depth.png",
        "cloud_file": f"{scene}/seq-01/fragment-000.npy",
        "overlap": 0.5 + 0.01 * i,
        "cloud_to_image": T,
    }


def _make_root(root, entries, H=6, W=8):
    for e in entries:
        (root / e["scene_name"] / "seq-01").mkdir(parents=True, exist_ok=True)
        np.savetxt(root / e["scene_name"] / "camera-intrinsics.txt", [[10, 0, 3.5], [0, 10, 2.5], [0, 0, 1]])
        img = np.zeros((H, W, 3), np.uint8)
        img[..., 0] = 200  # red in RGB
        cv2.imwrite(str(root / e["image_file"]), img[..., ::-1])
        d = np.full((H, W), 1500, np.uint16)
        d[0, 0] = 65535  # 7-Scenes "no depth"
        d[0, 1] = 0
        cv2.imwrite(str(root / e["depth_file"]), d)
        np.save(root / e["cloud_file"], np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32))


def test_metadata_round_trip(tmp_path):
    entries = [_entry(i) for i in range(3)]
    entries[1]["extra"] = "kept"
    write_metadata(tmp_path / "metadata" / "train.pkl", entries)
    back = read_metadata(tmp_path / "metadata" / "train.pkl")
    assert len(back) == 3
    for a, b in zip(entries, back):
        assert set(METADATA_KEYS) <= set(b)
        for k in ("scene_name", "image_file", "depth_file", "cloud_file"):
            assert a[k] == b[k]
        assert b["overlap"] == pytest.approx(a["overlap"])
        np.testing.assert_array_equal(a["cloud_to_image"], b["cloud_to_image"])
    assert back[1]["extra"] == "kept"
    assert not [p for p in (tmp_path / "metadata").iterdir() if p.suffix == ".tmp"]


def test_reads_a_plain_2d3dmatr_style_pickle(tmp_path):
    # as the reference code writes them: a list of dicts with numpy arrays and numpy floats
    e = _entry()
    e["overlap"] = np.float64(0.7)
    with open(tmp_path / "test.pkl", "wb") as f:
        pickle.dump([e], f)
    assert read_metadata(tmp_path / "test.pkl")[0]["overlap"] == pytest.approx(0.7)


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_bad_metadata(tmp_path):
    with pytest.raises(InputFileError, match="not found"):
        read_metadata(tmp_path / "nope.pkl")
    (tmp_path / "junk.pkl").write_bytes(b"\x00\x01garbage")
    with pytest.raises(InputFileError):
        read_metadata(tmp_path / "junk.pkl")
    with open(tmp_path / "dict.pkl", "wb") as f:
        pickle.dump({"a": 1}, f)
    with pytest.raises(DataError, match="list"):
        read_metadata(tmp_path / "dict.pkl")
    e = _entry()
    del e["cloud_to_image"]
    with open(tmp_path / "keys.pkl", "wb") as f:
        pickle.dump([e], f)
    with pytest.raises(DataError, match="cloud_to_image"):
        read_metadata(tmp_path / "keys.pkl")
    for key, value, match in (
        ("overlap", None, "overlap must be a number"),
        ("cloud_to_image", "eye", "4x4 matrix"),
        ("cloud_to_image", [[1, 0], [0, 1, 0]], "4x4 matrix"),
    ):
        with open(tmp_path / "values.pkl", "wb") as f:
            pickle.dump([{**_entry(), key: value}], f)
        with pytest.raises(DataError, match=match):
            read_metadata(tmp_path / "values.pkl")
    with open(tmp_path / "evil.pkl", "wb") as f:
        pickle.dump([_Evil()], f)
    with pytest.raises(InputFileError, match="refusing"):
        read_metadata(tmp_path / "evil.pkl")


def test_metadata_root():
    assert metadata_root("/data/x/metadata/train.pkl").name == "x"
    assert metadata_root("/data/x/train.pkl").name == "x"


def test_load_pair(tmp_path):
    entries = [_entry(0), _entry(1)]
    _make_root(tmp_path, entries)
    cache = {}
    p = load_pair(entries[1], tmp_path, cache)
    assert (
        p.image.shape == (6, 8, 3) and p.image.dtype == np.uint8 and p.image[0, 0, 0] == 200 and p.image[0, 0, 2] == 0
    )
    assert p.depth.dtype == np.float32 and p.depth[2, 2] == pytest.approx(1.5)
    assert p.depth[0, 0] == 0 and p.depth[0, 1] == 0  # 65535 and 0 mean no depth
    assert p.cloud.shape == (50, 3) and p.cloud.dtype == np.float64
    assert p.K[0, 0] == 10 and "chess" in cache
    np.testing.assert_array_equal(p.T_cam_from_cloud, entries[1]["cloud_to_image"])
    assert p.scene_name == "chess" and p.overlap == pytest.approx(0.51)
    check_files(entries, tmp_path)


def test_missing_file_is_named(tmp_path):
    entries = [_entry(0), _entry(1)]
    _make_root(tmp_path, entries)
    (tmp_path / entries[1]["depth_file"]).unlink()
    with pytest.raises(DataError, match="frame-000001.depth.png"):
        check_files(entries, tmp_path)
    with pytest.raises(DataError, match="frame-000001.depth.png"):
        load_pair(entries[1], tmp_path)


def test_read_depth_rejects_8bit(tmp_path):
    cv2.imwrite(str(tmp_path / "d.png"), np.zeros((4, 4), np.uint8))
    with pytest.raises(InputFileError, match="16-bit"):
        read_depth(tmp_path / "d.png")
