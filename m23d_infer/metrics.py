"""The published registration metrics (docs/DESIGN.md §7, the paper's §IV "Metrics").

* **Inlier Ratio (IR)** of a pair: the fraction of its correspondences (pixel y_i,
  cloud point x_i) with ``||T* x_i - K^-1(y_i)|| < 5 cm``, where ``T*`` is the
  ground-truth T_cam_from_cloud and ``K^-1(y_i)`` back-projects the pixel with the
  image's depth at the nearest pixel centre (``round(u), round(v)``). A pixel outside
  the image or without a valid depth there (finite and > 0) counts as an outlier.
  A pair without correspondences has IR = 0.
* **Feature Matching Recall (FMR)**: fraction of pairs with IR >= 0.1 (docs/DESIGN.md §7;
  the paper's formula writes ">", the difference only matters at exactly 0.1).
* **Registration Recall (RR)**: fraction of pairs with
  ``RMSE = sqrt(mean_p ||T p - T* p||^2) < 0.1 m`` over the *input* cloud's points;
  a pair with fewer than 4 correspondences, or without a finite estimate, is a failure
  (RMSE = inf).
* **RRE** (deg, geodesic rotation error) and **RTE** (m, ``||t - t*||``) are
  averaged over the registered pairs (RMSE < 0.1 m) only.
* Aggregation: every metric is averaged per scene first, then across scenes.

All thresholds live in :class:`MetricConfig`, once.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Iterable

import numpy as np

from m23d_infer.errors import InputShapeError


@dataclass(frozen=True)
class MetricConfig:
    """Thresholds of the published metrics (change them only to report a variant)."""

    inlier_threshold: float = 0.05  # m, tau_1: a correspondence is an inlier below this 3-D distance
    fmr_threshold: float = 0.1  # tau_2: a pair counts for FMR when IR >= this
    rmse_threshold: float = 0.1  # m, tau_3: a pair is registered when RMSE < this
    min_correspondences: int = 4  # fewer correspondences = registration failure

    def to_dict(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------- geometry helpers
def backproject_pixels(pixels: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame 3-D points of pixels at given z-depths.

    Args:
        pixels: (N, 2) (u, v) pixel coordinates (pixel centres at integers).
        z: (N,) z-depth (m).
        K: (3, 3) intrinsics (skew allowed).

    Returns:
        (N, 3) float64 points ``z * K^-1 [u, v, 1]^T``.
    """
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    z = np.asarray(z, np.float64).reshape(-1)
    y = (pixels[:, 1] - K[1, 2]) / K[1, 1]
    x = (pixels[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x * z, y * z, z], axis=1)


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3) points."""
    T = np.asarray(T, np.float64)
    return np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]


def _check_T(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4):
        raise InputShapeError(f"{name} must be 4x4, got shape {T.shape}")
    return T


# --------------------------------------------------------------------------- per-pair metrics
def inlier_mask(
    pixels: np.ndarray,
    points: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    T_gt: np.ndarray,
    threshold: float = MetricConfig.inlier_threshold,
) -> np.ndarray:
    """(N,) bool: correspondence i is an inlier (see the module docstring).

    Args:
        pixels: (N, 2) (u, v) in the image's pixel coordinates.
        points: (N, 3) cloud-frame points (m).
        depth: (H, W) z-depth (m) of the image, 0 = none.
        K: (3, 3) intrinsics of the image.
        T_gt: (4, 4) ground-truth T_cam_from_cloud.
        threshold: inlier distance (m).
    """
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(pixels) != len(points):
        raise InputShapeError(f"{len(pixels)} pixels but {len(points)} points")
    if len(pixels) == 0:
        return np.zeros(0, bool)
    H, W = depth.shape[:2]
    ui = np.rint(pixels[:, 0]).astype(np.int64)
    vi = np.rint(pixels[:, 1]).astype(np.int64)
    inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H) & np.all(np.isfinite(pixels), axis=1)
    z = np.zeros(len(pixels))
    z[inside] = depth[vi[inside], ui[inside]]
    has_depth = inside & (z > 0) & np.isfinite(z)
    X = backproject_pixels(pixels, z, K)
    dist = np.linalg.norm(transform(_check_T(T_gt, "T_gt"), points) - X, axis=1)
    return has_depth & (dist < threshold)


def inlier_ratio(pixels, points, depth, K, T_gt, threshold: float = MetricConfig.inlier_threshold) -> float:
    """IR of one pair in [0, 1]; 0 when there are no correspondences."""
    m = inlier_mask(pixels, points, depth, K, T_gt, threshold)
    return float(m.mean()) if len(m) else 0.0


def rmse(cloud: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """sqrt(mean ||T_est p - T_gt p||^2) over the cloud's points (m); inf if T_est is not finite."""
    T_est = _check_T(T_est, "T_est")
    if not np.all(np.isfinite(T_est)):
        return float("inf")
    cloud = np.asarray(cloud, np.float64).reshape(-1, 3)
    if len(cloud) == 0:
        raise InputShapeError("RMSE needs at least one cloud point")
    d = transform(T_est, cloud) - transform(_check_T(T_gt, "T_gt"), cloud)
    return float(np.sqrt(np.mean(np.einsum("ij,ij->i", d, d))))


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Geodesic angle (deg) between two rotations: arccos((trace(R_gt^T R_est) - 1) / 2)."""
    c = (np.trace(np.asarray(R_gt).T @ np.asarray(R_est)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def translation_error(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """||t_est - t_gt|| (m)."""
    return float(np.linalg.norm(np.asarray(t_est, np.float64) - np.asarray(t_gt, np.float64)))


@dataclass
class PairMetrics:
    """Metrics of one pair.

    num_correspondences; inlier_ratio in [0, 1]; feature_matched (IR >= tau_2);
    rmse (m, inf on failure); registered (RMSE < tau_3 and enough correspondences);
    rre_deg / rte_m of the estimate (reported for every finite estimate; averaged only
    over registered pairs).
    """

    num_correspondences: int
    inlier_ratio: float
    feature_matched: bool
    rmse: float
    registered: bool
    rre_deg: float
    rte_m: float


def pair_metrics(
    pixels: np.ndarray,
    points: np.ndarray,
    T_est: np.ndarray | None,
    T_gt: np.ndarray,
    cloud: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    cfg: MetricConfig = MetricConfig(),
) -> PairMetrics:
    """All metrics of one pair.

    Args:
        pixels: (N, 2) correspondence pixels (u, v) in the image passed to the registrar.
        points: (N, 3) correspondence points, cloud frame.
        T_est: (4, 4) estimated T_cam_from_cloud, or None when the registrar gave none.
        T_gt: (4, 4) ground truth.
        cloud: (M, 3) the input cloud (RMSE is taken over all its points).
        depth: (H, W) the image's depth (m), for IR.
        K: (3, 3) the image's intrinsics.
        cfg: thresholds.
    """
    n = int(len(np.asarray(pixels).reshape(-1, 2)))
    ir = inlier_ratio(pixels, points, depth, K, T_gt, cfg.inlier_threshold)
    T_gt = _check_T(T_gt, "T_gt")
    finite = T_est is not None and bool(np.all(np.isfinite(np.asarray(T_est, np.float64))))
    if finite:
        T_est = _check_T(T_est, "T_est")
        rre, rte = rotation_error_deg(T_est[:3, :3], T_gt[:3, :3]), translation_error(T_est[:3, 3], T_gt[:3, 3])
    else:
        rre = rte = float("nan")
    r = rmse(cloud, T_est, T_gt) if finite and n >= cfg.min_correspondences else float("inf")
    return PairMetrics(n, ir, ir >= cfg.fmr_threshold, r, r < cfg.rmse_threshold, rre, rte)


# --------------------------------------------------------------------------- aggregation
@dataclass
class SummaryRow:
    """Averages over a set of pairs (one scene) or over scenes (the mean row).

    ir, fmr, rr as fractions in [0, 1]; rre_deg, rte_m over registered pairs (NaN if none).
    """

    pairs: int
    ir: float
    fmr: float
    rr: float
    rre_deg: float
    rte_m: float

    def to_dict(self) -> dict:
        return asdict(self)


def summarize_pairs(metrics: Iterable[PairMetrics]) -> SummaryRow:
    """Averages over the pairs of one scene."""
    m = list(metrics)
    if not m:
        return SummaryRow(0, float("nan"), float("nan"), float("nan"), float("nan"), float("nan"))
    reg = [x for x in m if x.registered]
    return SummaryRow(
        pairs=len(m),
        ir=float(np.mean([x.inlier_ratio for x in m])),
        fmr=float(np.mean([x.feature_matched for x in m])),
        rr=float(np.mean([x.registered for x in m])),
        rre_deg=float(np.mean([x.rre_deg for x in reg])) if reg else float("nan"),
        rte_m=float(np.mean([x.rte_m for x in reg])) if reg else float("nan"),
    )


def aggregate(scene_names: Iterable[str], metrics: Iterable[PairMetrics]) -> tuple[dict[str, SummaryRow], SummaryRow]:
    """Per-scene averages, then the mean across scenes (each scene weighs the same).

    RRE/RTE of the mean row average the scenes that have registered pairs.

    Returns:
        ({scene: SummaryRow} in first-seen order, mean SummaryRow with pairs = total pairs).
    """
    groups: dict[str, list[PairMetrics]] = {}
    for s, m in zip(scene_names, metrics):
        groups.setdefault(s, []).append(m)
    per_scene = {s: summarize_pairs(v) for s, v in groups.items()}
    rows = list(per_scene.values())
    if not rows:
        return per_scene, summarize_pairs([])

    def mean_of(attr: str) -> float:
        vals = [getattr(r, attr) for r in rows if not np.isnan(getattr(r, attr))]
        return float(np.mean(vals)) if vals else float("nan")

    mean = SummaryRow(
        sum(r.pairs for r in rows), mean_of("ir"), mean_of("fmr"), mean_of("rr"), mean_of("rre_deg"), mean_of("rte_m")
    )
    return per_scene, mean
