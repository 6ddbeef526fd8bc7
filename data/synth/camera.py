"""Pinhole intrinsics and ray generation (OpenCV convention).

Pixel (u, v) with integer u, v is the *centre* of the pixel in column u, row v;
``u = fx * X / Z + cx``. The ray of pixel (u, v) has camera-frame direction
``((u - cx) / fx, (v - cy) / fy, 1)``: with this unnormalised direction the hit
distance Open3D returns is the z-depth. (Open3D's ``create_rays_pinhole`` shoots
through u + 0.5, v + 0.5 instead; its rays equal ours when given cx + 0.5, cy + 0.5.)
"""

from __future__ import annotations

import numpy as np

from m23d_infer.metrics import backproject_pixels

#: Kinect-like focal length (px) at 640 px image width; other sizes scale it.
FOCAL_AT_640 = 525.0


def intrinsics_for_size(height: int, width: int) -> np.ndarray:
    """(3, 3) K for an H x W image: f = 525 * W / 640, principal point at the image centre.

    The centre of an image W px wide is u = (W - 1) / 2 in the pixel-centre convention.
    """
    f = FOCAL_AT_640 * width / 640.0
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def camera_ray_directions(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, 3) float64 camera-frame directions with z = 1 through the integer pixel coordinates."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d = np.empty((height, width, 3))
    d[..., 0] = (u - K[0, 2]) / K[0, 0] - K[0, 1] * (v - K[1, 2]) / (K[0, 0] * K[1, 1])
    d[..., 1] = (v - K[1, 2]) / K[1, 1]
    d[..., 2] = 1.0
    return d


def world_rays(T_world_from_cam: np.ndarray, K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, 6) float32 rays [origin, direction] in the world frame for Open3D ``cast_rays``."""
    d = camera_ray_directions(K, height, width) @ T_world_from_cam[:3, :3].T
    rays = np.empty((height, width, 6), np.float32)
    rays[..., :3] = T_world_from_cam[:3, 3]
    rays[..., 3:] = d
    return rays


def project(points_world: np.ndarray, T_world_from_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points: returns (N, 2) pixel (u, v) and (N,) camera-frame depth z (m)."""
    T_cw = np.linalg.inv(T_world_from_cam)
    pc = points_world @ T_cw[:3, :3].T + T_cw[:3, 3]
    uvw = pc @ K.T
    return uvw[:, :2] / uvw[:, 2:3], pc[:, 2]


def backproject_depth(depth_m: np.ndarray, K: np.ndarray, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points of the pixels with depth > 0.

    Args:
        depth_m: (H, W) z-depth (m), 0 = none.
        K: (3, 3) intrinsics.
        stride: use every ``stride``-th pixel in u and v.

    Returns:
        points (M, 3) float64 camera frame, and pixel (M, 2) int (u, v).
    """
    d = depth_m[::stride, ::stride]
    v, u = np.nonzero(d > 0)
    z = d[v, u].astype(np.float64)
    uv = np.stack([u * stride, v * stride], axis=1)
    return backproject_pixels(uv, z, K), uv
