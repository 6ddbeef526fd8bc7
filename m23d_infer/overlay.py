"""A picture of a registration: the cloud reprojected with the estimated pose over the image."""

from __future__ import annotations

import numpy as np

from m23d_infer.result import Registration


def draw_overlay(
    image: np.ndarray,
    cloud: np.ndarray,
    K: np.ndarray,
    registration: Registration,
    max_points: int = 40000,
    max_matches: int = 300,
    seed: int = 0,
    dist: np.ndarray | None = None,
) -> np.ndarray:
    """Draw ``cloud`` (N,3, cloud frame) projected with ``registration.T_cam_from_cloud``, K and the
    optional OpenCV distortion ``dist`` over ``image`` (the input image, any of the accepted formats),
    coloured by depth (near = red, far = blue), plus inlier matches as green dots. When no pose was
    found (``registration.pose_found`` False) only the image and the reason are drawn: the identity
    placeholder is not a pose. Returns an (H, W, 3) uint8 RGB picture."""
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = (img.astype(np.float64) / max(float(img.max()), 1.0) * 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = np.ascontiguousarray(img[:, :, :3])
    canvas = (img.astype(np.float32) * 0.6).astype(np.uint8)
    h, w = canvas.shape[:2]
    if registration.pose_found:
        pts = np.asarray(cloud, dtype=np.float64)[:, :3]
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) > max_points:
            pts = pts[np.random.default_rng(seed).choice(len(pts), max_points, replace=False)]
        T = registration.T_cam_from_cloud
        cam = pts @ T[:3, :3].T + T[:3, 3]
        front = cam[:, 2] > 1e-3
        cam = cam[front]
        if len(cam):
            uv = _project(cam, K, dist)
            ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
            inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
            z = cam[inside, 2]
            if len(z):
                order = np.argsort(-z)  # far first, near drawn on top
                lo, hi = np.percentile(z, 2), np.percentile(z, 98)
                norm = np.clip((z - lo) / max(hi - lo, 1e-6), 0, 1)
                colours = cv2.applyColorMap((255 * (1 - norm)).astype(np.uint8)[:, None], cv2.COLORMAP_JET)[:, 0, ::-1]
                canvas[vi[inside][order], ui[inside][order]] = colours[order]
        inl = registration.pixels[registration.inliers]
        if len(inl) > max_matches:
            inl = inl[np.random.default_rng(seed).choice(len(inl), max_matches, replace=False)]
        for u, v in inl:
            cv2.circle(canvas, (int(round(u)), int(round(v))), 2, (0, 255, 0), -1, lineType=cv2.LINE_AA)
    label = "success" if registration.success else f"failed: {registration.reason}"
    label += f" | {registration.num_inliers}/{registration.num_correspondences} inliers"
    cv2.putText(canvas, label[:90], (5, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def _project(cam: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """(N, 3) camera-frame points (z > 0) -> (N, 2) pixels with K and OpenCV distortion."""
    if dist is None:
        return cam[:, :2] / cam[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    import cv2

    uv, _ = cv2.projectPoints(
        cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.asarray(K, np.float64), np.asarray(dist, np.float64)
    )
    return uv.reshape(-1, 2)
