"""Coloured ICP: the RGB-D pose's last step when the cloud has colours (Park, Zhou and Koltun, ICCV 2017).

Point-to-plane ICP on Kinect-class depth stops within a few centimetres of the truth: the depth is as noisy as
that, and a cloud fused from other frames lies 2-3 cm from any one frame's surface. The colours pin what the
geometry leaves loose. Each cloud point carries its intensity and the intensity's gradient in its tangent plane
(a least-squares fit over its neighbours, orthogonal to its normal); a depth point, moved by the pose, is
projected onto the tangent plane of its nearest cloud point, and two residuals are minimised together
(Gauss-Newton on the pose):

* geometric: the point-to-plane distance, weighted ``w``;
* photometric: the depth point's intensity (its pixel in the photo) minus the cloud's intensity extrapolated along
  the gradient to the projected point, weighted ``1 - w``.

``w`` is ``MatchingConfig.depth_color_geometric_weight`` (0.968, as in the paper and Open3D). Intensity is the mean
of R, G, B in [0, 1]. Deterministic: numpy and ``scipy.spatial.cKDTree``.

Frames: ``src`` points are in the camera frame, ``dst`` in the cloud frame; ``T`` maps camera into cloud points
(dst_from_src, the inverse of ``T_cam_from_cloud``), as in :mod:`m23d_infer.postprocess.depth_pose`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from m23d_infer.postprocess.depth_pose import pose_step
from m23d_infer.preprocess.pyramid import voxel_means

__all__ = ["ColoredRefinement", "ColoredSurface", "colored_icp", "intensity", "refine_with_colors"]

#: Normals and intensity gradients from the neighbours within this many voxels (at most NEIGHBOURS of them).
NEIGHBOUR_RADIUS_VOXELS = 2.5
NEIGHBOURS = 30
#: Gauss-Newton iterations at most, and the update (rad and m together) under which it has converged.
ITERATIONS = 30
CONVERGED = 1e-6
#: Fewer correspondences than this end the iterations (the pose so far is kept).
MIN_CORRESPONDENCES = 30
#: Cloud points within this many correspondence distances of the depth under the start pose take part.
NEAR_FACTOR = 2.0


def intensity(colors: np.ndarray) -> np.ndarray:
    """(N,) float64 in [0, 1]: the mean of R, G, B of (N, 3+) uint8 colours (or floats in [0, 1])."""
    c = np.asarray(colors)[:, :3]
    scale = 255.0 if np.issubdtype(c.dtype, np.integer) else 1.0
    return c.astype(np.float64).mean(axis=1) / scale


def _local_planes(points: np.ndarray, values: np.ndarray, tree, index: np.ndarray, radius: float):
    """Normals and intensity gradients of ``points[index]``, each from its neighbours among all ``points`` within
    ``radius`` (at most NEIGHBOURS, itself included) -> ((m, 3) unit normals, (m, 3) gradients per metre).

    The normal is the covariance's least eigenvector (as Open3D estimates it). The gradient g lies in the tangent
    plane: least squares of ``values[q] - values[p] = g . proj(q - p)`` over the c neighbours besides the point,
    with ``c g . n = 0`` as one more row (Park et al.); 0 where c < 3 or the fit is singular (the normal too)."""
    p = points[index]
    d, j = tree.query(p, k=NEIGHBOURS, distance_upper_bound=radius, workers=-1)
    found = np.isfinite(d)  # column 0: the point itself
    j = np.where(found, j, 0)
    count = found.sum(axis=1).astype(np.float64)
    nb = points[j] * found[:, :, None]
    mean = nb.sum(axis=1) / count[:, None]
    centred = (points[j] - mean[:, None, :]) * found[:, :, None]
    _, vectors = np.linalg.eigh(centred.transpose(0, 2, 1) @ centred)
    normals = vectors[:, :, 0]
    found[:, 0] = False
    count -= 1.0
    diff = (points[j] - p[:, None, :]) * found[:, :, None]
    diff -= (diff @ normals[:, :, None]) * normals[:, None, :]
    db = (values[j] - values[index][:, None]) * found
    A = diff.transpose(0, 2, 1) @ diff + (count**2)[:, None, None] * (normals[:, :, None] * normals[:, None, :])
    b = (diff.transpose(0, 2, 1) @ db[:, :, None])[:, :, 0]
    gradients = np.zeros_like(p)
    ok = (count >= 3) & (np.abs(np.linalg.det(A)) > 1e-18)
    gradients[ok] = np.linalg.solve(A[ok], b[ok][:, :, None])[:, :, 0]
    normals[count < 2] = 0.0
    return normals, gradients


@dataclass(frozen=True)
class ColoredSurface:
    """A coloured cloud voxelised for coloured ICP: voxel centroids (m) and mean intensities in [0, 1]."""

    points: np.ndarray  # (M, 3) float64
    intensity: np.ndarray  # (M,) float64
    voxel: float

    @classmethod
    def build(cls, points: np.ndarray, values: np.ndarray, voxel: float) -> "ColoredSurface":
        """``points`` (N, 3) m with ``values`` (N,) intensities, voxelised at ``voxel`` m (centroid, mean)."""
        pts, vals = voxel_means(points, values, voxel)
        return cls(pts, vals, float(voxel))


def colored_icp(
    src: ColoredSurface, dst: ColoredSurface, T: np.ndarray, distance: float, geometric_weight: float
) -> np.ndarray:
    """Coloured ICP of ``src`` (camera frame) onto ``dst`` (cloud frame) from ``T`` (4, 4) dst_from_src, with
    correspondences within ``distance`` m -> the refined (4, 4) dst_from_src (module docstring).

    Normals and gradients are computed only for the cloud points within ``NEAR_FACTOR * distance`` of the depth
    under ``T`` (the only ones a correspondence can reach while the pose moves each point less than
    ``(NEAR_FACTOR - 1) * distance``)."""
    from scipy.spatial import cKDTree

    T = np.asarray(T, np.float64).copy()
    if len(src.points) < MIN_CORRESPONDENCES or len(dst.points) < MIN_CORRESPONDENCES:
        return T
    x = src.points @ T[:3, :3].T + T[:3, 3]
    near_d, _ = cKDTree(x).query(dst.points, k=1, distance_upper_bound=NEAR_FACTOR * distance, workers=-1)
    near = np.flatnonzero(np.isfinite(near_d))
    if len(near) < MIN_CORRESPONDENCES:
        return T
    radius = NEIGHBOUR_RADIUS_VOXELS * dst.voxel
    normals, gradients = _local_planes(dst.points, dst.intensity, cKDTree(dst.points), near, radius)
    points, values, tree = dst.points[near], dst.intensity[near], cKDTree(dst.points[near])
    sw_g, sw_c = np.sqrt(geometric_weight), np.sqrt(1.0 - geometric_weight)
    for _ in range(ITERATIONS):
        x = src.points @ T[:3, :3].T + T[:3, 3]
        d, j = tree.query(x, k=1, distance_upper_bound=distance, workers=-1)
        close = np.isfinite(d)
        if close.sum() < MIN_CORRESPONDENCES:
            break
        x, j = x[close], j[close]
        q, n, g = points[j], normals[j], gradients[j]
        r_geo = np.einsum("ni,ni->n", x - q, n)
        on_plane = x - r_geo[:, None] * n - q
        r_col = src.intensity[close] - (values[j] + np.einsum("ni,ni->n", g, on_plane))
        dcol = -(g - np.einsum("ni,ni->n", g, n)[:, None] * n)  # d r_col / d x: minus the gradient in the plane
        J = np.concatenate(
            [
                sw_g * np.concatenate([np.cross(x, n), n], axis=1),
                sw_c * np.concatenate([np.cross(x, dcol), dcol], axis=1),
            ]
        )
        T, moved = pose_step(J, np.concatenate([sw_g * r_geo, sw_c * r_col]), T)
        if moved < CONVERGED:
            break
    return T


@dataclass
class ColoredRefinement:
    """Outcome of :func:`refine_with_colors`.

    Attributes:
        T_cam_from_cloud: (4, 4) the refined pose, x_cam = R p + t.
        shift_m: RMS distance (m) between the voxelised depth points placed in the cloud by the start pose and by
            the refined one (how far the colours moved the pose).
    """

    T_cam_from_cloud: np.ndarray
    shift_m: float


def refine_with_colors(
    T_cam_from_cloud: np.ndarray,
    cam_points: np.ndarray,
    cam_colors: np.ndarray,
    cloud: np.ndarray,
    cloud_colors: np.ndarray,
    voxel: float,
    distance: float,
    geometric_weight: float,
) -> ColoredRefinement:
    """Coloured ICP from a pose found by geometry (module docstring).

    Args:
        T_cam_from_cloud: (4, 4) the start pose, x_cam = R p + t.
        cam_points: (M, 3) the depth's points in the camera frame (m); ``cam_colors`` (M, 3) their pixels' RGB.
        cloud: (N, 3) the cloud's coloured points (cloud frame, m); ``cloud_colors`` (N, 3) their RGB.
        voxel: the voxel (m) both are averaged over; distance: the correspondences' reach (m);
        geometric_weight: the point-to-plane residual's weight (the intensity's is 1 - it).
    """
    T0 = np.linalg.inv(np.asarray(T_cam_from_cloud, np.float64))
    src = ColoredSurface.build(cam_points, intensity(cam_colors), voxel)
    placed = src.points @ T0[:3, :3].T + T0[:3, 3]
    reach = NEAR_FACTOR * distance + NEIGHBOUR_RADIUS_VOXELS * voxel
    cloud = np.asarray(cloud, np.float64)
    if len(placed) == 0:
        return ColoredRefinement(np.asarray(T_cam_from_cloud, np.float64), 0.0)
    box = np.all((cloud >= placed.min(axis=0) - reach) & (cloud <= placed.max(axis=0) + reach), axis=1)
    dst = ColoredSurface.build(cloud[box], intensity(np.asarray(cloud_colors)[box]), voxel)
    T = colored_icp(src, dst, T0, distance, geometric_weight)
    moved = src.points @ T[:3, :3].T + T[:3, 3]
    shift = float(np.sqrt(np.mean(np.sum((moved - placed) ** 2, axis=1))))
    return ColoredRefinement(np.linalg.inv(T), shift)
