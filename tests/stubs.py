"""Stand-ins shared by several test modules (imported as ``from stubs import ...``; pytest puts tests/ on the path)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class StubRegistration:
    """What ``evaluate`` reads of a ``Registration``, for stub registrars."""

    T_cam_from_cloud: np.ndarray
    pixels: np.ndarray
    points: np.ndarray
    success: bool = True
    reason: str = ""
    pose_found: bool = True
    timings: dict = field(default_factory=lambda: {"total": 0.001})


def acceptance_record(kind="matched", scene="a", inl=50, n=100, cov=0.5, rmse=0.02, found=True) -> dict:
    """One registration record of ``bench/calibrate_acceptance.py`` (a mismatched pair has no finite RMSE)."""
    return {
        "split": "val",
        "kind": kind,
        "scene": scene,
        "cloud_scene": scene,
        "image_file": "",
        "cloud_file": "",
        "pose_found": found,
        "num_correspondences": n,
        "num_inliers": inl,
        "inlier_ratio": inl / n if n else 0.0,
        "coverage": cov,
        "rmse": rmse if kind == "matched" else math.inf,
        "reason": "",
    }


def assert_same_registration(a, b) -> None:
    """Two Registrations give the same pose, matches and verdict, bit for bit (timings aside)."""
    for name in ("T_cam_from_cloud", "pixels", "points", "scores", "inliers"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert (a.success, a.reason, a.confidence, a.inlier_coverage) == (
        b.success,
        b.reason,
        b.confidence,
        b.inlier_coverage,
    )


def rigid_pose(deg: float, axis, t) -> np.ndarray:
    """(4, 4) camera-from-cloud pose: a turn of ``deg`` degrees about ``axis`` (any length), then ``t`` (m)."""
    from m23d_infer.prior import axis_angle_matrix

    T = np.eye(4)
    T[:3, :3] = axis_angle_matrix(np.asarray(axis, float), deg)
    T[:3, 3] = t
    return T
