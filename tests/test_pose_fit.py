"""The numpy pose fit (m23d_infer.postprocess.pose_fit) against cv2.solvePnPRefineLM."""

import cv2
import numpy as np
import pytest

from m23d_infer.postprocess.pose_fit import fit_pose

K = np.array([[500.0, 0, 319.5], [0, 510.0, 239.5], [0, 0, 1]])


def _cost(obj, pix, rvec, tvec):
    proj = cv2.projectPoints(obj, rvec, tvec, K, None)[0].reshape(-1, 2)
    return float(((proj - pix) ** 2).sum())


def _case(seed, n=800, noise_px=1.0, outliers=0.0):
    rng = np.random.default_rng(seed)
    obj = rng.uniform([-2, -1.5, 2], [2, 1.5, 6], (n, 3))
    rvec, tvec = rng.normal(0, 0.2, (3, 1)), rng.normal(0, 0.3, (3, 1))
    pix = cv2.projectPoints(obj, rvec, tvec, K, None)[0].reshape(-1, 2) + rng.normal(0, noise_px, (n, 2))
    bad = rng.random(n) < outliers
    pix[bad] += rng.uniform(-6, 6, (int(bad.sum()), 2))  # within the refinement's inlier window
    start = (rvec + rng.normal(0, 0.02, (3, 1)), tvec + rng.normal(0, 0.05, (3, 1)))
    return obj, pix, start


@pytest.mark.parametrize("seed,noise,outliers", [(0, 0.0, 0.0), (1, 1.0, 0.0), (2, 2.0, 0.3), (3, 0.5, 0.5)])
def test_fit_reaches_opencvs_minimum(seed, noise, outliers):
    obj, pix, (r0, t0) = _case(seed, noise_px=noise, outliers=outliers)
    r_cv, t_cv = cv2.solvePnPRefineLM(
        obj, pix, K, None, r0.copy(), t0.copy(), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-12)
    )
    r_np, t_np = fit_pose(obj, pix, r0, t0, K)
    assert r_np.shape == t_np.shape == (3, 1)
    assert _cost(obj, pix, r_np, t_np) <= _cost(obj, pix, r_cv, t_cv) * (1 + 1e-9) + 1e-12
    np.testing.assert_allclose(r_np, r_cv, atol=1e-6)
    np.testing.assert_allclose(t_np, t_cv, atol=1e-6)


def test_fit_recovers_an_exact_pose_and_does_not_move_from_it():
    obj, pix, (r0, t0) = _case(4, noise_px=0.0)
    r, t = fit_pose(obj, pix, r0, t0, K)
    assert _cost(obj, pix, r, t) < 1e-12
    r2, t2 = fit_pose(obj, pix, r, t, K)
    np.testing.assert_allclose(r2, r, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)


def test_a_point_behind_the_start_leaves_the_fit_to_opencv():
    obj, pix, (r0, t0) = _case(5, n=50)
    obj = obj.copy()
    obj[0] = [0, 0, -50.0]  # behind the camera under any nearby pose
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-10)
    r_cv, t_cv = cv2.solvePnPRefineLM(obj, pix, K, None, r0.copy(), t0.copy(), crit)
    r_np, t_np = fit_pose(obj, pix, r0, t0, K)
    assert np.array_equal(r_np, r_cv) and np.array_equal(t_np, t_cv)


def test_large_inputs_stay_exact_across_the_product_blocks(monkeypatch):
    from m23d_infer.postprocess import pose_fit

    obj, pix, (r0, t0) = _case(6, n=3000, noise_px=1.0)
    whole = fit_pose(obj, pix, r0, t0, K)
    monkeypatch.setattr(pose_fit, "SINGLE_THREAD_GEMM_MNK", 36 * 7)  # 7 rows a block
    blocked = fit_pose(obj, pix, r0, t0, K)
    np.testing.assert_allclose(blocked[0], whole[0], atol=1e-10)
    np.testing.assert_allclose(blocked[1], whole[1], atol=1e-10)
