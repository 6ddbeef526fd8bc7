"""Readers: round trips and one InputFileError per kind of bad file."""

import json

import cv2
import numpy as np
import open3d as o3d
import pytest

from m23d_infer.errors import InputFileError
from m23d_infer.io import readers as rd


@pytest.fixture
def rgb():
    return np.random.default_rng(0).integers(0, 256, (24, 32, 3), dtype=np.uint8)


def test_image_round_trips(tmp_path, rgb):
    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    np.testing.assert_array_equal(rd.read_image(tmp_path / "a.png"), rgb)
    grey16 = (np.arange(24 * 32, dtype=np.uint16) * 80).reshape(24, 32)
    cv2.imwrite(str(tmp_path / "g.png"), grey16)
    g = rd.read_image(tmp_path / "g.png")
    assert g.dtype == np.uint16 and np.array_equal(g, grey16)
    rgba = np.concatenate([rgb, np.full((24, 32, 1), 9, np.uint8)], 2)
    cv2.imwrite(str(tmp_path / "c.png"), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    np.testing.assert_array_equal(rd.read_image(tmp_path / "c.png"), rgba)
    smooth = np.zeros((24, 32, 3), np.uint8)
    smooth[..., 0] = 200  # red: BGR/RGB order is visible after JPEG
    smooth[..., 1] = np.arange(32, dtype=np.uint8)[None] * 4
    cv2.imwrite(str(tmp_path / "j.jpg"), cv2.cvtColor(smooth, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 100])
    j = rd.read_image(tmp_path / "j.jpg")
    assert j.shape == smooth.shape and np.abs(j.astype(int) - smooth).mean() < 4


def _palette_png(path):
    """A 2x2 palette (colour type 3) PNG written by hand: red, green / blue, red."""
    import struct
    import zlib

    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)

    raw = b"\x00\x00\x01" + b"\x00\x02\x00"
    png = (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", 2, 2, 8, 3, 0, 0, 0))
        + chunk(b"PLTE", bytes([255, 0, 0, 0, 255, 0, 0, 0, 255]))
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )
    path.write_bytes(png)


def test_palette_png(tmp_path):
    _palette_png(tmp_path / "p.png")
    img = rd.read_image(tmp_path / "p.png")
    assert img.shape == (2, 2, 3)
    assert img[0, 0].tolist() == [255, 0, 0] and img[0, 1].tolist() == [0, 255, 0]
    assert img[1, 0].tolist() == [0, 0, 255]


def test_image_errors(tmp_path, rgb):
    with pytest.raises(InputFileError, match="not found"):
        rd.read_image(tmp_path / "missing.png")
    with pytest.raises(InputFileError, match=r"supported: \.png"):
        rd.read_image(tmp_path / "a.gif")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(InputFileError, match="empty"):
        rd.read_image(tmp_path / "empty.png")
    (tmp_path / "junk.png").write_bytes(b"hello world, not a png")
    with pytest.raises(InputFileError, match="junk.png: not a readable image"):
        rd.read_image(tmp_path / "junk.png")
    ok, buf = cv2.imencode(".png", rgb)
    (tmp_path / "cut.png").write_bytes(buf.tobytes()[: len(buf) // 2])
    with pytest.raises(InputFileError, match="truncated"):
        rd.read_image(tmp_path / "cut.png")
    ok, buf = cv2.imencode(".jpg", rgb)
    (tmp_path / "cut.jpg").write_bytes(buf.tobytes()[: len(buf) // 2])
    with pytest.raises(InputFileError, match="truncated"):
        rd.read_image(tmp_path / "cut.jpg")
    (tmp_path / "d.png").mkdir()
    with pytest.raises(InputFileError, match="directory"):
        rd.read_image(tmp_path / "d.png")


def test_depth(tmp_path):
    mm = np.array([[0, 1000, 2500], [65535, 6000, 1]], np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), mm)
    d = rd.read_depth(tmp_path / "d.png", 1000.0)
    assert d.dtype == np.float32
    np.testing.assert_allclose(d, [[0, 1, 2.5], [0, 6, 0.001]], rtol=1e-6)
    np.save(tmp_path / "f.npy", np.array([[1.5, np.nan], [-1, 2]], np.float32))
    np.testing.assert_allclose(rd.read_depth(tmp_path / "f.npy"), [[1.5, 0], [0, 2]])
    cv2.imwrite(str(tmp_path / "c.png"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(InputFileError, match="one channel"):
        rd.read_depth(tmp_path / "c.png")
    with pytest.raises(InputFileError, match="supported"):
        rd.read_depth(tmp_path / "d.jpg")


def test_cloud_round_trips(tmp_path):
    pts = np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32)
    rd.write_cloud_ply(tmp_path / "c.ply", pts, colors=np.zeros((50, 3), np.uint8))
    np.testing.assert_allclose(rd.read_cloud(tmp_path / "c.ply"), pts, atol=1e-6)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    o3d.io.write_point_cloud(str(tmp_path / "c.pcd"), pc)
    np.testing.assert_allclose(rd.read_cloud(tmp_path / "c.pcd"), pts, atol=1e-6)
    np.savetxt(tmp_path / "c.xyz", np.concatenate([pts, np.ones((50, 3))], 1))
    np.testing.assert_allclose(rd.read_cloud(tmp_path / "c.xyz"), pts, atol=1e-6)
    np.savetxt(tmp_path / "c.txt", pts, delimiter=",")
    np.testing.assert_allclose(rd.read_cloud(tmp_path / "c.txt"), pts, atol=1e-6)
    np.save(tmp_path / "c.npy", pts.astype(np.float64))
    out = rd.read_cloud(tmp_path / "c.npy")
    assert out.dtype == np.float64 and out.shape == (50, 3)


def test_geo_referenced_cloud_keeps_its_precision(tmp_path):
    """UTM-like coordinates (~5e6 m) survive reading to the millimetre (float32 would step by 0.5 m)."""
    pts = np.random.default_rng(2).uniform(0, 5, size=(40, 3)) + [512345.678, 5123456.789, 312.5]
    rd.write_cloud_ply(tmp_path / "utm.ply", pts)
    np.save(tmp_path / "utm.npy", pts)
    for name in ("utm.ply", "utm.npy"):
        np.testing.assert_allclose(rd.read_cloud(tmp_path / name), pts, rtol=0, atol=1e-6)


def test_cloud_errors(tmp_path):
    pts = np.random.default_rng(1).normal(size=(50, 3))
    with pytest.raises(InputFileError, match="not found"):
        rd.read_cloud(tmp_path / "none.ply")
    with pytest.raises(InputFileError, match=r"\.ply, \.pcd"):
        rd.read_cloud(tmp_path / "c.obj")
    (tmp_path / "e.ply").write_bytes(b"")
    with pytest.raises(InputFileError, match="empty"):
        rd.read_cloud(tmp_path / "e.ply")
    (tmp_path / "j.ply").write_bytes(b"garbage garbage")
    with pytest.raises(InputFileError, match="not a PLY"):
        rd.read_cloud(tmp_path / "j.ply")
    rd.write_cloud_ply(tmp_path / "c.ply", pts)
    data = (tmp_path / "c.ply").read_bytes()
    (tmp_path / "h.ply").write_bytes(data[:40])
    with pytest.raises(InputFileError, match="header"):
        rd.read_cloud(tmp_path / "h.ply")
    (tmp_path / "t.ply").write_bytes(data[: len(data) - 300])
    with pytest.raises(InputFileError, match="t.ply: PLY file is truncated"):
        rd.read_cloud(tmp_path / "t.ply")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.io.write_point_cloud(str(tmp_path / "a.ply"), pc, write_ascii=True)
    lines = (tmp_path / "a.ply").read_text().splitlines()
    (tmp_path / "ta.ply").write_text("\n".join(lines[:-10]) + "\n")
    with pytest.raises(InputFileError, match="truncated"):
        rd.read_cloud(tmp_path / "ta.ply")
    np.testing.assert_allclose(rd.read_cloud(tmp_path / "a.ply"), pts, atol=1e-5)
    for ascii_ in (False, True):
        o3d.io.write_point_cloud(str(tmp_path / "a.pcd"), pc, write_ascii=ascii_)
        data = (tmp_path / "a.pcd").read_bytes()
        (tmp_path / "tp.pcd").write_bytes(data[: len(data) - 300])
        with pytest.raises(InputFileError, match="tp.pcd"):
            rd.read_cloud(tmp_path / "tp.pcd")
    np.save(tmp_path / "t.npy", pts)
    (tmp_path / "t2.npy").write_bytes((tmp_path / "t.npy").read_bytes()[:300])
    with pytest.raises(InputFileError, match="npy"):
        rd.read_cloud(tmp_path / "t2.npy")
    np.save(tmp_path / "w.npy", pts[:, :2])
    with pytest.raises(InputFileError, match="x y z"):
        rd.read_cloud(tmp_path / "w.npy")
    (tmp_path / "r.xyz").write_text("1 2 3\n4 5\n")
    with pytest.raises(InputFileError, match="different numbers"):
        rd.read_cloud(tmp_path / "r.xyz")
    (tmp_path / "s.txt").write_text("a b c\n")
    with pytest.raises(InputFileError, match="numbers"):
        rd.read_cloud(tmp_path / "s.txt")
    (tmp_path / "b.txt").write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(InputFileError, match="not a text file"):
        rd.read_cloud(tmp_path / "b.txt")
    with pytest.raises(InputFileError, match="does not exist"):
        rd.write_cloud_ply(tmp_path / "no" / "x.ply", pts)


def test_intrinsics(tmp_path):
    K = np.array([[585.0, 0, 320], [0, 586.0, 240], [0, 0, 1]])
    np.savetxt(tmp_path / "k.txt", K)
    np.testing.assert_array_equal(rd.read_intrinsics(tmp_path / "k.txt"), K)
    cam = o3d.camera.PinholeCameraIntrinsic(640, 480, 585.0, 586.0, 320.0, 240.0)
    o3d.io.write_pinhole_camera_intrinsic(str(tmp_path / "o3d.json"), cam)
    K2, hw = rd.read_camera(tmp_path / "o3d.json")
    np.testing.assert_allclose(K2, K) and None
    assert hw == (480, 640)
    params = o3d.camera.PinholeCameraParameters()
    params.intrinsic = cam
    params.extrinsic = np.eye(4)
    o3d.io.write_pinhole_camera_parameters(str(tmp_path / "p.json"), params)
    np.testing.assert_allclose(rd.read_intrinsics(tmp_path / "p.json"), K)
    (tmp_path / "m.json").write_text(json.dumps({"intrinsic_matrix": K.T.ravel().tolist()}))
    np.testing.assert_allclose(rd.read_intrinsics(tmp_path / "m.json"), K)
    for name, text, match in [
        ("a.txt", "1 2 3\n4 5 6\n", "3x3"),
        ("b.json", "{bad", "not valid JSON"),
        ("c.json", '{"fx": 1}', "intrinsic_matrix"),
        ("d.json", '{"intrinsic_matrix": [1, 2]}', "9 numbers"),
        ("e.txt", "nan 0 0\n0 1 0\n0 0 1\n", "NaN"),
    ]:
        (tmp_path / name).write_text(text)
        with pytest.raises(InputFileError, match=match):
            rd.read_intrinsics(tmp_path / name)
    with pytest.raises(InputFileError, match="supported"):
        rd.read_intrinsics(tmp_path / "k.yaml")


def test_pose(tmp_path):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    T[:3, 3] = [1, 2, 3]
    np.savetxt(tmp_path / "p.txt", T)
    np.testing.assert_allclose(rd.read_pose(tmp_path / "p.txt"), T, atol=1e-12)
    bad = T.copy()
    bad[0, 0] = 5
    np.savetxt(tmp_path / "s.txt", bad)
    with pytest.raises(InputFileError, match="rotation"):
        rd.read_pose(tmp_path / "s.txt")
    np.savetxt(tmp_path / "r.txt", T[:3])
    with pytest.raises(InputFileError, match="4x4"):
        rd.read_pose(tmp_path / "r.txt")
    bad = T.copy()
    bad[3, 0] = 1
    np.savetxt(tmp_path / "l.txt", bad)
    with pytest.raises(InputFileError, match="last row"):
        rd.read_pose(tmp_path / "l.txt")
