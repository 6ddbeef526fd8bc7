"""RGB-D pose: the image's own depth registered to the cloud, geometry against geometry.

When the caller has the image's depth (an RGB-D camera), the pose need not rest on the image matches alone:
the depth back-projected into the camera frame is a second cloud of the same surface, and registering it to the
given cloud is a 3-D to 3-D problem that needs no learned features. This is the classic global registration
pipeline: FPFH descriptors on both clouds (Open3D), their mutual nearest neighbours in descriptor space,
RANSAC over 3-point Kabsch fits, then point-to-plane ICP. The image model's pose, when it found one, is a
second starting point for the ICP, and the start whose ICP explains more of the depth wins.

The verdict rests on two numbers of the final ICP: its fitness, the fraction of the depth points that end within
``depth_icp_distance_m`` of a cloud point, and the stability of the matched surface, how well it pins all six
degrees of freedom (a wall alone fits any wall: it can slide); ``MatchingConfig.depth_min_fitness`` and
``depth_min_stability``, calibrated by ``bench/calibrate_depth_pose.py``.

Frames: ``cam_points`` are in the camera frame (x right, y down, z forward, m), ``cloud`` in the cloud frame;
the result ``T_cam_from_cloud`` maps cloud points into the camera frame (x_cam = R p + t), as everywhere.

Deterministic: the descriptors and normals are per-point computations, the RANSAC draws come from a seeded
numpy generator and the ICP is numpy's (``scipy.spatial.cKDTree`` for the nearest neighbours).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from m23d_infer.config import MatchingConfig
from m23d_infer.metrics import backproject_pixels
from m23d_infer.preprocess.pyramid import voxel_downsample

__all__ = ["DepthPose", "depth_pixels", "depth_points", "depth_pose"]

#: Normals from the neighbours within this many voxels (at most NORMAL_NEIGHBOURS of them) ...
NORMAL_RADIUS_VOXELS = 2.5
NORMAL_NEIGHBOURS = 30
#: ... FPFH descriptors from those within this many voxels (at most FPFH_NEIGHBOURS).
FPFH_RADIUS_VOXELS = 5.0
FPFH_NEIGHBOURS = 100
#: RANSAC: at most this many residuals (hypotheses x matches) are computed at once, and how similar the three
#: edges of a sample must be in both clouds (shorter / longer; a rigid motion keeps them).
RANSAC_BATCH_RESIDUALS = 1 << 21
RANSAC_EDGE_RATIO = 0.9
#: RANSAC stops early once a better sample would have been drawn with this probability (Open3D's 0.999).
RANSAC_CONFIDENCE = 0.999
#: ICP iterations at most, and the update (rad and m together) under which it has converged.
ICP_ITERATIONS = 30
ICP_CONVERGED = 1e-6
#: Descriptor distances computed at once by the nearest-neighbour search.
MATCH_CHUNK_SCORES = 1 << 22
#: Fewer depth points than this (after voxelisation) or fewer descriptor matches end in "no depth pose".
MIN_DEPTH_POINTS = 30


@dataclass
class DepthPose:
    """Outcome of :func:`depth_pose`.

    Attributes:
        T_cam_from_cloud: (4, 4) float64, x_cam = R p + t; the identity when ``found`` is False.
        found: some start converged to a pose.
        fitness: fraction of the (voxelised) depth points within ``depth_icp_distance_m`` of the cloud under it.
        rmse_m: RMS distance (m) of those points to their nearest cloud point.
        source: "depth" (the descriptor RANSAC's start won) or "image" (the image model's pose did).
        depth_points: voxelised depth points used.
        reason: why nothing was found ("" otherwise).
        stability: in [0, 1], how well the matched surface pins the pose (:func:`_stability`; 0: it can slide).
    """

    T_cam_from_cloud: np.ndarray
    found: bool
    fitness: float = 0.0
    rmse_m: float = float("inf")
    source: str = ""
    depth_points: int = 0
    reason: str = ""
    stability: float = 0.0


def depth_pixels(depth: np.ndarray, max_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """(rows v, columns u) of the pixels of ``depth`` (H, W, m) with 0 < z <= max_depth, in the order of
    :func:`depth_points`' rows."""
    depth = np.asarray(depth)
    return np.nonzero((depth > 0) & (depth <= max_depth))


def depth_points(depth: np.ndarray, K: np.ndarray, max_depth: float, dist: np.ndarray | None = None) -> np.ndarray:
    """(M, 3) float64 camera-frame points (m) of every pixel of ``depth`` (H, W, m) with 0 < z <= max_depth,
    back-projected through ``K`` (3, 3; the frame of ``depth``) and, if given, OpenCV distortion ``dist``."""
    depth = np.asarray(depth, np.float64)
    v, u = depth_pixels(depth, max_depth)
    z = depth[v, u]
    uv = np.stack([u, v], axis=1).astype(np.float64)
    if dist is None:
        return backproject_pixels(uv, z, K)
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), np.asarray(K, np.float64), dist).reshape(-1, 2)
    return np.concatenate([xy * z[:, None], z[:, None]], axis=1)


@dataclass(frozen=True)
class _Surface:
    """A voxelised cloud with unit normals and FPFH descriptors."""

    points: np.ndarray  # (M, 3) float64
    normals: np.ndarray  # (M, 3) float64
    fpfh: np.ndarray  # (M, 33) float64

    @classmethod
    def build(cls, points: np.ndarray, voxel: float, viewpoint: np.ndarray | None = None) -> "_Surface":
        import open3d as o3d

        pts = voxel_downsample(points, voxel).astype(np.float64)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(NORMAL_RADIUS_VOXELS * voxel, NORMAL_NEIGHBOURS))
        if viewpoint is not None:
            pcd.orient_normals_towards_camera_location(viewpoint)
        fpfh = o3d.pipelines.registration.compute_fpfh_feature(
            pcd, o3d.geometry.KDTreeSearchParamHybrid(FPFH_RADIUS_VOXELS * voxel, FPFH_NEIGHBOURS)
        )
        return cls(pts, np.asarray(pcd.normals), np.asarray(fpfh.data).T.copy())


def _nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a),) int64: the index of each row of a's nearest row of b (Euclidean, float32 BLAS products in chunks:
    the nearest maximises a.b - |b|^2 / 2)."""
    a, b = a.astype(np.float32), b.astype(np.float32)
    half_b2 = 0.5 * np.einsum("ij,ij->i", b, b)
    out = np.empty(len(a), np.int64)
    step = max(1, MATCH_CHUNK_SCORES // max(1, len(b)))
    for s in range(0, len(a), step):
        score = a[s : s + step] @ b.T
        score -= half_b2
        out[s : s + step] = score.argmax(axis=1)
    return out


def _mutual_matches(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(C, 2) int64 index pairs (i, j): b[j] is a[i]'s nearest descriptor and a[i] is b[j]'s."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), np.int64)
    ab, ba = _nearest(a, b), _nearest(b, a)
    i = np.flatnonzero(ba[ab] == np.arange(len(a)))
    return np.stack([i, ab[i]], axis=1)


def _kabsch(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid fits Q ~ R P + t of (B, n, 3) point sets: R (B, 3, 3), t (B, 3) (proper rotations)."""
    cp, cq = P.mean(axis=1, keepdims=True), Q.mean(axis=1, keepdims=True)
    H = np.einsum("bni,bnj->bij", P - cp, Q - cq)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("bij,bjk->bik", U, Vt)))
    D = np.ones((len(P), 3))
    D[:, 2] = np.where(d == 0, 1.0, d)
    R = np.einsum("bji,bj,bkj->bik", Vt, D, U)  # V diag(D) U^T
    t = cq[:, 0] - np.einsum("bij,bj->bi", R, cp[:, 0])
    return R, t


def _ransac(src: np.ndarray, dst: np.ndarray, iterations: int, distance: float, rng) -> np.ndarray | None:
    """The rigid (4, 4) dst_from_src with most correspondences src[c] -> dst[c] within ``distance`` (m) among
    ``iterations`` 3-point samples (edge-length checked), re-fitted on its inliers; None without any. Stops
    early once the best inlier share w makes ``RANSAC_CONFIDENCE`` likely that a sample of 3 inliers was drawn."""
    n = len(src)
    if n < 3:
        return None
    best_count, best = 2, None
    batch = max(1, RANSAC_BATCH_RESIDUALS // n)
    src32, dst32 = src.astype(np.float32), dst.astype(np.float32)
    start, needed = 0, iterations
    while start < min(iterations, needed):
        b = min(batch, iterations - start)
        start += b
        s = rng.integers(0, n, size=(b, 3))
        s = s[(s[:, 0] != s[:, 1]) & (s[:, 0] != s[:, 2]) & (s[:, 1] != s[:, 2])]
        P, Q = src[s], dst[s]
        ep = np.linalg.norm(P - np.roll(P, 1, axis=1), axis=2)
        eq = np.linalg.norm(Q - np.roll(Q, 1, axis=1), axis=2)
        ok = (np.minimum(ep, eq) >= RANSAC_EDGE_RATIO * np.maximum(ep, eq)).all(axis=1) & (ep > 0).all(axis=1)
        if not ok.any():
            continue
        R, t = _kabsch(P[ok], Q[ok])
        R32, t32 = R.astype(np.float32), t.astype(np.float32)
        sq = np.zeros((len(R), n), np.float32)
        for i in range(3):  # component i of R p + t - q for every hypothesis and match: (b, n) float32
            e = R32[:, i, 0:1] * src32[:, 0] + R32[:, i, 1:2] * src32[:, 1]
            e += R32[:, i, 2:3] * src32[:, 2]
            e += t32[:, i : i + 1] - dst32[:, i]
            sq += e * e
        counts = (sq < distance * distance).sum(axis=1)
        k = int(counts.argmax())
        if counts[k] > best_count:
            best_count, best = int(counts[k]), (R[k], t[k])
            miss = 1.0 - (best_count / n) ** 3  # a sample is not all inliers
            needed = np.log(1.0 - RANSAC_CONFIDENCE) / np.log(miss) if 0.0 < miss < 1.0 else 0.0
    if best is None:
        return None
    R, t = best
    inl = np.linalg.norm(src @ R.T + t - dst, axis=1) < distance
    R, t = _kabsch(src[inl][None], dst[inl][None])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R[0], t[0]
    return T


def pose_step(J: np.ndarray, r: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, float]:
    """One Gauss-Newton step of a (4, 4) pose from residuals ``r`` (n,) and their Jacobian ``J`` (n, 6) with respect
    to a rotation vector and a translation applied on the left: the least-squares xi of ``J xi = -r``, then
    ``T <- exp(xi) T`` -> (the new T, |xi|)."""
    xi = np.linalg.lstsq(J.T @ J, -J.T @ r, rcond=None)[0]
    dR, _ = cv2.Rodrigues(xi[:3].reshape(3, 1))
    step = np.eye(4)
    step[:3, :3], step[:3, 3] = dR, xi[3:]
    return step @ T, float(np.linalg.norm(xi))


def _icp(src: np.ndarray, tree, dst: np.ndarray, dst_normals: np.ndarray, T: np.ndarray, distance: float):
    """Point-to-plane ICP of ``src`` onto ``dst`` from ``T`` (dst_from_src): (T, fitness, RMS distance of the
    points within ``distance``, stability of the matched surface)."""
    T = T.copy()
    for _ in range(ICP_ITERATIONS):
        x = src @ T[:3, :3].T + T[:3, 3]
        d, j = tree.query(x, k=1, distance_upper_bound=distance, workers=-1)
        close = np.isfinite(d)
        if close.sum() < 6:
            break
        x, q, nrm = x[close], dst[j[close]], dst_normals[j[close]]
        r = np.einsum("ni,ni->n", x - q, nrm)
        J = np.concatenate([np.cross(x, nrm), nrm], axis=1)  # d r / d (omega, delta t)
        T, moved = pose_step(J, r, T)
        if moved < ICP_CONVERGED:
            break
    x = src @ T[:3, :3].T + T[:3, 3]
    d, j = tree.query(x, k=1, distance_upper_bound=distance, workers=-1)
    close = np.isfinite(d)
    rmse = float(np.sqrt(np.mean(d[close] ** 2))) if close.any() else float("inf")
    return T, float(close.mean()), rmse, _stability(x[close], dst_normals[j[close]])


def _stability(points: np.ndarray, normals: np.ndarray) -> float:
    """How well point-to-plane alignment pins all six degrees of freedom (Gelfand et al., 2003): the smallest over
    the largest eigenvalue of the 6x6 covariance of (p x n, n), p about its centroid in units of its mean radius.
    0 for surfaces that can slide (a plane, a corridor, a cylinder), 1 at best; 0 for fewer than 6 points."""
    if len(points) < 6:
        return 0.0
    p = points - points.mean(axis=0)
    p /= max(float(np.linalg.norm(p, axis=1).mean()), 1e-12)
    v = np.concatenate([np.cross(p, normals), normals], axis=1)
    ev = np.linalg.eigvalsh(v.T @ v / len(v))
    return float(max(ev[0], 0.0) / ev[-1]) if ev[-1] > 0 else 0.0


def depth_pose(
    cam_points: np.ndarray,
    cloud: np.ndarray,
    cfg: MatchingConfig,
    T_image: np.ndarray | None = None,
    seed: int = 0,
) -> DepthPose:
    """Register the image's depth points to the cloud (module docstring).

    Args:
        cam_points: (M, 3) depth points in the camera frame (m), e.g. from :func:`depth_points`.
        cloud: (N, 3) the cloud (cloud frame, m).
        cfg: ``depth_voxel_m``, ``depth_ransac_iterations``, ``depth_ransac_distance_m``, ``depth_icp_distance_m``.
        T_image: (4, 4) the image model's T_cam_from_cloud as a second ICP start, or None.
        seed: seed of the RANSAC draws.

    Returns:
        DepthPose; ``found`` False (with the reason) when the depth or the descriptor matches are too few.
    """
    from scipy.spatial import cKDTree

    voxel = float(cfg.depth_voxel_m)
    src = _Surface.build(cam_points, voxel)
    if len(src.points) < MIN_DEPTH_POINTS:
        return DepthPose(np.eye(4), False, depth_points=len(src.points), reason="the depth has too few valid points")
    dst = _Surface.build(cloud, voxel)
    starts: list[tuple[str, np.ndarray]] = []
    matches = _mutual_matches(src.fpfh, dst.fpfh)
    rng = np.random.default_rng(seed)
    T_ransac = _ransac(
        src.points[matches[:, 0]],
        dst.points[matches[:, 1]],
        int(cfg.depth_ransac_iterations),
        float(cfg.depth_ransac_distance_m),
        rng,
    )
    if T_ransac is not None:
        starts.append(("depth", T_ransac))
    if T_image is not None and np.isfinite(T_image).all():
        starts.append(("image", np.linalg.inv(T_image)))
    if not starts:
        return DepthPose(
            np.eye(4), False, depth_points=len(src.points), reason="the depth and the cloud share no geometric match"
        )
    tree = cKDTree(dst.points)
    best = None
    for source, T0 in starts:
        T, fitness, rmse, stability = _icp(
            src.points, tree, dst.points, dst.normals, T0, float(cfg.depth_icp_distance_m)
        )
        if best is None or (fitness, -rmse) > (best[2], -best[3]):
            best = (source, T, fitness, rmse, stability)
    source, T, fitness, rmse, stability = best
    T_cam = np.linalg.inv(T)
    if not np.isfinite(T_cam).all():
        return DepthPose(np.eye(4), False, depth_points=len(src.points), reason="the depth pose is not finite")
    return DepthPose(T_cam, True, fitness, rmse, source, len(src.points), stability=stability)
