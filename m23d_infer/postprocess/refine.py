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

Implementation: the window search is :class:`_WindowSearch` (BLAS products per tile, the near-maxima
re-scored exactly, windows reused across radii) and the fits' inlier test projects in numpy where that
cannot change it (:func:`_close`). Both give the reference's matches and similarities to the bit
(:func:`_guided_reference`; tests/test_postprocess_fast.py). Without distortion the fits are
:func:`m23d_infer.postprocess.pose_fit.fit_pose` (the minimum ``cv2.solvePnPRefineLM`` stops near, in about
two thirds of its time): the same pose to the bit as :func:`_refine_pose_reference` with ``fit="numpy"``, and
within 1e-6 of it with OpenCV's fits (its default). ``python -m m23d.bench.profile_refine`` times both.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from m23d_infer.config import MatchingConfig
from m23d_infer.postprocess.matching import SINGLE_THREAD_GEMM_MNK
from m23d_infer.postprocess.pose_fit import fit_pose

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
#: Side (fine-map cells) of the tiles whose points' windows are scored together (the reference search) ...
TILE_CELLS = 8
#: ... and in the fast one (one BLAS product per tile, its points against the (tile + 2 r)^2 pixels around).
WINDOW_TILE_CELLS = 12
#: Window scores are kept for the later (smaller) radii while they are at most this many
#: float32 values (64 MiB; 3,600 points at radius 12 take 2.3 M).
WINDOW_CACHE_SCORES = 1 << 24
#: At most this many window scores are computed at once otherwise (16 MiB).
_WINDOW_CHUNK_SCORES = 1 << 22
#: float32 unit roundoff (the error bound of the BLAS scores).
_UNIT_ROUNDOFF = 2.0**-24
#: The fits' inlier test projects in numpy only where no error lies this close (px) to the limit.
_CLOSE_GUARD_PX = 1e-6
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
        return cls(
            np.ascontiguousarray(np.moveaxis(img_fine, 0, -1), dtype=np.float32),
            np.ascontiguousarray(pcd_fine, dtype=np.float32),
            np.asarray(points, np.float64),
        )


def guided_matches(
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    img_fine: np.ndarray,
    pcd_fine: np.ndarray,
    points: np.ndarray,
    radius: float,
    stride: int = 1,
    dist: np.ndarray | None = None,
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
        (pixels (M, 2) float64 model px, point indices (M,) int64, cosine similarities (M,)), the same
        to the bit as :func:`_guided_reference` (see :class:`_WindowSearch`).
    """
    fine = _FineInputs.build(img_fine, pcd_fine, points)
    r = max(0, int(round(radius / stride)))
    return _WindowSearch(fine, stride, r, keep=False).search(R, t, np.asarray(K, np.float64), radius, dist)


def _visible_cells(fine: _FineInputs, R, t, K, stride, dist, max_points: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The points that (R, t) puts in front of the camera, inside the fine map and not behind the surface
    (z-buffer, module docstring), and the map cell (u, v) nearest to each one's projection. With
    ``max_points`` > 0 and more visible points than that, ``max_points`` of them evenly spaced in point order."""
    hs, ws, _ = fine.grid.shape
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
    if len(idx) == 0:
        return idx, cell
    zb = max(1, ZBUFFER_CELL_PX // stride)
    key = (cell[:, 1] // zb) * (ws // zb + 1) + cell[:, 0] // zb
    nearest = np.full(int(key.max()) + 1, np.inf)
    np.minimum.at(nearest, key, z)
    visible = np.flatnonzero(z <= nearest[key] + ZBUFFER_TOLERANCE_M)
    if 0 < max_points < len(visible):
        visible = visible[(np.arange(max_points) * len(visible)) // max_points]
    return idx[visible], cell[visible]


def _empty_matches() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0)


def _guided_reference(fine: _FineInputs, R, t, K, radius, stride, dist, max_points: int = 0):
    """The reference window search (the fast one, :class:`_WindowSearch`, must equal it; tests compare them).

    Points grouped by TILE_CELLS x TILE_CELLS tile of the map: the similarities of a tile's points to
    every map pixel their windows span at once (np.einsum), then each window's picked out of them, its
    first maximum (window pixels in row-major order, clipped at the map's edges) taken.
    """
    hs, ws, df = fine.grid.shape
    idx, cell = _visible_cells(fine, R, t, K, stride, dist, max_points)
    if len(idx) == 0:
        return _empty_matches()
    r = max(0, int(round(radius / stride)))
    du, dv = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
    du, dv = du.ravel(), dv.ravel()
    key = (cell[:, 1] // TILE_CELLS) * (ws // TILE_CELLS + 1) + cell[:, 0] // TILE_CELLS
    order = np.argsort(key, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(key[order]) != 0])
    pix, sims = np.empty((len(idx), 2)), np.empty(len(idx))
    for sel in np.split(order, starts[1:]):
        c = cell[sel]
        u0, u1 = max(int(c[:, 0].min()) - r, 0), min(int(c[:, 0].max()) + r, ws - 1)
        v0, v1 = max(int(c[:, 1].min()) - r, 0), min(int(c[:, 1].max()) + r, hs - 1)
        box = fine.grid[v0 : v1 + 1, u0 : u1 + 1].reshape(-1, df)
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


class _WindowSearch:
    """The window search of :func:`_guided_reference`, the same to the bit, about 5-10x faster.

    * Scores by BLAS: the points of a ``tile`` x ``tile`` tile of map cells against the (tile + 2r)^2
      pixels their windows span, one ``np.matmul`` over a view of the zero-padded map (no copy; products
      small enough that OpenBLAS runs them on one thread, ``SINGLE_THREAD_GEMM_MNK``). Each point's
      window is then read out of the tile's scores through a strided view (no index arithmetic per pixel).
    * The same maximum as the reference: BLAS adds the products in another order than np.einsum, so
      its scores differ from the reference's by a few float32 ulps and near-ties could flip. Every
      window pixel whose BLAS score is within ``tol`` of the window's BLAS maximum is re-scored with
      np.einsum exactly as the reference does, and the best of those (ties: first in row-major order)
      is taken. ``tol`` bounds the difference of any two float32 summation orders of a ``Df``-term dot
      product (``2 gamma_Df |a| max|f|``, Higham's bound, with a factor 4 of margin), so the
      reference's maximum is always among the re-scored pixels: same pixels, same similarities.
    * Reuse across radii (``keep``): the window scores that a search computed are kept while they fit
      ``WINDOW_CACHE_SCORES``; a later, smaller window that lies inside one a point had is read from
      it instead of re-scored (a pixel's score does not depend on the pose). On the TUM frame, 70 % of
      the radius-8 windows lie inside the radius-12 ones, and 85-95 % of the later ones inside those.

    Non-finite descriptors fall back to the reference (its argmax semantics for NaN).
    """

    def __init__(self, fine: _FineInputs, stride: int, r_max: int, keep: bool = True, tile: int = WINDOW_TILE_CELLS):
        self.fine, self.stride, self.tile = fine, int(stride), int(tile)
        self.pad = max(0, int(r_max))
        self.finite = bool(np.isfinite(fine.grid).all() and np.isfinite(fine.descriptors).all())
        self.keep = keep
        # window scores kept for later searches: (point -> row or -1, centre cells (m, 2), r, scores (m, W, W))
        self.kept: list[tuple[np.ndarray, np.ndarray, int, np.ndarray]] = []
        self.kept_scores = 0
        if not self.finite:
            return
        hs, ws, df = fine.grid.shape
        p, T = self.pad, self.tile
        self.grid_p = np.zeros((hs + 2 * p + T, ws + 2 * p + T, df), np.float32)
        self.grid_p[p : p + hs, p : p + ws] = fine.grid
        self.grid_flat = fine.grid.reshape(-1, df)
        gamma = df * _UNIT_ROUNDOFF / (1 - df * _UNIT_ROUNDOFF)
        # norms from float32 sums of squares (relative error <= gamma), enlarged by 2 gamma to bound them from above
        g2 = np.einsum("nd,nd->n", self.grid_flat, self.grid_flat)
        gmax = float(np.sqrt(g2.max() * (1 + 2 * gamma))) if g2.size else 0.0
        a = np.sqrt(np.einsum("nd,nd->n", fine.descriptors, fine.descriptors).astype(np.float64) * (1 + 2 * gamma))
        self.tol = 4 * 2 * gamma * a * gmax + 1e-30  # (N,) float64

    def search(self, R, t, K, radius, dist, max_points: int = 0):
        if not self.finite:
            return _guided_reference(self.fine, R, t, K, radius, self.stride, dist, max_points)
        idx, cell = _visible_cells(self.fine, R, t, K, self.stride, dist, max_points)
        if len(idx) == 0:
            return _empty_matches()
        r = max(0, int(round(radius / self.stride)))
        if r > self.pad:
            raise ValueError(f"radius {r} cells exceeds the padding {self.pad} of this search")
        w = 2 * r + 1
        best_q, sims = np.empty(len(idx), np.int64), np.empty(len(idx))
        todo = np.ones(len(idx), bool)
        for row_of, cell0, r0, scores0 in reversed(self.kept):  # the latest first: the nearest centres
            if r > r0:
                continue
            row = row_of[idx]
            off = cell - cell0[np.maximum(row, 0)] + (r0 - r)  # (u, v) of the window's corner in the kept one
            sel = np.flatnonzero(todo & (row >= 0) & (off >= 0).all(axis=1) & (off <= 2 * (r0 - r)).all(axis=1))
            if len(sel) == 0:
                continue
            s, k = scores0.strides, 2 * (r0 - r) + 1
            view = np.ndarray((len(scores0), k, k, w, w), np.float32, scores0, 0, (s[0], s[1], s[2], s[1], s[2]))
            for part in self._chunks(len(sel), w):
                q = sel[part]
                win = view[row[q], off[q, 1], off[q, 0]].reshape(len(q), w * w)
                best_q[q], sims[q] = self._pick(win, idx[q], cell[q], r)
            todo[sel] = False
        rest = np.flatnonzero(todo)
        if len(rest):
            # in tile order (what _score_windows reads), so that a chunk's tiles are few and dense
            tiles_x = self.fine.grid.shape[1] // self.tile + 1
            rest = rest[np.argsort((cell[rest, 1] // self.tile) * tiles_x + cell[rest, 0] // self.tile, kind="stable")]
            keep = self.keep and self.kept_scores + len(rest) * w * w <= WINDOW_CACHE_SCORES
            scores = np.empty((len(rest), w, w), np.float32) if keep else None
            for part in self._chunks(len(rest), w):
                q = rest[part]
                win = self._score_windows(idx[q], cell[q], r, None if scores is None else scores[part])
                best_q[q], sims[q] = self._pick(win.reshape(len(q), w * w), idx[q], cell[q], r)
            if keep:
                row_of = np.full(len(self.fine.points), -1, np.int64)
                row_of[idx[rest]] = np.arange(len(rest))
                self.kept.append((row_of, cell[rest], r, scores))
                self.kept_scores += scores.size
        pix = np.empty((len(idx), 2))
        pix[:, 0] = (cell[:, 0] + best_q % w - r) * self.stride
        pix[:, 1] = (cell[:, 1] + best_q // w - r) * self.stride
        return pix, idx.astype(np.int64), sims

    @staticmethod
    def _chunks(n: int, w: int):
        step = max(1, _WINDOW_CHUNK_SCORES // (w * w))
        return [slice(a, min(a + step, n)) for a in range(0, n, step)]

    def _score_windows(self, pts: np.ndarray, cell: np.ndarray, r: int, out: np.ndarray | None = None) -> np.ndarray:
        """(n, W, W) BLAS scores of each point's window, -inf on pixels outside the map (into ``out``).
        The points must come in tile order (row of tiles, then column: as ``search`` sorts them)."""
        T, p, w = self.tile, self.pad, 2 * r + 1
        b = T + 2 * r
        hs, ws, _ = self.fine.grid.shape
        desc = self.fine.descriptors[pts]
        ty, tx = cell[:, 1] // T, cell[:, 0] // T
        key = ty * (ws // T + 1) + tx
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        # at most m_max points a product (b * df * m_max multiply-adds): OpenBLAS runs it on one thread
        m_max = max(1, SINGLE_THREAD_GEMM_MNK // (b * self.fine.grid.shape[2]))
        rank = np.arange(len(key)) - np.repeat(starts, np.diff(np.r_[starts, len(key)]))
        starts = np.flatnonzero(rank % m_max == 0)
        ends = np.r_[starts[1:], len(key)]
        oy, ox = cell[:, 1] - ty * T, cell[:, 0] - tx * T
        out = np.empty((len(key), w, w), np.float32) if out is None else out
        for a, e, y, x in zip(starts.tolist(), ends.tolist(), ty[starts].tolist(), tx[starts].tolist()):
            y0, x0 = y * T + p - r, x * T + p - r
            s = np.matmul(self.grid_p[y0 : y0 + b, x0 : x0 + b], desc[a:e].T)  # (b, b, m): b small products
            st = s.strides
            view = np.ndarray((T, T, e - a, w, w), np.float32, s, 0, (st[0], st[1], st[2], st[0], st[1]))
            out[a:e] = view[oy[a:e], ox[a:e], np.arange(e - a)]
        d = np.arange(-r, r + 1)
        edge = np.flatnonzero((cell[:, 0] < r) | (cell[:, 0] >= ws - r) | (cell[:, 1] < r) | (cell[:, 1] >= hs - r))
        if len(edge):
            vv, uu = cell[edge, 1:] + d, cell[edge, :1] + d
            off_v = np.where((vv >= 0) & (vv < hs), np.float32(0), np.float32(-np.inf))
            off_u = np.where((uu >= 0) & (uu < ws), np.float32(0), np.float32(-np.inf))
            out[edge] += off_v[:, :, None] + off_u[:, None, :]
        return out

    def _pick(self, win: np.ndarray, pts: np.ndarray, cell: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
        """Per row of ``win`` (n, W*W) BLAS scores: (window index of the reference's maximum, its np.einsum score)."""
        w = 2 * r + 1
        rows = np.arange(len(win))
        best = win.argmax(axis=1)
        thr = np.nextafter((win[rows, best] - self.tol[pts]).astype(np.float32), np.float32(-np.inf))
        near = win >= thr[:, None]  # the pixels that may hold the reference's maximum
        count = near.view(np.uint8).sum(axis=1, dtype=np.uint16 if w * w < 1 << 16 else np.uint32)
        tied = np.flatnonzero(count > 1)
        e = self._exact(pts, cell, best, r)
        if len(tied):  # every near pixel of a tied row re-scored: the highest, then the first in row-major order
            ti, tq = np.nonzero(near[tied])
            et = self._exact(pts[tied[ti]], cell[tied[ti]], tq, r)
            order = np.lexsort((tq, -et, ti))
            first = order[np.r_[True, ti[order][1:] != ti[order][:-1]]]
            best[tied], e[tied] = tq[first], et[first]
        return best, e.astype(np.float64)

    def _exact(self, pts: np.ndarray, cell: np.ndarray, q: np.ndarray, r: int) -> np.ndarray:
        """(n,) float32 np.einsum scores of points ``pts`` at window index ``q`` around ``cell``: the reference's
        values to the bit (np.einsum adds a contiguous row pair's products in the same order at any shape)."""
        w, ws = 2 * r + 1, self.fine.grid.shape[1]
        pix = (cell[:, 1] + q // w - r) * ws + (cell[:, 0] + q % w - r)
        return np.einsum("nd,nd->n", self.fine.descriptors.take(pts, axis=0), self.grid_flat.take(pix, axis=0))


def _close(obj, pix, rvec, tvec, K, dist, limit: float, fast: bool) -> np.ndarray:
    """(M,) bool: the matches whose reprojection error under (rvec, tvec) is below ``limit`` px, as
    ``cv2.projectPoints`` computes it. ``fast``: the projection in numpy (no distortion) where every error
    is farther than ``_CLOSE_GUARD_PX`` from ``limit`` (the two differ by ~1e-13 px, so the mask is the
    same); else OpenCV's."""
    if fast and dist is None:
        R, _ = cv2.Rodrigues(rvec)
        cam = obj @ R.T + tvec.reshape(1, 3)
        uv = cam[:, :2] / cam[:, 2:3] @ K[:2, :2].T + K[:2, 2]
        err = np.linalg.norm(uv - pix, axis=1)
        safe = np.isfinite(err).all() and (cam[:, 2] > 0).all()
        if safe and np.abs(err - limit).min(initial=np.inf) > _CLOSE_GUARD_PX:
            return err < limit
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    return np.linalg.norm(proj.reshape(-1, 2) - pix, axis=1) < limit


def _refine(
    fine: _FineInputs, R, t, K, cfg: MatchingConfig, stride: int, dist, search, fast: bool = True, fit: str = "numpy"
) -> RefinedPose:
    """The rounds of :func:`refine_pose`, matching by ``search(R, t, K, radius, dist, max_points)``; the pose fits
    by :func:`m23d_infer.postprocess.pose_fit.fit_pose` (``fit="numpy"``, without distortion) or by
    ``cv2.solvePnPRefineLM`` (``"opencv"``, and always with distortion)."""
    rvec, _ = cv2.Rodrigues(np.asarray(R, np.float64))
    tvec = np.asarray(t, np.float64).reshape(3, 1)
    done, count = [], 0
    for radius in refine_radii(cfg):
        Rk, _ = cv2.Rodrigues(rvec)
        pix, idx, _ = search(Rk, tvec.ravel(), K, radius, dist, int(cfg.refine_max_points))
        if len(idx) < MIN_REFINE_MATCHES:
            break
        obj = fine.points[idx]
        r_new, t_new = rvec.copy(), tvec.copy()
        for _ in range(FITS_PER_RADIUS):
            close = _close(obj, pix, r_new, t_new, K, dist, cfg.refine_inlier_factor * radius, fast)
            if close.sum() < MIN_REFINE_MATCHES:
                break
            if fit == "numpy" and dist is None:
                r_new, t_new = fit_pose(obj[close], pix[close], r_new, t_new, K)
            else:
                r_new, t_new = cv2.solvePnPRefineLM(obj[close], pix[close], K, dist, r_new, t_new, _LM_CRITERIA)
        if not (np.isfinite(r_new).all() and np.isfinite(t_new).all()):
            break
        rvec, tvec, count = r_new, t_new, len(idx)
        done.append(radius)
    Rk, _ = cv2.Rodrigues(rvec)
    return RefinedPose(Rk, tvec.ravel(), tuple(done), count)


def refine_pose(
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    img_fine: np.ndarray,
    pcd_fine: np.ndarray,
    points: np.ndarray,
    cfg: MatchingConfig,
    stride: int = 1,
    dist: np.ndarray | None = None,
) -> RefinedPose:
    """Refine a pose by guided matching at shrinking radii (see the module docstring).

    Args: as :func:`guided_matches`; ``cfg`` gives the radii (:func:`refine_radii`) and
    ``refine_inlier_factor``. Returns the input pose unchanged when refinement is off, or the pose
    after the last round that had at least ``MIN_REFINE_MATCHES`` matches and stayed finite.
    The same pose, to the bit, as :func:`_refine_pose_reference` with ``fit="numpy"`` (tests/test_postprocess_fast.py).
    """
    K = np.asarray(K, np.float64)
    radii = refine_radii(cfg)
    if not radii:
        return _refine(None, R, t, K, cfg, stride, dist, None)
    fine = _FineInputs.build(img_fine, pcd_fine, points)  # once for every radius
    r_max = max(int(round(r / stride)) for r in radii)
    search = _WindowSearch(fine, stride, r_max, keep=True)
    return _refine(fine, R, t, K, cfg, stride, dist, search.search)


def _refine_pose_reference(
    R, t, K, img_fine, pcd_fine, points, cfg: MatchingConfig, stride: int = 1, dist=None, fit: str = "opencv"
) -> RefinedPose:
    """:func:`refine_pose` with the reference window search (:func:`_guided_reference`), OpenCV's inlier test and
    by default OpenCV's pose fit (``fit="numpy"``: the fast path's, so that the two give the same pose to the bit);
    for the tests and the benchmarks."""
    K = np.asarray(K, np.float64)
    fine = _FineInputs.build(img_fine, pcd_fine, points)

    def search(R_, t_, K_, radius, dist_, max_points):
        return _guided_reference(fine, R_, t_, K_, radius, stride, dist_, max_points)

    return _refine(fine, R, t, K, cfg, stride, dist, search, fast=False, fit=fit)
