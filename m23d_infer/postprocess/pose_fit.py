"""Levenberg-Marquardt pose fit to pixel-point matches under a pinhole camera (no lens distortion).

It minimises the same sum of squared pixel reprojection errors as ``cv2.solvePnPRefineLM`` and reaches its
minimum, in about two thirds of its time on the refinement's thousands of matches: OpenCV's evaluates the derivatives by
every intrinsic and distortion coefficient too, and stops later. tests/test_pose_fit.py compares the two.

Frames: ``R``, ``t`` map cloud points into the camera frame (x_cam = R p + t); pixels in the frame of ``K``.
"""

from __future__ import annotations

import cv2
import numpy as np

from m23d_infer.postprocess.matching import SINGLE_THREAD_GEMM_MNK

__all__ = ["fit_pose"]

#: Starting damping, relative to the normal matrix's diagonal (Marquardt's scaling).
START_DAMPING = 1e-3
#: The fit ends at a step shorter than this (rad and m together): 1e-6 rad moves a point 0.001 px at a
#: 1,000 px focal length, and the steps shrink about tenfold each, so the pose is then within ~1e-7 of the minimum.
STEP_TOLERANCE = 1e-6
#: At most this many steps are tried (taken or refused).
MAX_STEPS = 30
#: Cameras closer than this (m) to a point leave the fit to OpenCV.
MIN_DEPTH_M = 1e-9


def _project(points, R, t, K, target):
    rot = points @ R.T
    cam = rot + t
    if not (cam[:, 2] > MIN_DEPTH_M).all():
        return None
    iz = 1.0 / cam[:, 2]
    res = np.empty((len(points), 2))
    res[:, 0] = K[0, 0] * cam[:, 0] * iz - target[:, 0]
    res[:, 1] = K[1, 1] * cam[:, 1] * iz - target[:, 1]
    return rot, cam, iz, res


def _normal_equations(rot, cam, iz, res, K) -> tuple[np.ndarray, np.ndarray]:
    """J^T J (6, 6) and J^T r (6,) of the residuals by (dw, dt), the update R <- exp(dw) R, t <- t + dt:
    d(camera point)/dw = -[R p]x, so a residual's derivative by dw is (R p) x its derivative by the camera point."""
    fx, fy = K[0, 0], K[1, 1]
    bx, bz = fx * iz, -fx * cam[:, 0] * iz * iz  # d(u)/d(camera point) = (bx, 0, bz)
    cy, cz = fy * iz, -fy * cam[:, 1] * iz * iz  # d(v)/d(camera point) = (0, cy, cz)
    px, py, pz = rot[:, 0], rot[:, 1], rot[:, 2]
    m = len(rot)
    J = np.zeros((2, m, 6))
    J[0, :, 0], J[0, :, 1], J[0, :, 2], J[0, :, 3], J[0, :, 5] = py * bz, pz * bx - px * bz, -py * bx, bx, bz
    J[1, :, 0], J[1, :, 1], J[1, :, 2], J[1, :, 4], J[1, :, 5] = py * cz - pz * cy, -px * cz, px * cy, cy, cz
    A, g = np.zeros((6, 6)), np.zeros(6)
    rows = max(1, SINGLE_THREAD_GEMM_MNK // 36)  # products OpenBLAS runs on one thread (see matching.py)
    for a in range(0, m, rows):
        for k in (0, 1):
            Jk = J[k, a : a + rows]
            A += Jk.T @ Jk
            g += Jk.T @ res[a : a + rows, k]
    return A, g


def fit_pose(points: np.ndarray, pixels: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, K: np.ndarray):
    """Levenberg-Marquardt from (rvec, tvec) on the reprojection errors of ``points`` (M, 3) at ``pixels`` (M, 2).

    A step is taken when it lowers the squared error (the damping then falls tenfold), else refused (the damping
    rises tenfold); the fit ends at a step shorter than ``STEP_TOLERANCE`` or after ``MAX_STEPS``.

    Args:
        points: (M, 3) cloud points (m), M >= 3.
        pixels: (M, 2) their pixels (u, v) in the frame of ``K``.
        rvec, tvec: (3, 1) or (3,) the start (Rodrigues vector, m).
        K: (3, 3) pinhole intrinsics.

    Returns:
        (rvec, tvec), each (3, 1) float64. Where the start puts a point at or behind the camera, OpenCV's
        ``solvePnPRefineLM`` result instead (it defines the error there).
    """
    obj = np.asarray(points, np.float64)
    pix = np.asarray(pixels, np.float64)
    R, _ = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))
    t = np.asarray(tvec, np.float64).reshape(3)
    target = pix - K[:2, 2]
    cur = _project(obj, R, t, K, target)
    if cur is None:
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, MAX_STEPS, 1e-10)
        r, tv = cv2.solvePnPRefineLM(
            obj, pix, K, None, np.asarray(rvec, np.float64).reshape(3, 1), t.reshape(3, 1).copy(), criteria
        )
        return r, tv
    cost, damping = float(np.einsum("ij,ij->", cur[3], cur[3])), START_DAMPING
    normal = _normal_equations(*cur, K)
    for _ in range(MAX_STEPS):
        A, g = normal
        step = np.linalg.solve(A + damping * np.diag(np.diag(A)), -g)
        R_new = cv2.Rodrigues(step[:3].reshape(3, 1))[0] @ R
        t_new = t + step[3:]
        new = _project(obj, R_new, t_new, K, target)
        new_cost = np.inf if new is None else float(np.einsum("ij,ij->", new[3], new[3]))
        if new_cost < cost:
            R, t, cur, cost, damping = R_new, t_new, new, new_cost, max(damping / 10, 1e-12)
            if np.linalg.norm(step) < STEP_TOLERANCE:
                break
            normal = _normal_equations(*cur, K)
        else:
            damping *= 10
            if np.linalg.norm(step) < STEP_TOLERANCE:
                break
    return cv2.Rodrigues(R)[0], t.reshape(3, 1)
