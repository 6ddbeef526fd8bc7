"""Pose from pixel-point correspondences: PnP + RANSAC (OpenCV), then Levenberg-Marquardt on the inliers.

Method (``MatchingConfig.pnp_method``), chosen by ``bench/bench_pnp.py`` (2,000
synthetic correspondences, 1 px noise, 70/80/90 % outliers): ``"usac_magsac"``
(OpenCV USAC, MAGSAC++ score, sigma-consensus local optimisation) had no
failures at 90 % outliers and was the fastest; classic RANSAC with
P3P/AP3P/EPnP/ITERATIVE/SQPnP minimal solvers is kept selectable for comparison.

Determinism: the same inputs and seed give the same pose.
* USAC methods take the seed through ``UsacParams.randomGeneratorState``
  (per call, no global state: thread-safe).
* OpenCV's classic ``solvePnPRansac`` seeds its own RNG with a fixed constant
  on every call, so it is deterministic too, but ``seed`` has no effect on it.
  Nothing here calls ``cv2.setRNGSeed`` (that would be process-global, not thread-safe).

Cheirality: inliers must lie in front of the camera (z > 0). Correspondences of
points *behind* the camera (or of a mirrored, left-handed cloud) are explained by
the point-reflected cloud, not by any rigid pose; a weak pose is therefore checked
against the reflected cloud and fails with a reason when that fits much better.

Frames: ``R``, ``t`` map cloud points into the camera frame (x_cam = R p + t).
Pixels: OpenCV convention, (u, v) integer = pixel centre, in the frame of K.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from m23d_infer.config import PNP_METHOD_NAMES, MatchingConfig
from m23d_infer.errors import ConfigError

__all__ = ["PnPResult", "solve_pnp", "PNP_METHODS", "reprojection_errors", "required_correspondences"]

_USAC = {
    "usac_magsac": (cv2.SCORE_METHOD_MAGSAC, cv2.LOCAL_OPTIM_SIGMA),
    "usac_default": (cv2.SCORE_METHOD_MSAC, cv2.LOCAL_OPTIM_INNER_AND_ITER_LO),
    "usac_accurate": (cv2.SCORE_METHOD_MSAC, cv2.LOCAL_OPTIM_GC),
}
_CLASSIC = {
    "p3p": cv2.SOLVEPNP_P3P,
    "ap3p": cv2.SOLVEPNP_AP3P,
    "epnp": cv2.SOLVEPNP_EPNP,
    "iterative": cv2.SOLVEPNP_ITERATIVE,
    "sqpnp": cv2.SOLVEPNP_SQPNP,
}
#: Names accepted by ``MatchingConfig.pnp_method`` (the config checks them; this maps each to a solver).
PNP_METHODS = PNP_METHOD_NAMES
assert set(PNP_METHODS) == set(_USAC) | set(_CLASSIC), "PNP_METHOD_NAMES and the solvers here disagree"
#: The mirror check runs when fewer than this fraction of the correspondences are inliers ...
MIRROR_CHECK_BELOW = 0.5
#: ... and fails the pose when the mirrored cloud has more than this many times its inliers.
MIRROR_FACTOR = 2.0
#: RANSAC iterations of the mirror check at most (5000 find a 10 %-inlier fit with 99 % probability); fewer
#: when the fit to beat is strong (:func:`mirror_iterations`). The check runs USAC methods without their local
#: optimisation: it needs only an inlier count, which the LM refinement after RANSAC re-counts anyway, and
#: MAGSAC's sigma-consensus optimisation was ~85 % of its time (19.6 against 3.0 ms on the real TUM frame's 372
#: correspondences; docs/BENCHMARKS.md, *The mirror check without USAC's local optimisation*).
MIRROR_ITERATIONS = 5000
#: Correspondences per RANSAC sample assumed by :func:`mirror_iterations` (P3P takes 3, plus 1 to choose
#: among its solutions: the larger count, so the budget errs on the side of more iterations).
RANSAC_SAMPLE_SIZE = 4
_LM_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-10)


@dataclass
class PnPResult:
    """Outcome of ``solve_pnp``.

    Attributes:
        R: (3, 3) rotation cloud -> camera (identity when failed).
        t: (3,) translation (m) (zeros when failed).
        inliers: (K,) bool, reprojection error < threshold under the final pose
            and in front of the camera.
        success: a pose with at least ``min_correspondences`` inliers was found (and the
            correspondences do not fit a mirrored cloud much better).
        reason: why it failed ("" on success).
        method: the RANSAC variant used.
    """

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    success: bool
    reason: str = ""
    method: str = ""

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def T_cam_from_cloud(self) -> np.ndarray:
        """(4, 4) rigid transform, x_cam = R p + t."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T


def _fail(n: int, reason: str, method: str) -> PnPResult:
    return PnPResult(np.eye(3), np.zeros(3), np.zeros(n, bool), False, reason, method)


def reprojection_errors(pixels, points, K, dist, R, t) -> tuple[np.ndarray, np.ndarray]:
    """(K,) pixel reprojection errors and (K,) camera-frame depths of ``points`` under (R, t)."""
    pts = np.asarray(points, np.float64)
    z = pts @ np.asarray(R)[2] + t[2]
    rvec, _ = cv2.Rodrigues(np.asarray(R, np.float64))
    proj, _ = cv2.projectPoints(pts, rvec, np.asarray(t, np.float64), np.asarray(K, np.float64), dist)
    return np.linalg.norm(proj.reshape(-1, 2) - np.asarray(pixels, np.float64), axis=1), z


def _degenerate(pixels: np.ndarray, points: np.ndarray) -> str:
    if not (np.isfinite(pixels).all() and np.isfinite(points).all()):
        return "correspondences contain NaN or Inf"
    c = points - points.mean(0)
    sv = np.linalg.svd(c, compute_uv=False)
    scale = max(sv[0], 1e-12)
    if sv[0] < 1e-9 or sv[1] < 1e-6 * scale:
        return "the 3-D points are (nearly) identical or collinear"
    if np.ptp(pixels, axis=0).max() < 1e-6:
        return "all pixels are identical"
    return ""


def _ransac(method, obj, img, K, dist, cfg: MatchingConfig, seed: int, local_optim: bool = True):
    """One RANSAC call; returns (ok, rvec, tvec, inlier index array). ``local_optim`` False: a USAC method without
    its local optimisation (the mirror check's inlier count)."""
    if method in _USAC:
        score, lo = _USAC[method]
        lo = lo if local_optim else cv2.LOCAL_OPTIM_NULL
        p = cv2.UsacParams()
        p.threshold = float(cfg.pnp_reprojection_px)
        p.confidence = float(cfg.pnp_confidence)
        p.maxIterations = int(cfg.pnp_iterations)
        p.score = score
        p.loMethod = lo
        p.sampler = cv2.SAMPLING_UNIFORM
        p.isParallel = False
        p.randomGeneratorState = int(seed) & 0x7FFFFFFF
        ok, _, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, dist, params=p)
    else:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            obj,
            img,
            K,
            dist,
            iterationsCount=int(cfg.pnp_iterations),
            reprojectionError=float(cfg.pnp_reprojection_px),
            confidence=float(cfg.pnp_confidence),
            flags=_CLASSIC[method],
        )
    return bool(ok), rvec, tvec, (np.zeros(0, np.int64) if inl is None else np.asarray(inl).reshape(-1))


def mirror_iterations(num_inliers: int, n: int, confidence: float) -> int:
    """RANSAC iterations that find, with probability ``confidence``, a mirrored fit worth reporting.

    Such a fit has more than ``MIRROR_FACTOR * num_inliers`` of the ``n`` correspondences as inliers, so an
    inlier ratio w > MIRROR_FACTOR * num_inliers / n; the standard count log(1 - confidence) / log(1 - w**s)
    (s = ``RANSAC_SAMPLE_SIZE``) for that w, capped at ``MIRROR_ITERATIONS``. The mirrored cloud usually
    fits nothing, and RANSAC then runs its whole budget: this makes the check cheap after a strong pose."""
    w = min(MIRROR_FACTOR * max(num_inliers, 1) / max(n, 1), 1.0)
    fail = 1.0 - w**RANSAC_SAMPLE_SIZE
    if fail <= 0.0:
        return 1
    needed = np.log1p(-min(confidence, 1.0 - 1e-12)) / np.log(fail)
    return int(min(MIRROR_ITERATIONS, max(1, np.ceil(needed))))


def required_correspondences(cfg: MatchingConfig) -> int:
    """The fewest correspondences a pose is fitted from: ``min_correspondences``, and PnP's 4 at least."""
    return max(int(cfg.min_correspondences), 4)


def solve_pnp(
    pixels: np.ndarray,
    points: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray | None,
    cfg: MatchingConfig,
    seed: int = 0,
    method: str | None = None,
    check_mirror: bool = True,
) -> PnPResult:
    """Estimate the camera pose from 2-D/3-D correspondences.

    Args:
        pixels: (K, 2) pixel coordinates (u, v) in the image that ``K`` describes.
        points: (K, 3) cloud points (m), same order.
        K: (3, 3) intrinsics.
        dist: OpenCV distortion coefficients or None (no distortion).
        cfg: ``pnp_method``, ``pnp_reprojection_px``, ``pnp_iterations``,
            ``pnp_confidence``, ``min_correspondences``.
        seed: RANSAC seed (USAC methods; see the module docstring).
        method: overrides ``cfg.pnp_method`` (benchmarks).
        check_mirror: when fewer than ``MIRROR_CHECK_BELOW`` of the correspondences are inliers, also
            solve for the point-reflected cloud; if that explains more than ``MIRROR_FACTOR`` x as many,
            fail with a reason (points behind the camera, or a left-handed cloud frame).

    Returns:
        PnPResult; never raises for bad correspondences (success False with a reason).

    Raises:
        ConfigError: unknown method.
    """
    method = method or cfg.pnp_method
    if method not in PNP_METHODS:
        raise ConfigError(f"unknown pnp_method {method!r}; choose one of {PNP_METHODS}")
    img = np.ascontiguousarray(np.asarray(pixels, np.float64).reshape(-1, 2))
    obj = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
    n = len(img)
    if len(obj) != n:
        return _fail(max(n, len(obj)), f"{n} pixels but {len(obj)} points", method)
    need = required_correspondences(cfg)
    if n < need:
        return _fail(n, f"{n} correspondences; at least {need} are needed", method)
    bad = _degenerate(img, obj)
    if bad:
        return _fail(n, bad, method)
    Kd = np.asarray(K, np.float64).reshape(3, 3)
    dd = np.zeros(5) if dist is None else np.asarray(dist, np.float64).reshape(-1)
    try:
        res = _solve(method, obj, img, Kd, dd, cfg, seed, need)
        if check_mirror and res.num_inliers < MIRROR_CHECK_BELOW * n:
            # Correspondences of points behind the camera (or of a mirrored, left-handed cloud) fit the
            # point-reflected cloud -p: x_cam = R (-p) - t. A rigid pose explains only a few of them.
            budget = mirror_iterations(res.num_inliers, n, float(cfg.pnp_confidence))
            quick = replace(cfg, pnp_iterations=min(int(cfg.pnp_iterations), budget))
            mirrored = _solve(method, -obj, img, Kd, dd, quick, seed, need, local_optim=False)
            if mirrored.num_inliers >= need and mirrored.num_inliers > MIRROR_FACTOR * max(res.num_inliers, 1):
                return PnPResult(
                    res.R,
                    res.t,
                    res.inliers,
                    False,
                    f"the correspondences fit a mirrored cloud ({mirrored.num_inliers} vs {res.num_inliers} inliers): "
                    "the matched points lie behind the camera, or the cloud's frame is left-handed (a flipped axis)",
                    method,
                )
    except cv2.error as exc:
        text = str(exc).strip()
        msg = text.splitlines()[-1].split(" error: ", 1)[-1] if text else "unknown error"
        return _fail(n, f"OpenCV could not solve PnP: {msg}", method)
    return res


def _solve(method, obj, img, Kd, dd, cfg: MatchingConfig, seed: int, need: int, local_optim: bool = True) -> PnPResult:
    """RANSAC (``local_optim``: see :func:`_ransac`), then LM refinement on the inliers (twice); raises cv2.error."""
    n = len(img)
    thr = float(cfg.pnp_reprojection_px)
    ok, rvec, tvec, _ = _ransac(method, obj, img, Kd, dd, cfg, seed, local_optim)
    if not ok or rvec is None or not np.isfinite(rvec).all() or not np.isfinite(tvec).all():
        return _fail(n, "RANSAC found no pose consistent with the correspondences", method)
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    for _ in range(2):  # refine on the inliers, re-select inliers, refine again
        err, z = reprojection_errors(img, obj, Kd, dd, R, t)
        inl = (err < thr) & (z > 0)
        if inl.sum() < need:
            break
        rvec, tvec = cv2.solvePnPRefineLM(
            obj[inl], img[inl], Kd, dd, cv2.Rodrigues(R)[0], t.reshape(3, 1).copy(), _LM_CRITERIA
        )
        R, _ = cv2.Rodrigues(rvec)
        t = tvec.reshape(3)
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        return _fail(n, "the refined pose is not finite", method)
    err, z = reprojection_errors(img, obj, Kd, dd, R, t)
    inl = (err < thr) & (z > 0)
    if not np.isfinite(err).all():
        inl &= np.isfinite(err)
    if inl.sum() < need:
        return PnPResult(R, t, inl, False, f"only {int(inl.sum())} inliers; at least {need} are needed", method)
    return PnPResult(R, t, inl, True, "", method)
