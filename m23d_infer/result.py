"""The result of one registration."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: The timed stages of ``Registrar.register``; ``Registration.timings`` also has their sums
#: "preprocess" and "postprocess", "graph" and "total".
PREPROCESS_STAGES = ("image", "voxel", "pyramid", "partition")
POSTPROCESS_STAGES = ("coarse", "fine", "pnp", "refine", "depth", "color")


@dataclass
class Registration:
    """A camera pose estimated from an image and a cloud.

    Attributes:
        T_cam_from_cloud: (4, 4) float64, maps cloud points (cloud frame, m) into the camera
            frame: x_cam = R @ p + t. Identity when ``success`` is False and no pose was found.
        R, t: (3, 3) and (3,) views of the same transform.
        pixels: (K, 2) float64 (u, v) correspondences in the *input* image's pixel coordinates.
        points: (K, 3) float64 their 3-D points in the cloud frame (m).
        scores: (K,) fine matching scores in [0, 1].
        inliers: (K,) bool, RANSAC inliers of the pose found (of a discarded pose when ``pose_found``
            is False, e.g. one the mirror check refused).
        success: True only when a pose passed the acceptance rule; see ``reason`` otherwise.
        pose_found: RANSAC produced a pose (it may still have been rejected: ``success`` False);
            when False, ``T_cam_from_cloud`` is the identity placeholder, not an estimate.
        reason: why registration failed ("" on success).
        confidence: in [0, 1), inliers / (inliers + ``registrar.CONFIDENCE_HALF_INLIERS`` (30)); 0 when
            ``success`` is False. A score of support, not a probability of being right. With ``depth_pose``: the
            depth fitness (in [0, 1]); with ``color_pose``: the colour pose's inliers on the same scale.
        inlier_coverage: in [0, 1], the fraction of the cells of a ``coverage_grid`` x ``coverage_grid``
            grid over the image that hold at least one inlier (MatchingConfig).
        timings: seconds per stage (``PREPROCESS_STAGES``, ``graph``, ``POSTPROCESS_STAGES``), their
            sums ``preprocess`` and ``postprocess``, and ``total``.
        prior_used: the registration was given a pose prior (``T_init``); the fields below are None without one.
        prior_points: the cloud's points inside the prior's widened view frustum (before voxelisation).
        moved_from_prior_deg, moved_from_prior_m: how far the pose found is from the prior: the angle of
            ``R R_init^T`` (degrees) and the distance between the two camera centres (m); None when no pose
            was found. Both are independent of the cloud's frame.
        pose_source: "image" (the image model's pose), or with ``register(..., depth_pose=True)`` "depth" (the
            depth-to-cloud RANSAC's start won the ICP) or "image+depth" (the image pose's did), or with
            ``color_pose=True`` "color" (a rendered view's) or "image+color" (the image pose, re-rendered, won), or
            with both "depth+color" (the RGB-D pose, checked against the colour pose).
        depth_fitness, depth_rmse_m: with ``depth_pose``, the fraction of the depth points within
            ``depth_icp_distance_m`` of the cloud under the pose and their RMS distance (m); None otherwise.
        depth_stability: with ``depth_pose``, how well the matched surface pins the pose, in [0, 1] (0: it can
            slide along it, as along one wall); None otherwise.
        depth_color_shift_m: with ``depth_pose`` and ``cloud_colors``, how far the coloured ICP moved the RGB-D
            pose (RMS distance, m, of the depth points placed by the geometric and by the final pose); None otherwise.
        color_inliers, color_matches: with ``color_pose``, the PnP inliers of the colour pose and the
            image-to-rendering matches behind them (at ``MatchingConfig.color_width_px``); None otherwise.
        color_direct_shift_m: with ``color_pose``, how far the direct refinement against the photo moved the colour
            pose (RMS distance, m, of the points in view placed by PnP's and by the final pose); None otherwise.
        pose_agreement_m: with ``depth_pose`` and ``color_pose``, the RMSE (m) between the two poses over the
            coloured points; None otherwise.
        cloud_reused: the cloud was prepared by an earlier call of the same Registrar (``Registrar(cloud_cache=...)``):
            its voxelisation, pyramid and partition were reused, and the graph's cloud part from its second reuse on.
        search_tried, search_best: with ``register(..., search=True)``, how many guesses of the cloud's frame
            were registered and the index of the one kept (``m23d_infer.hypotheses``; with ``color_pose``: the
            guesses the colour search started from and the one whose view won); None without search.
    """

    T_cam_from_cloud: np.ndarray
    pixels: np.ndarray
    points: np.ndarray
    scores: np.ndarray
    inliers: np.ndarray
    success: bool
    reason: str = ""
    pose_found: bool = False
    confidence: float = 0.0
    inlier_coverage: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    prior_used: bool = False
    prior_points: int | None = None
    moved_from_prior_deg: float | None = None
    moved_from_prior_m: float | None = None
    search_tried: int | None = None
    search_best: int | None = None
    pose_source: str = "image"
    depth_fitness: float | None = None
    depth_rmse_m: float | None = None
    depth_stability: float | None = None
    depth_color_shift_m: float | None = None
    color_inliers: int | None = None
    color_matches: int | None = None
    color_direct_shift_m: float | None = None
    pose_agreement_m: float | None = None
    cloud_reused: bool = False

    @property
    def R(self) -> np.ndarray:
        return self.T_cam_from_cloud[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.T_cam_from_cloud[:3, 3]

    @property
    def num_correspondences(self) -> int:
        return int(len(self.pixels))

    @property
    def num_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))

    def to_dict(self) -> dict[str, Any]:
        """The JSON summary printed by ``m23d register``."""
        return {
            "success": bool(self.success),
            "reason": self.reason,
            "pose_found": bool(self.pose_found),
            "T_cam_from_cloud": np.asarray(self.T_cam_from_cloud, dtype=float).tolist(),
            "num_correspondences": self.num_correspondences,
            "num_inliers": self.num_inliers,
            "confidence": float(self.confidence),
            "inlier_coverage": float(self.inlier_coverage),
            "timings": {k: float(v) for k, v in self.timings.items()},
            "prior_used": bool(self.prior_used),
            "prior_points": None if self.prior_points is None else int(self.prior_points),
            "moved_from_prior_deg": _float_or_none(self.moved_from_prior_deg),
            "moved_from_prior_m": _float_or_none(self.moved_from_prior_m),
            "search_tried": self.search_tried,
            "search_best": self.search_best,
            "pose_source": self.pose_source,
            "depth_fitness": _float_or_none(self.depth_fitness),
            "depth_rmse_m": _float_or_none(self.depth_rmse_m),
            "depth_stability": _float_or_none(self.depth_stability),
            "depth_color_shift_m": _float_or_none(self.depth_color_shift_m),
            "color_inliers": self.color_inliers,
            "color_matches": self.color_matches,
            "color_direct_shift_m": _float_or_none(self.color_direct_shift_m),
            "pose_agreement_m": _float_or_none(self.pose_agreement_m),
            "cloud_reused": bool(self.cloud_reused),
        }


def _float_or_none(x) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)
