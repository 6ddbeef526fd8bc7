"""m23d.data.realdata without the real data: TUM timestamp association, trajectory interpolation, the depth
warp, the split layout and the typed errors on missing input (the tests on the real frames, which need
../shared/realdata, are in test_realdata.py)."""

from __future__ import annotations

import numpy as np
import pytest

from m23d.data.realdata import (
    KITCHEN_DIR,
    TUM_DIR,
    RealDataConfig,
    associate,
    build_real,
    convert_kitchen,
    convert_tum,
    interpolate_trajectory,
    kitchen_layout,
    quaternion_matrix,
    warp_depth,
)
from m23d_infer.errors import DataError


def test_associate_is_greedy_one_to_one_within_the_tolerance():
    first = [1.000, 1.033, 1.066, 1.100, 1.500]
    second = [1.001, 1.030, 1.045, 1.090, 1.530]
    # candidates under 0.02 s: (0,0) 1 ms, (1,1) 3 ms, (1,2) 12 ms, (3,3) 10 ms; 1.045's only partner is taken
    # by a closer match, 1.066 has nobody within 0.02 s, 1.500 / 1.530 are 30 ms apart
    assert associate(first, second, 0.02) == [(0, 0), (1, 1), (3, 3)]
    # greedy by difference, not first-come: both firsts want the one second, the nearer one gets it
    assert associate([0.000, 0.010], [0.006], 0.02) == [(1, 0)]
    # the tolerance is strict, as in associate.py
    assert associate([0.0], [0.5], 0.5) == []
    assert associate([0.0], [0.25], 0.5) == [(0, 0)]
    # an offset added to the second stream's timestamps (associate.py --offset)
    shifted = [t + 0.02 for t in second]
    assert associate(first, shifted, 0.02, offset=-0.02) == [(0, 0), (1, 1), (3, 3)]
    assert associate([], second) == [] and associate(first, []) == []


def test_associate_two_jittered_30hz_streams():
    rng = np.random.default_rng(3)
    t = 100.0 + np.arange(100) / 15.0  # every 2nd frame of a 30 Hz stream
    rgb = t + rng.uniform(-0.004, 0.004, 100)
    depth = (t + 0.012 + rng.uniform(-0.004, 0.004, 100))[::-1]  # 8-16 ms later, listed backwards
    m = associate(rgb, depth, 0.02)
    a, b = np.array(m).T
    assert len(m) == 100 and a.tolist() == list(range(100)) and b.tolist() == list(range(99, -1, -1))
    assert np.all(np.abs(rgb[a] - depth[b]) < 0.02)
    # 20 ms later instead: most pairs fall outside the tolerance, unless the offset is given
    late = depth + 0.02
    assert len(associate(rgb, late, 0.02)) < 50
    assert associate(rgb, late, 0.02, offset=-0.02) == m


def test_interpolate_trajectory_lerp_slerp_and_gaps():
    t = np.array([0.0, 0.01, 0.02, 0.30])  # a 0.28 s hole after 0.02
    xyz = np.array([[0, 0, 0], [1.0, 0, 0], [1.0, 2.0, 0], [0, 0, 0]])
    s45 = np.sin(np.pi / 4)
    quat = np.array([[0, 0, 0, 1.0], [0, 0, s45, s45], [0, 0, s45, s45], [0, 0, 0, 1.0]])  # 0 -> 90 deg about z
    T, ok = interpolate_trajectory(t, xyz, quat, np.array([0.005, 0.01, 0.015, 0.1, -0.001, 0.31]), max_gap=0.05)
    assert ok.tolist() == [True, True, True, False, False, False]
    assert np.allclose(T[0][:3, 3], [0.5, 0, 0])
    assert np.allclose(T[0][:3, :3], quaternion_matrix(np.array([0, 0, np.sin(np.pi / 8), np.cos(np.pi / 8)])))
    assert np.allclose(T[1][:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]]) and np.allclose(T[1][:3, 3], [1, 0, 0])
    assert np.allclose(T[2][:3, 3], [1, 1, 0])
    assert np.allclose(T[3], np.eye(4))
    # the shorter arc: q and -q are the same rotation
    T2, _ = interpolate_trajectory(t[:2], xyz[:2], np.array([[0, 0, 0, 1.0], [0, 0, -s45, -s45]]), np.array([0.005]))
    assert np.allclose(T2[0][:3, :3], T[0][:3, :3])


def test_warp_depth_identity_and_translation():
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    depth = np.full((48, 64), 2.0)
    depth[:, :4] = 0
    assert np.array_equal(warp_depth(depth, K, np.eye(4)), depth)
    # the camera moves 0.08 m to the left (x_dst = x_src + 0.08): the wall moves fx * 0.08 / 2 = 2 px to the right
    M = np.eye(4)
    M[0, 3] = 0.08
    w = warp_depth(depth, K, M)
    assert np.allclose(w[:, 6:], 2.0) and np.all(w[:, :6] == 0)
    # z-buffer: a near patch in front of the wall wins where both land
    depth[20:28, 30:40] = 1.0
    w = warp_depth(depth, K, M)
    assert np.allclose(w[20:28, 34:44], 1.0) and np.allclose(w[10, 34:44], 2.0)


def test_warp_depth_into_another_camera():
    """A wall at 2 m seen with f = 50 and warped into f = 40 (same centre) covers the narrower view's middle."""
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    K_dst = np.array([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]])
    w = warp_depth(np.full((48, 64), 2.0), K, np.eye(4), K_dst)
    # the source's pixel centres 0..63 land at 31.5 + (u - 31.5) * 0.8 = 6.3..56.7 in the destination (each on
    # the pixels within half a pixel: 6..57), its rows 0..47 at 4.7..42.3 (5..42)
    inside = np.zeros_like(w, bool)
    inside[5:43, 6:58] = True
    assert np.allclose(w[inside], 2.0) and np.all(w[~inside] == 0)
    # the same camera as K_dst = None
    wall = np.full((48, 64), 2.0)
    assert np.array_equal(warp_depth(wall, K, np.eye(4), K), warp_depth(wall, K, np.eye(4)))


def test_kitchen_layout_whole_fragments_with_a_gap():
    cfg = RealDataConfig()
    assert kitchen_layout(500, cfg) == (375, 25, 100)  # train 15 fragments, gap 1, tail 4 (20 %)
    assert kitchen_layout(20, RealDataConfig(frames_per_fragment=4)) == (12, 4, 4)
    assert kitchen_layout(500, RealDataConfig(val_kitchen=False)) == (500, 0, 0)
    with pytest.raises(DataError, match="too few"):
        kitchen_layout(40, cfg)


def _tum_lists(root, groundtruth=True):
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    (root / "rgb.txt").write_text("# colour\n1.000 rgb/1.000.jpg\n1.067 rgb/1.067.jpg\n")
    (root / "depth.txt").write_text("# depth\n1.021 depth/1.021.png\n1.088 depth/1.088.png\n")
    if groundtruth:
        (root / "groundtruth.txt").write_text("".join(f"{0.9 + 0.01 * i:.2f} 0 0 0 0 0 0 1\n" for i in range(30)))


def test_missing_input_raises_data_error_naming_the_file(tmp_path):
    shared = tmp_path / "realdata"
    with pytest.raises(DataError, match="realdata is not a folder"):
        build_real(shared, tmp_path / "out", progress=False)
    (shared / KITCHEN_DIR / "seq-01").mkdir(parents=True)
    with pytest.raises(DataError, match=TUM_DIR):
        build_real(shared, tmp_path / "out", progress=False)
    # 7-Scenes: the intrinsics, then the first frame's pose, then a frame's colour
    with pytest.raises(DataError, match="camera-intrinsics.txt"):
        convert_kitchen(shared / KITCHEN_DIR, tmp_path / "raw", progress=False)
    np.savetxt(shared / KITCHEN_DIR / "camera-intrinsics.txt", [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    with pytest.raises(DataError, match="frame-000000.pose.txt"):
        convert_kitchen(shared / KITCHEN_DIR, tmp_path / "raw", progress=False)
    np.savetxt(shared / KITCHEN_DIR / "seq-01" / "frame-000000.pose.txt", np.eye(4))
    with pytest.raises(DataError, match="frame-000000.color.jpg"):
        convert_kitchen(shared / KITCHEN_DIR, tmp_path / "raw", progress=False)
    assert not (tmp_path / "raw").exists()  # nothing written before the input is known to be complete
    # TUM: the trajectory, a malformed line, then a listed image
    tum = shared / TUM_DIR
    _tum_lists(tum, groundtruth=False)
    with pytest.raises(DataError, match="groundtruth.txt"):
        convert_tum(tum, tmp_path / "raw", progress=False)
    (tum / "groundtruth.txt").write_text("1.0 0 0 0 0 0 1\n")
    with pytest.raises(DataError, match=r"groundtruth.txt:1: expected 'timestamp tx ty tz qx qy qz qw'"):
        convert_tum(tum, tmp_path / "raw", progress=False)
    (tum / "groundtruth.txt").unlink()
    (tum / "rgb").rmdir()
    (tum / "depth").rmdir()
    (tum / "rgb.txt").unlink()
    (tum / "depth.txt").unlink()
    _tum_lists(tum)
    with pytest.raises(DataError, match="rgb/1.000.jpg"):
        convert_tum(tum, tmp_path / "raw", progress=False)
