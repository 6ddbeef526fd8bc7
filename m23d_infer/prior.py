"""An optional pose prior for registration: a rough camera-from-cloud guess ``T_init`` (4x4).

With a prior, :meth:`m23d_infer.registrar.Registrar.register` moves the cloud into the prior camera's frame
(:func:`to_frame`), keeps the points of the prior's view frustum widened by ``MatchingConfig.prior_margin_deg``
and closer than ``prior_max_range`` (:func:`frustum_mask`), registers that fragment, and composes the pose
back (``T_cam_from_cloud = T_cam_from_prior @ T_init``), so a room- or building-scale map in any frame
becomes a fragment near the camera, the kind of cloud the matcher was trained on.

:func:`pose_difference` is how far one pose is from another: the rotation angle between them (degrees) and
the distance between their camera centres (metres); both are independent of the cloud's frame.
"""

from __future__ import annotations

import math

import numpy as np

from m23d_infer.errors import PriorPoseError

__all__ = [
    "ORTHONORMAL_TOLERANCE",
    "check_prior",
    "to_frame",
    "from_frame",
    "frustum_mask",
    "pose_difference",
    "camera_centre",
    "rotation_angle_deg",
    "axis_angle_matrix",
]

#: A prior's rotation block R may deviate this much (max |R^T R - I| and |det R - 1|) from a rotation, e.g.
#: a pose printed with 4 to 6 decimals; within it, R is replaced by the nearest rotation (SVD), beyond it the
#: prior is refused.
ORTHONORMAL_TOLERANCE = 1e-3
#: A rotation block this close to orthonormal is used as given, bit for bit (no SVD round-off).
_EXACT = 1e-12

_FIX = (
    "pass T_init as the 4x4 camera-from-cloud transform [[R, t], [0, 0, 0, 1]] (x_cam = R p + t, metres), "
    "e.g. read with m23d_infer.io.readers.read_pose"
)


def check_prior(T_init) -> np.ndarray:
    """``T_init`` as a (4, 4) float64 rigid transform, or :class:`PriorPoseError` saying what to fix.

    Refused: not numeric, not 4x4, NaN/Inf, a last row other than ``0 0 0 1``, a 3x3 block that is not a
    rotation (not orthonormal, or a reflection: det -1) beyond :data:`ORTHONORMAL_TOLERANCE`. A block within
    the tolerance but not exactly orthonormal is replaced by the nearest rotation.
    """
    try:
        T = np.array(T_init, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PriorPoseError(f"the pose prior T_init is not a numeric array ({exc}); {_FIX}") from None
    if T.shape != (4, 4):
        hint = " (a 3x4 [R | t]? append the row 0 0 0 1)" if T.shape == (3, 4) else ""
        raise PriorPoseError(f"the pose prior T_init must be 4x4, got shape {T.shape}{hint}; {_FIX}")
    if not np.isfinite(T).all():
        raise PriorPoseError(f"the pose prior T_init contains NaN or Inf; {_FIX}")
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
        raise PriorPoseError(f"the last row of the pose prior T_init must be 0 0 0 1, got {T[3].tolist()}; {_FIX}")
    R = T[:3, :3]
    det = float(np.linalg.det(R))
    if det < 0:
        raise PriorPoseError(
            f"the rotation block of the pose prior T_init is a reflection (det {det:.4g}); a camera-from-cloud pose "
            f"has det +1: is one axis of the cloud or camera frame flipped (left-handed)? {_FIX}"
        )
    off = float(np.abs(R.T @ R - np.eye(3)).max())
    if off > ORTHONORMAL_TOLERANCE or abs(det - 1.0) > ORTHONORMAL_TOLERANCE:
        raise PriorPoseError(
            f"the rotation block of the pose prior T_init is not a rotation (max |R^T R - I| = {off:.3g}, "
            f"det {det:.4g}; tolerance {ORTHONORMAL_TOLERANCE:g}): a scaled or sheared matrix is not a rigid "
            f"transform; {_FIX}"
        )
    T[3] = (0.0, 0.0, 0.0, 1.0)
    if off > _EXACT or abs(det - 1.0) > _EXACT:
        u, _, vt = np.linalg.svd(R)
        T[:3, :3] = u @ vt
    return T


def to_frame(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) float64 ``R p + t`` of (N, 3) points under the 4x4 ``T`` (cloud frame -> camera frame)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    return p @ T[:3, :3].T + T[:3, 3]


def from_frame(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The inverse of :func:`to_frame`: (N, 3) float64 ``R^T (q - t)`` (camera frame -> cloud frame)."""
    q = np.asarray(points, np.float64).reshape(-1, 3)
    return (q - T[:3, 3]) @ T[:3, :3]


def frustum_mask(
    points_cam: np.ndarray, K: np.ndarray, image_hw: tuple[int, int], margin_deg: float, max_range: float
) -> np.ndarray:
    """(N,) bool: the camera-frame points inside the view frustum of a (H, W) image with intrinsics ``K``,
    widened by ``margin_deg`` beyond each of its four edges, and at most ``max_range`` metres from the camera.

    The horizontal angle ``atan2(x, z)`` must lie between the angles of the image's left and right edges
    (pixel edges -0.5 and W - 0.5) widened by the margin, and ``atan2(y, z)`` likewise for the top and bottom
    edges, so points behind the camera are out unless the margin reaches past 90 degrees from an edge.
    """
    q = np.asarray(points_cam, np.float64).reshape(-1, 3)
    K = np.asarray(K, np.float64)
    h, w = float(image_hw[0]), float(image_hw[1])
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    m = math.radians(float(margin_deg))
    left, right = math.atan((-0.5 - cx) / fx) - m, math.atan((w - 0.5 - cx) / fx) + m
    top, bottom = math.atan((-0.5 - cy) / fy) - m, math.atan((h - 0.5 - cy) / fy) + m
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    ax, ay = np.arctan2(x, z), np.arctan2(y, z)
    inside = (ax >= left) & (ax <= right) & (ay >= top) & (ay <= bottom)
    return inside & (np.einsum("ij,ij->i", q, q) <= float(max_range) ** 2)


def camera_centre(T: np.ndarray) -> np.ndarray:
    """The camera centre ``-R^T t`` (cloud frame, m) of a camera-from-cloud 4x4 ``T``."""
    T = np.asarray(T, np.float64)
    return -T[:3, :3].T @ T[:3, 3]


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle (degrees, in [0, 180]) of a 3x3 rotation."""
    c = (float(np.trace(np.asarray(R, np.float64))) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def pose_difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(rotation deg, camera-centre distance m) between two camera-from-cloud poses (independent of the cloud
    frame: the same for ``T_a @ G`` and ``T_b @ G`` with any rigid ``G``)."""
    T_a, T_b = np.asarray(T_a, np.float64), np.asarray(T_b, np.float64)
    deg = rotation_angle_deg(T_a[:3, :3] @ T_b[:3, :3].T)
    return deg, float(np.linalg.norm(camera_centre(T_a) - camera_centre(T_b)))


def axis_angle_matrix(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    """The 3x3 rotation by ``angle_deg`` about ``axis`` (any non-zero length; Rodrigues' formula)."""
    a = np.asarray(axis, np.float64).reshape(3)
    a = a / np.linalg.norm(a)
    th = math.radians(float(angle_deg))
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(th) * k + (1.0 - math.cos(th)) * (k @ k)
