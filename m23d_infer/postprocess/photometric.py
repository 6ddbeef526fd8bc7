"""Direct photometric refinement: the colour pose's last step, the photo against the coloured cloud's own points.

The colour pose (:mod:`m23d_infer.postprocess.color_pose`) ends with PnP on XFeat matches between the photo and a
rendering of the cloud at ``MatchingConfig.color_width_px`` (320 px): its pose is as precise as those keypoints on
splatted points, a few pixels of the full image. Here the pose is refined against the photo directly: every
coloured point that the pose puts in front of the camera and on the visible surface should show its own intensity
at its projection, so

    sum over the points p of  rho(a I(pi(T p)) + b - c_p)

is minimised over the pose T (6 degrees of freedom) by Gauss-Newton, where I is the photo's intensity (bilinear,
its gradient by Sobel), c_p the point's, (a, b) an affine brightness fitted at every step (the cloud was coloured
from other frames, at other exposures) and rho Huber's loss. Coarse to fine: the photo at 1/2**(levels-1) of its
size first (blurred, so that a pose a few pixels off still sees the gradient), then twice as large, down to the
full image. Self-occlusion: a point counts only when it lies within ``ZBUFFER_TOLERANCE_M`` of the nearest point
in its ``ZBUFFER_CELL_PX`` image cell. The refined pose is kept only when the photo agrees with it better than with
the start pose: the correlation of the visible points' intensities with the full photo's at their projections
(affine-invariant, as the objective) must not fall; else, as when too few points stay in view, the start pose is
returned. A start pose too far off (on a synthetic room tiled in 12-cm squares, 2 degrees) may not be pulled in,
but it is not pushed away either.

Intensity is the mean of R, G, B in [0, 1] (as the coloured ICP's, :func:`m23d_infer.postprocess.color_icp.intensity`).
Frames: ``T_cam_from_cloud`` maps cloud points into the camera frame (x_cam = R p + t); pixels (u, v) of the photo,
integer = pixel centre, in the frame of ``K``. Deterministic: numpy and OpenCV, no randomness.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from m23d_infer.postprocess.depth_pose import pose_step
from m23d_infer.preprocess.image import scale_intrinsics

__all__ = ["DirectRefinement", "refine_photometric"]

#: Side (px of the full image) of the z-buffer's cells, and how far (m) behind a cell's nearest point a point may
#: lie and still count as visible.
ZBUFFER_CELL_PX = 8
ZBUFFER_TOLERANCE_M = 0.05
#: Huber's threshold on the intensity residual (intensities in [0, 1]).
HUBER = 0.1
#: Gaussian blur (sigma, px of each level) of the full image, and per level 0.5 x its scale before downsampling.
FULL_BLUR_PX = 1.0
#: Points nearer than this (m) are not projected; a level's points are those its start pose puts within this
#: fraction of the image's size beyond its edges.
MIN_DEPTH_M = 0.1
VIEW_MARGIN = 0.1
#: Fewer visible points than this end the refinement (the pose so far is kept), and an update smaller than this
#: (rad and m together) ends a level.
MIN_POINTS = 100
CONVERGED = 1e-6
_SAMPLE_ROW = 4096


@dataclass(frozen=True)
class DirectRefinement:
    """Outcome of :func:`refine_photometric`.

    Attributes:
        T_cam_from_cloud: (4, 4) the refined pose, x_cam = R p + t (the start pose when nothing was refined).
        shift_m: RMS distance (m) between the points the start pose saw, placed in the camera by the start pose
            and by the refined one (how far the photo moved the pose); 0.0 when nothing was refined.
        levels: pyramid levels run to the end.
        correlation: (at the start pose, at the returned one) of the visible points' intensities with the full
            photo's (-1..1; nan with fewer than MIN_POINTS in view).
    """

    T_cam_from_cloud: np.ndarray
    shift_m: float
    levels: int
    correlation: tuple[float, float] = (float("nan"), float("nan"))


def _level(grey: np.ndarray, K: np.ndarray, scale: int) -> tuple[np.ndarray, np.ndarray]:
    """The photo at 1/``scale`` of its size (blurred) and its intrinsics."""
    h, w = grey.shape
    if scale == 1:
        img = cv2.GaussianBlur(grey, (0, 0), FULL_BLUR_PX)
    else:
        blurred = cv2.GaussianBlur(grey, (0, 0), 0.5 * scale)
        img = cv2.resize(blurred, (max(1, w // scale), max(1, h // scale)), interpolation=cv2.INTER_AREA)
    return img, scale_intrinsics(K, img.shape[1] / w, img.shape[0] / h)


def _sample(maps: list[np.ndarray], uv: np.ndarray) -> list[np.ndarray]:
    """Bilinear values of each (h, w) float32 map at the (n, 2) pixels ``uv`` (cv2.remap, whose maps must be
    narrower than 2**15: the pixels are laid out in rows of ``_SAMPLE_ROW``)."""
    n = len(uv)
    rows = -(-n // _SAMPLE_ROW)
    mx = np.zeros(rows * _SAMPLE_ROW, np.float32)
    my = np.zeros(rows * _SAMPLE_ROW, np.float32)
    mx[:n], my[:n] = uv[:, 0], uv[:, 1]
    mx, my = mx.reshape(rows, _SAMPLE_ROW), my.reshape(rows, _SAMPLE_ROW)
    return [cv2.remap(m, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()[:n] for m in maps]


def _visible(z: np.ndarray, uv: np.ndarray, width: int, cell: int) -> np.ndarray:
    """(n,) bool: within ZBUFFER_TOLERANCE_M of the nearest point in the same ``cell`` x ``cell`` pixel cell."""
    c = np.floor(uv / cell).astype(np.int64)
    key = c[:, 1] * (width // cell + 2) + c[:, 0]
    nearest = np.full(int(key.max()) + 1, np.inf)
    np.minimum.at(nearest, key, z)
    return z <= nearest[key] + ZBUFFER_TOLERANCE_M


def _project(P: np.ndarray, T: np.ndarray, Ks: np.ndarray, hw: tuple[int, int], border: float):
    """Camera points, pixels and the mask of ``P`` that ``T`` puts in front, within ``border`` px of the image."""
    X = P @ T[:3, :3].T + T[:3, 3]
    z = X[:, 2]
    front = z > MIN_DEPTH_M
    uv = np.full((len(P), 2), -np.inf)
    uv[front] = X[front, :2] / z[front, None] * (Ks[0, 0], Ks[1, 1]) + Ks[:2, 2]
    h, w = hw
    inside = front & (uv[:, 0] >= -border) & (uv[:, 0] <= w - 1 + border)
    inside &= (uv[:, 1] >= -border) & (uv[:, 1] <= h - 1 + border)
    return X, uv, inside


def _observed(P: np.ndarray, V: np.ndarray, T: np.ndarray, img: np.ndarray, Ks: np.ndarray, cell: int):
    """The camera points of ``P`` that ``T`` puts in view (one pixel inside the edges) and on the visible surface,
    their pixels and their values ``V``, or None when fewer than MIN_POINTS are."""
    h, w = img.shape
    X, uv, ok = _project(P, T, Ks, (h, w), -1.0)  # one pixel inside the edges: the gradient is defined
    if ok.sum() < MIN_POINTS:
        return None
    X, uv, v = X[ok], uv[ok], V[ok]
    vis = _visible(X[:, 2], uv, w, cell)
    if vis.sum() < MIN_POINTS:
        return None
    return X[vis], uv[vis], v[vis]


def _correlation(P, V, T, img, Ks, cell) -> float:
    """Pearson correlation of the visible points' values with the photo's intensities at their projections."""
    seen = _observed(P, V, T, img, Ks, cell)
    if seen is None:
        return float("nan")
    (intensity,) = _sample([img], seen[1])
    c = np.corrcoef(intensity, seen[2])[0, 1]
    return float(c) if np.isfinite(c) else float("nan")


def refine_photometric(
    T_cam_from_cloud: np.ndarray,
    grey: np.ndarray,
    K: np.ndarray,
    points: np.ndarray,
    values: np.ndarray,
    levels: int,
    iterations: int,
) -> DirectRefinement:
    """Refine a camera pose by the photo's intensities at the coloured points' projections (module docstring).

    Args:
        T_cam_from_cloud: (4, 4) the start pose, x_cam = R p + t.
        grey: (H, W) float32 intensity of the photo in [0, 1]; ``K`` (3, 3) its intrinsics.
        points: (N, 3) the cloud's coloured points (cloud frame, m); ``values`` (N,) their intensities in [0, 1].
        levels: pyramid levels (the coarsest at 1/2**(levels-1)); 0: no refinement.
        iterations: Gauss-Newton steps per level at most.
    """
    T0 = np.asarray(T_cam_from_cloud, np.float64)
    if levels <= 0:
        return DirectRefinement(T0.copy(), 0.0, 0)
    T = T0.copy()
    grey = np.ascontiguousarray(grey, np.float32)
    points = np.asarray(points, np.float64)
    values = np.asarray(values, np.float64)
    done = 0
    near0, full = None, None  # the start pose's points near the view; the full-size level (img, Ks)
    for level in reversed(range(int(levels))):
        img, Ks = _level(grey, K, 2**level)
        if level == 0:
            full = (img, Ks)
        h, w = img.shape
        gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        _, _, near = _project(points, T, Ks, (h, w), VIEW_MARGIN * max(h, w))
        if near0 is None:
            near0 = near
        P, V = points[near], values[near]
        cell = max(1, ZBUFFER_CELL_PX >> level)
        fx, fy = Ks[0, 0], Ks[1, 1]
        complete = True
        for _ in range(int(iterations)):
            seen = _observed(P, V, T, img, Ks, cell)
            if seen is None:
                complete = False
                break
            X, uv, v = seen
            intensity, ix, iy = _sample([img, gx, gy], uv)
            A = np.stack([intensity, np.ones_like(intensity)], axis=1)
            a, b = np.linalg.lstsq(A, v, rcond=None)[0]
            r = a * intensity + b - v
            z = X[:, 2]
            # d r / d X: a (dI/du du/dX + dI/dv dv/dX), with du/dX = (fx/z, 0, -fx x/z^2), dv/dX = (0, fy/z, -fy y/z^2)
            gu, gv = a * ix * fx / z, a * iy * fy / z
            g = np.stack([gu, gv, -(gu * X[:, 0] + gv * X[:, 1]) / z], axis=1)
            sw = np.sqrt(np.minimum(1.0, HUBER / np.maximum(np.abs(r), 1e-12)))  # Huber's weights, square-rooted
            J = np.concatenate([np.cross(X, g), g], axis=1) * sw[:, None]
            T_new, moved = pose_step(J, r * sw, T)
            if not np.isfinite(T_new).all():
                complete = False
                break
            T = T_new
            if moved < CONVERGED:
                break
        if not complete:
            break
        done += 1
    img, Ks = full if full is not None else _level(grey, K, 1)
    before = _correlation(points, values, T0, img, Ks, ZBUFFER_CELL_PX)
    after = _correlation(points, values, T, img, Ks, ZBUFFER_CELL_PX)
    if not (after >= before):  # the photo agrees less (or cannot tell): keep the start pose
        return DirectRefinement(T0.copy(), 0.0, done, (before, before))
    start = points[near0] @ T0[:3, :3].T + T0[:3, 3]
    end = points[near0] @ T[:3, :3].T + T[:3, 3]
    shift = float(np.sqrt(np.mean(np.sum((end - start) ** 2, axis=1)))) if len(start) else 0.0
    return DirectRefinement(T, shift, done, (before, after))
