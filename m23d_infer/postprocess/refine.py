"""Pose-guided refinement: re-match the fine descriptors around the projections of the current pose.

RANSAC's pose is only as precise as the correspondences behind it, and fine matching picks one
pixel per point inside a whole coarse patch (up to ``cell_px * 2**(image_levels - 1)`` px across: 40 for
`lite`, 80 for `small`). With a pose in hand the search can
be local instead: every stage-0 point that the pose puts in the image and in front of the surface
is matched to the pixel of highest descriptor similarity within ``radius`` px of its projection,
and the pose is re-fitted (Levenberg-Marquardt) to the matches within ``inlier_factor * radius``
px; the radius then shrinks (``MatchingConfig.refine_*``) and the search repeats.

Self-occlusion: a point counts only when its depth is within ``ZBUFFER_TOLERANCE_M`` of the
nearest projected point in its ``ZBUFFER_CELL_PX`` x ``ZBUFFER_CELL_PX`` image cell (points
behind the visible surface would be matched to the surface's pixels).

Frames: ``R``, ``t`` map cloud points into the camera frame (x_cam = R p + t); pixels are those of
the model input (the frame of ``K``), (u, v) integer = pixel centre.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from m23d_infer.config import MatchingConfig

__all__ = ["RefinedPose", "refine_pose", "refine_radii", "guided_matches"]

#: Side of the image cells (model px) of the z-buffer that drops self-occluded points ...
ZBUFFER_CELL_PX = 4
#: ... and how far (m) behind a cell's nearest point a point may lie and still count as visible.
ZBUFFER_TOLERANCE_M = 0.1
#: Points closer to the camera than this (m) are not projected.
MIN_DEPTH_M = 0.1
#: Fewer matches than this end the refinement (the pose so far is kept).
MIN_REFINE_MATCHES = 12
#: Pose re-fits (inlier selection + Levenberg-Marquardt) per search radius.
FITS_PER_RADIUS = 3
#: Side (fine-map cells) of the tiles whose points' windows are scored together.
TILE_CELLS = 8
_LM_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-10)


@dataclass
class RefinedPose:
    """Outcome of ``refine_pose``.

    Attributes:
        R: (3, 3) rotation cloud -> camera; the input pose when nothing could be refined.
        t: (3,) translation (m).
        radii: the search radii (px) that were run to the end.
        num_matches: guided matches in the last round run (0 when none ran).
    """

    R: np.ndarray
    t: np.ndarray
    radii: tuple[float, ...]
    num_matches: int

    @property
    def refined(self) -> bool:
        return len(self.radii) > 0


def refine_radii(cfg: MatchingConfig) -> tuple[float, ...]:
    """The search radii (px): ``refine_radius_px`` shrunk by ``refine_shrink`` down to
    ``refine_min_radius_px`` (that one included); () when ``refine_radius_px`` is 0 (off)."""
    r, out = float(cfg.refine_radius_px), []  # MatchingConfig has checked the ranges
    if r == 0:
        return ()
    floor = min(float(cfg.refine_min_radius_px), r)
    while r > floor + 1e-9:
        out.append(r)
        r *= float(cfg.refine_shrink)
    return tuple(out) + (floor,)


@dataclass(frozen=True)
class _FineInputs:
    """The fine map and the point descriptors in the layout the search reads (built once per pose)."""

    grid: np.ndarray  # (Hs, Ws, Df) float32, channels last
    descriptors: np.ndarray  # (N, Df) float32
    points: np.ndarray  # (N, 3) float64

    @classmethod
    def build(cls, img_fine: np.ndarray, pcd_fine: np.ndarray, points: np.ndarray) -> "_FineInputs":
        return cls(np.ascontiguousarray(np.moveaxis(img_fine, 0, -1), dtype=np.float32),
                   np.asarray(pcd_fine, np.float32), np.asarray(points, np.float64))


def guided_matches(
    R: np.ndarray, t: np.ndarray, K: np.ndarray, img_fine: np.ndarray, pcd_fine: np.ndarray,
    points: np.ndarray, radius: float, stride: int = 1, dist: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match every visible point to the most similar pixel near its projection under (R, t).

    Args:
        R, t: (3, 3), (3,) pose cloud -> camera.
        K: (3, 3) intrinsics of the model input.
        img_fine: (Df, H/s, W/s) L2-normalised fine image map.
        pcd_fine: (N, Df) L2-normalised point descriptors of ``points``.
        points: (N, 3) the stage-0 points (cloud frame, m).
        radius: search half-width (model px) around each projection.
        stride: the fine map's pixel stride s.
        dist: OpenCV distortion coefficients of the image, or None.

    Returns:
        (pixels (M, 2) float64 model px, point indices (M,) int64, cosine similarities (M,)).
    """
    return _guided(_FineInputs.build(img_fine, pcd_fine, points), R, t, np.asarray(K, np.float64), radius, stride, dist)


def _guided(fine: _FineInputs, R, t, K, radius, stride, dist):
    hs, ws, df = fine.grid.shape
    cam = fine.points @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(1, 3)
    front = cam[:, 2] > MIN_DEPTH_M
    idx = np.flatnonzero(front)
    if dist is None:
        uv = cam[idx, :2] / cam[idx, 2:3] @ K[:2, :2].T + K[:2, 2]
    else:
        uv = cv2.projectPoints(cam[idx], np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
    cell = np.rint(uv / stride).astype(np.int64)  # nearest fine-map cell
    inside = (cell[:, 0] >= 0) & (cell[:, 0] < ws) & (cell[:, 1] >= 0) & (cell[:, 1] < hs)
    idx, cell, z = idx[inside], cell[inside], cam[idx[inside], 2]
    empty = (np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0))
    if len(idx) == 0:
        return empty
    zb = max(1, ZBUFFER_CELL_PX // stride)
    key = (cell[:, 1] // zb) * (ws // zb + 1) + cell[:, 0] // zb
    nearest = np.full(int(key.max()) + 1, np.inf)
    np.minimum.at(nearest, key, z)
    visible = z <= nearest[key] + ZBUFFER_TOLERANCE_M
    idx, cell = idx[visible], cell[visible]
    r = max(0, int(round(radius / stride)))
    du, dv = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
    du, dv = du.ravel(), dv.ravel()
    # Points grouped by TILE_CELLS x TILE_CELLS tile of the map: the similarities of a tile's points to
    # every map pixel their windows span at once, then each window's picked out of them. np.einsum adds
    # the products in the same order as scoring each window alone, so the matches are the same to the
    # bit; a BLAS product (faster) rounds differently, and in these smooth maps near-ties then flip.
    key = (cell[:, 1] // TILE_CELLS) * (ws // TILE_CELLS + 1) + cell[:, 0] // TILE_CELLS
    order = np.argsort(key, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(key[order]) != 0])
    pix, sims = np.empty((len(idx), 2)), np.empty(len(idx))
    for sel in np.split(order, starts[1:]):
        c = cell[sel]
        u0, u1 = max(int(c[:, 0].min()) - r, 0), min(int(c[:, 0].max()) + r, ws - 1)
        v0, v1 = max(int(c[:, 1].min()) - r, 0), min(int(c[:, 1].max()) + r, hs - 1)
        box = fine.grid[v0:v1 + 1, u0:u1 + 1].reshape(-1, df)
        scores = np.einsum("nd,pd->np", fine.descriptors[idx[sel]], box)  # (n, box px)
        cu = np.clip(c[:, :1] + du[None], 0, ws - 1)
        cv_ = np.clip(c[:, 1:] + dv[None], 0, hs - 1)
        rows = np.arange(len(c))
        sim = scores[rows[:, None], (cv_ - v0) * (u1 - u0 + 1) + (cu - u0)]
        best = sim.argmax(axis=1)
        pix[sel, 0] = cu[rows, best] * stride
        pix[sel, 1] = cv_[rows, best] * stride
        sims[sel] = sim[rows, best]
    return pix, idx.astype(np.int64), sims


def refine_pose(
    R: np.ndarray, t: np.ndarray, K: np.ndarray, img_fine: np.ndarray, pcd_fine: np.ndarray,
    points: np.ndarray, cfg: MatchingConfig, stride: int = 1, dist: np.ndarray | None = None,
) -> RefinedPose:
    """Refine a pose by guided matching at shrinking radii (see the module docstring).

    Args: as :func:`guided_matches`; ``cfg`` gives the radii (:func:`refine_radii`) and
    ``refine_inlier_factor``. Returns the input pose unchanged when refinement is off, or the pose
    after the last round that had at least ``MIN_REFINE_MATCHES`` matches and stayed finite.
    """
    K = np.asarray(K, np.float64)
    rvec, _ = cv2.Rodrigues(np.asarray(R, np.float64))
    tvec = np.asarray(t, np.float64).reshape(3, 1)
    radii = refine_radii(cfg)
    fine = _FineInputs.build(img_fine, pcd_fine, points) if radii else None  # once for every radius
    done, count = [], 0
    for radius in radii:
        Rk, _ = cv2.Rodrigues(rvec)
        pix, idx, _ = _guided(fine, Rk, tvec.ravel(), K, radius, stride, dist)
        if len(idx) < MIN_REFINE_MATCHES:
            break
        obj = fine.points[idx]
        r_new, t_new = rvec.copy(), tvec.copy()
        for _ in range(FITS_PER_RADIUS):
            proj, _ = cv2.projectPoints(obj, r_new, t_new, K, dist)
            close = np.linalg.norm(proj.reshape(-1, 2) - pix, axis=1) < cfg.refine_inlier_factor * radius
            if close.sum() < MIN_REFINE_MATCHES:
                break
            r_new, t_new = cv2.solvePnPRefineLM(obj[close], pix[close], K, dist, r_new, t_new, _LM_CRITERIA)
        if not (np.isfinite(r_new).all() and np.isfinite(t_new).all()):
            break
        rvec, tvec, count = r_new, t_new, len(idx)
        done.append(radius)
    Rk, _ = cv2.Rodrigues(rvec)
    return RefinedPose(Rk, tvec.ravel(), tuple(done), count)
