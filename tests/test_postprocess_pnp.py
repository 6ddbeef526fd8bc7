"""PnP + RANSAC on synthetic correspondences."""

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest

from m23d_infer.config import MatchingConfig
from m23d_infer.errors import ConfigError
from m23d_infer.postprocess import pnp

_spec = importlib.util.spec_from_file_location("bench_pnp", Path(__file__).parents[1] / "bench" / "bench_pnp.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_pose_with_80_percent_outliers(seed):
    rng = np.random.default_rng(seed)
    pix, pts, R, t, inl = bench.synthetic(1000, 0.8, rng)
    cfg = MatchingConfig()
    res = pnp.solve_pnp(pix, pts, bench.K, None, cfg, seed=seed)
    assert res.success and res.reason == "" and res.method == cfg.pnp_method
    rot, trans = bench.pose_errors(res.R, res.t, R, t)
    assert rot < 1.0 and trans < 0.01, (rot, trans)
    assert res.inliers.shape == (1000,) and res.inliers.dtype == bool
    assert (res.inliers & inl).sum() >= 0.95 * inl.sum()
    assert (res.inliers & ~inl).sum() <= 0.05 * (~inl).sum()  # random outliers rarely fall within 8 px
    np.testing.assert_allclose(res.T_cam_from_cloud[:3, :3], res.R)
    # deterministic: same inputs, same seed -> same pose, bit for bit
    again = pnp.solve_pnp(pix, pts, bench.K, None, cfg, seed=seed)
    np.testing.assert_array_equal(again.R, res.R)
    np.testing.assert_array_equal(again.t, res.t)
    np.testing.assert_array_equal(again.inliers, res.inliers)


def test_classic_method_selectable():
    rng = np.random.default_rng(3)
    pix, pts, R, t, _ = bench.synthetic(300, 0.5, rng)
    res = pnp.solve_pnp(pix, pts, bench.K, np.zeros(5), MatchingConfig(pnp_iterations=2000), method="p3p")
    assert res.success and bench.pose_errors(res.R, res.t, R, t)[0] < 1.0
    with pytest.raises(ConfigError):
        pnp.solve_pnp(pix, pts, bench.K, None, MatchingConfig(pnp_method="nope"))


def test_failures_have_reasons():
    cfg = MatchingConfig()
    rng = np.random.default_rng(4)
    pix, pts, *_ = bench.synthetic(100, 0.0, rng)
    res = pnp.solve_pnp(pix[:3], pts[:3], bench.K, None, cfg)
    assert not res.success and "at least" in res.reason and res.inliers.shape == (3,)
    line = np.linspace([0, 0, 2], [1, 1, 3], 50)
    res = pnp.solve_pnp(pix[:50], line, bench.K, None, cfg)
    assert not res.success and "collinear" in res.reason
    same = np.tile(pts[:1], (50, 1))
    assert "identical" in pnp.solve_pnp(pix[:50], same, bench.K, None, cfg).reason
    bad = pix.copy()
    bad[3] = np.nan
    assert "NaN" in pnp.solve_pnp(bad, pts, bench.K, None, cfg).reason
    assert "pixels but" in pnp.solve_pnp(pix[:10], pts[:12], bench.K, None, cfg).reason
    # pure noise: no consistent pose (or too few inliers), never an exception
    noise = pnp.solve_pnp(
        rng.uniform(0, 640, (200, 2)),
        rng.normal(size=(200, 3)) + [0, 0, 4],
        bench.K,
        None,
        MatchingConfig(pnp_reprojection_px=0.01, min_correspondences=20),
    )
    assert not noise.success and noise.reason


def test_cv2_error_is_caught(monkeypatch):
    pix, pts, *_ = bench.synthetic(100, 0.0, np.random.default_rng(5))
    # a distortion vector of a length OpenCV rejects is reported, not raised
    res = pnp.solve_pnp(pix, pts, bench.K, np.zeros(3), MatchingConfig())
    assert not res.success and "OpenCV could not solve PnP" in res.reason and "Assertion" in res.reason

    def boom(*args, **kwargs):
        raise cv2.error("OpenCV(5.1) error: (-215:Assertion failed) npoints >= 4")

    monkeypatch.setattr(pnp, "_ransac", boom)
    res = pnp.solve_pnp(pix, pts, bench.K, None, MatchingConfig())
    assert not res.success and "OpenCV could not solve PnP" in res.reason


def test_the_mirror_checks_budget_follows_the_fit_to_beat():
    """A mirrored fit must explain MIRROR_FACTOR x the pose's inliers; the budget is RANSAC's count for that
    inlier ratio at the configured confidence, capped at MIRROR_ITERATIONS."""
    mirror_iterations = pnp.mirror_iterations
    n, conf = 400, 0.99999
    w = pnp.MIRROR_FACTOR * 100 / n
    expected = int(np.ceil(np.log(1 - conf) / np.log(1 - w**pnp.RANSAC_SAMPLE_SIZE)))
    assert mirror_iterations(100, n, conf) == expected < pnp.MIRROR_ITERATIONS
    assert mirror_iterations(0, n, conf) == mirror_iterations(5, n, conf) == pnp.MIRROR_ITERATIONS  # weak: full budget
    assert mirror_iterations(n // 2, n, conf) == 1  # no mirrored fit can have 2x half of them
    budgets = [mirror_iterations(k, n, conf) for k in range(1, 200, 7)]
    assert budgets == sorted(budgets, reverse=True)


def test_a_mirrored_cloud_is_still_caught_beside_a_weak_pose():
    """60 % exact correspondences of the reflected cloud plus 40 % random: refused with the mirror's reason."""
    rng = np.random.default_rng(1)
    K = np.array([[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1.0]])
    cam = rng.uniform([-2, -1.5, 2], [2, 1.5, 6], (300, 3))
    pix = cam @ K.T
    pix = pix[:, :2] / pix[:, 2:]
    pts = -cam  # the cloud as a point reflection: only the mirrored pose explains it
    noise = rng.uniform([-3, -3, -3], [3, 3, 3], (200, 3))
    res = pnp.solve_pnp(
        np.concatenate([pix, rng.uniform([0, 0], [640, 480], (200, 2))]),
        np.concatenate([pts, noise]),
        K,
        None,
        MatchingConfig(),
        seed=0,
    )
    assert not res.success and "mirrored cloud" in res.reason


@pytest.mark.parametrize("mirrored_share", [0.0, 0.7, 1.0])
def test_the_mirror_check_without_local_optimisation_gives_the_same_verdicts(mirrored_share, monkeypatch):
    """The mirror check runs USAC without its local optimisation (it needs an inlier count only); with it, the
    reference, the verdicts and the kind of reason are the same: weak true poses among outliers (accepted), and
    clouds whose rows are mostly point-reflected (refused)."""
    K = np.array([[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1.0]])
    outcomes = {}
    for variant in ("reference", "fast"):
        solve = pnp._solve
        if variant == "reference":
            monkeypatch.setattr(pnp, "_solve", lambda *a, local_optim=True: solve(*a, local_optim=True))
        got = []
        for trial in range(4):
            r = np.random.default_rng(100 * trial + int(mirrored_share * 10))
            cam = r.uniform([-2, -1.5, 2], [2, 1.5, 6], (160, 3))
            pix = cam @ K.T
            pix = pix[:, :2] / pix[:, 2:] + r.normal(0, 0.5, (160, 2))
            n_mirror = int(mirrored_share * 160)
            pts = np.concatenate([-cam[:n_mirror], cam[n_mirror:]])  # some rows of a point-reflected cloud
            noise = r.uniform([-3, -3, -3], [3, 3, 3], (240, 3))
            res = pnp.solve_pnp(
                np.concatenate([pix, r.uniform([0, 0], [640, 480], (240, 2))]),
                np.concatenate([pts, noise]),
                K,
                None,
                MatchingConfig(),
                seed=0,
            )
            got.append((res.success, res.reason.split(" (")[0]))
        monkeypatch.undo()
        outcomes[variant] = got
    assert outcomes["fast"] == outcomes["reference"]
