"""Every metric against a hand-computed example (docs/DESIGN.md §7)."""

from pathlib import Path

import numpy as np
import pytest

from m23d_infer.metrics import (
    MetricConfig,
    PairMetrics,
    aggregate,
    backproject_pixels,
    inlier_ratio,
    pair_metrics,
    rmse,
    rotation_error_deg,
    translation_error,
)

K = np.array([[100.0, 0, 1.5], [0, 100.0, 1.5], [0, 0, 1]])
SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def _Rz(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def _T(R=np.eye(3), t=(0, 0, 0)):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def test_backproject_pixels():
    X = backproject_pixels(np.array([[1.5, 1.5], [101.5, 1.5], [1.5, -48.5]]), np.array([2.0, 2.0, 4.0]), K)
    np.testing.assert_allclose(X, [[0, 0, 2], [2, 0, 2], [0, -2, 4]])
    Ks = K.copy()
    Ks[0, 1] = 10.0  # skew: u = fx x + s y + cx
    X = backproject_pixels(np.array([[1.5 + 10 * 0.5 + 100 * 0.25, 1.5 + 100 * 0.5]]), np.array([1.0]), Ks)
    np.testing.assert_allclose(X, [[0.25, 0.5, 1.0]])


def test_inlier_ratio_hand_computed():
    depth = np.full((4, 4), 2.0)
    depth[0, 3] = 0.0  # no depth at pixel (u=3, v=0)
    T_gt = _T(_Rz(90), (0.1, 0.2, 0.3))
    pix = np.array([[1.0, 1.0], [2.0, 1.0], [2.0, 2.0], [3.0, 0.0], [7.0, 1.0]])
    X = backproject_pixels(pix, np.full(5, 2.0), K)  # where the pixels' 3-D points are (camera frame)
    X[1, 0] += 0.04  # 4 cm off: inlier (< 5 cm)
    X[2, 1] += 0.06  # 6 cm off: outlier
    # pixel 3 has no depth, pixel 4 lies outside the 4x4 image: outliers whatever their point
    pts = (X - T_gt[:3, 3]) @ T_gt[:3, :3]  # inverse transform into the cloud frame
    assert inlier_ratio(pix, pts, depth, K, T_gt) == pytest.approx(2 / 5)
    assert inlier_ratio(pix[:2], pts[:2], depth, K, T_gt) == 1.0
    assert inlier_ratio(np.zeros((0, 2)), np.zeros((0, 3)), depth, K, T_gt) == 0.0
    # sub-pixel coordinates read the depth of the nearest pixel centre
    assert inlier_ratio(pix[:1] + 0.4, pts[:1], depth, K, T_gt) == 1.0


def test_rmse_rre_rte_hand_computed():
    cloud = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    T_gt = np.eye(4)
    assert rmse(cloud, _T(t=(0.03, 0.04, 0)), T_gt) == pytest.approx(0.05)
    # 90 deg about z: (1,0,0) -> (0,1,0), each point moves by sqrt(2)
    assert rmse(cloud, _T(_Rz(90)), T_gt) == pytest.approx(np.sqrt(2))
    assert rotation_error_deg(_Rz(90), np.eye(3)) == pytest.approx(90)
    assert rotation_error_deg(_Rz(-30) @ _Rz(10), _Rz(5)) == pytest.approx(25)
    assert translation_error([1, 2, 2], [0, 0, 0]) == pytest.approx(3)
    assert rmse(cloud, np.full((4, 4), np.nan), T_gt) == np.inf


def test_pair_metrics_registration_rule():
    depth = np.full((4, 4), 2.0)
    cloud = np.array([[0.0, 0, 2], [0.1, 0, 2], [0, 0.1, 2], [0.1, 0.1, 2]])
    pix = np.array([[1.5, 1.5], [6.5, 1.5], [1.5, 6.5], [6.5, 6.5]]) - 0.5  # depth lookups land in the image
    T_gt = np.eye(4)
    good = pair_metrics(pix, cloud, _T(t=(0.05, 0, 0)), T_gt, cloud, depth, K)
    assert (
        good.registered and good.rmse == pytest.approx(0.05) and good.rte_m == pytest.approx(0.05) and good.rre_deg == 0
    )
    off = pair_metrics(pix, cloud, _T(t=(0.1, 0, 0)), T_gt, cloud, depth, K)
    assert not off.registered  # RMSE = 0.1 is not < 0.1
    few = pair_metrics(pix[:3], cloud[:3], T_gt, T_gt, cloud, depth, K)
    assert not few.registered and few.rmse == np.inf and few.num_correspondences == 3  # < 4 correspondences
    none = pair_metrics(pix, cloud, None, T_gt, cloud, depth, K)
    assert not none.registered and np.isnan(none.rre_deg)
    # FMR threshold is inclusive (IR >= 0.1)
    cfg = MetricConfig()
    assert (
        cfg.fmr_threshold == 0.1
        and cfg.inlier_threshold == 0.05
        and cfg.rmse_threshold == 0.1
        and cfg.min_correspondences == 4
    )
    pix10 = np.tile([[1.0, 1.0]], (10, 1))
    pts10 = np.tile(backproject_pixels(pix10[:1], [2.0], K), (10, 1))
    pts10[1:] += 1.0  # 1 of 10 inliers
    assert pair_metrics(pix10, pts10, T_gt, T_gt, cloud, depth, K).feature_matched


def test_aggregate_per_scene_then_mean():
    def m(ir, reg, rre, rte):
        return PairMetrics(10, ir, ir >= 0.1, 0.01 if reg else 1.0, reg, rre, rte)

    scenes = ["a", "a", "b"]
    per, mean = aggregate(scenes, [m(0.2, True, 1.0, 0.02), m(0.0, False, 50.0, 2.0), m(0.6, True, 3.0, 0.04)])
    assert per["a"].ir == pytest.approx(0.1) and per["a"].fmr == 0.5 and per["a"].rr == 0.5
    assert per["a"].rre_deg == 1.0 and per["a"].rte_m == 0.02  # over registered pairs only
    assert per["b"].ir == pytest.approx(0.6) and per["b"].rr == 1.0
    assert mean.pairs == 3
    assert mean.ir == pytest.approx(0.35) and mean.fmr == pytest.approx(0.75) and mean.rr == pytest.approx(0.75)
    assert mean.rre_deg == pytest.approx(2.0) and mean.rte_m == pytest.approx(0.03)
    per, mean = aggregate(["a"], [m(0.0, False, 5.0, 1.0)])
    assert np.isnan(mean.rre_deg) and mean.rr == 0.0


@pytest.mark.skipif(not (SHARED / "realdata" / "tum-frame" / "depth.png").is_file(), reason="../shared/realdata absent")
def test_inlier_ratio_on_a_real_kinect_frame():
    from m23d_infer.dataset import read_depth

    depth = read_depth(SHARED / "realdata" / "tum-frame" / "depth.png", scale=5000.0)
    Kt = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    v, u = np.nonzero(depth > 0)
    sel = np.random.default_rng(0).choice(len(u), 2000, replace=False)
    pix = np.stack([u[sel], v[sel]], 1).astype(float)
    Xc = backproject_pixels(pix, depth[v[sel], u[sel]], Kt)
    T_gt = _T(_Rz(20), (0.3, -0.1, 0.5))
    pts = (Xc - T_gt[:3, 3]) @ T_gt[:3, :3]
    assert inlier_ratio(pix, pts, depth, Kt, T_gt) == 1.0
    assert inlier_ratio(pix, pts, depth, Kt, T_gt @ _T(t=(0.08, 0, 0))) == 0.0
