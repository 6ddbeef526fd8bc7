"""Registrar: image + cloud + K -> camera pose, through preprocess -> ONNX graph -> postprocess."""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from m23d_infer.cloud_cache import CLOUD_CACHE_SIZE, CloudCache, PreparedCloud, cloud_key
from m23d_infer.errors import ConfigError, InputShapeError, ModelFormatError
from m23d_infer.feature_graph import FeatureGraph
from m23d_infer.graph import DEFAULT_MODEL_PATH, MatcherGraph
from m23d_infer.hypotheses import IMAGE_UP, parse_up, pose_hypotheses, search_distance
from m23d_infer.memory import keep_freed_memory
from m23d_infer.postprocess.color_icp import refine_with_colors
from m23d_infer.postprocess.color_pose import ColorPose, color_pose
from m23d_infer.postprocess.depth_pose import depth_pixels, depth_points, depth_pose
from m23d_infer.postprocess.matching import coarse_match, fine_match
from m23d_infer.postprocess.pnp import PnPResult, reprojection_errors, required_correspondences, solve_pnp
from m23d_infer.postprocess.refine import refine_pose
from m23d_infer.preprocess.image import prepare_image, resize_depth, rgb_image
from m23d_infer.preprocess.patches import image_node_valid, image_patches, partition_points
from m23d_infer.preprocess.pyramid import build_point_pyramid, voxel_downsample
from m23d_infer.preprocess.validate import (
    check_cloud_extent,
    check_point_spacing,
    validate_cloud,
    validate_colors,
    validate_distortion,
)
from m23d_infer.prior import check_prior, from_frame, frustum_mask, pose_difference, to_frame
from m23d_infer.result import POSTPROCESS_STAGES, PREPROCESS_STAGES, Registration

#: Default cap on stage-0 points after voxelisation (bounded memory and time).
#: Everything after voxelisation (pyramid, graph, matching) is bounded by it; the input
#: cloud itself costs about 100 bytes a point while it is validated and voxelised
#: (2 million points: about 0.3 GB transient), see ``bench/bench_memory.py``.
DEFAULT_MAX_POINTS = 30000
#: Smallest accepted ``max_points``.
MIN_MAX_POINTS = 16
#: Clouds with coordinates farther than this (m) from the origin are re-centred (in float64) before the
#: float32 network inputs, and the pose is moved back: geo-referenced clouds keep millimetre precision.
RECENTRE_ABOVE = 1000.0
#: ``Registration.confidence`` = inliers / (inliers + this): 0.5 at 30 inliers, 0.77 at 100. A fixed scale,
#: apart from the acceptance rule, whose ``min_inliers`` a calibration may set to anything down to 0.
CONFIDENCE_HALF_INLIERS = 30
#: Fewest coloured points ``register(color_pose=True)`` accepts.
MIN_COLORED_POINTS = 100
#: With ``depth_pose`` and ``color_pose``, the two poses are compared over about this many of the coloured points.
AGREEMENT_POINTS = 5000


def inlier_coverage(pixels: np.ndarray, inliers: np.ndarray, image_hw: tuple[int, int], grid: int) -> float:
    """Fraction of the cells of a ``grid`` x ``grid`` partition of an (H, W) image holding an inlier pixel.

    Args:
        pixels: (K, 2) (u, v) pixel coordinates in the image of size ``image_hw``.
        inliers: (K,) bool.
        image_hw: (H, W) of the image the pixels are in.
        grid: cells per side (``MatchingConfig.coverage_grid``).
    """
    grid = max(int(grid), 1)
    px = np.asarray(pixels, np.float64).reshape(-1, 2)[np.asarray(inliers, bool).reshape(-1)]
    px = px[np.isfinite(px).all(axis=1)]
    if len(px) == 0:
        return 0.0
    h, w = float(image_hw[0]), float(image_hw[1])
    col = np.clip(np.floor((px[:, 0] + 0.5) / w * grid), 0, grid - 1).astype(np.int64)
    row = np.clip(np.floor((px[:, 1] + 0.5) / h * grid), 0, grid - 1).astype(np.int64)
    return float(len(np.unique(row * grid + col))) / (grid * grid)


class _Timer:
    def __init__(self) -> None:
        self.timings: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - start


def _frame_of(points: np.ndarray, prior: np.ndarray | None, centre: np.ndarray | None) -> np.ndarray:
    """Cloud-frame points moved into the frame the stage-0 points are in: the prior camera's (with a prior), less the
    re-centring offset (when the cloud was re-centred)."""
    out = points if prior is None else to_frame(prior, points)
    return out if centre is None else out - centre


class Registrar:
    """Registers camera images to point clouds with an exported m23d matcher.

    Args:
        model: path of an m23d ONNX file; None uses the bundled default model.
        providers: ONNX Runtime execution providers; None picks TensorRT/CUDA when present, else CPU.
        num_threads: intra-op threads of the graph (None: ONNX Runtime's default, all cores).
        seed: non-negative integer seeding everything random in a registration: the RANSAC of the
            PnP (OpenCV USAC ``randomGeneratorState``, per call, no global state) and the
            ``max_points`` subsample. The same inputs and seed give the same pose, bit for bit,
            from any Registrar over the same model file (same providers and ``num_threads``),
            from any thread (tests/test_threads.py).
        max_points: cap on the cloud after voxelisation at the model's voxel size (default
            ``DEFAULT_MAX_POINTS`` = 30000; at least 16); beyond it a seeded random subsample is
            kept. Everything after voxelisation (neighbour pyramid, graph, matching, PnP) is
            bounded by it, so memory and time per call stay bounded for any input size; the
            input cloud itself is only validated and voxelised (about 100 bytes a point, transient).
        cloud_cache: how many clouds to keep prepared (default ``CLOUD_CACHE_SIZE`` = 4; 0: none). A cloud
            registered again without a prior (same points, by content) skips voxelisation, the neighbour pyramid
            and the partition, and from its second reuse on the graph runs only its image part and head
            (:mod:`m23d_infer.cloud_cache`, :mod:`m23d_infer.graph_parts`): the same pose, to the bit
            (``Registration.cloud_reused`` says when it happened). ``search`` registers one cloud per guess, so
            reusing a cloud across searches needs ``cloud_cache`` of at least their number.

    One Registrar may be shared by several threads: ``register`` keeps no per-call state on the
    object and ONNX Runtime sessions may run concurrently. The first one in a process raises glibc's
    malloc thresholds so that a call's large temporaries reuse freed memory (:mod:`m23d_infer.memory`,
    process-wide; ``m23d_infer.memory.TUNE_MALLOC = False`` before it opts out).
    """

    def __init__(
        self,
        model: str | os.PathLike | None = None,
        providers: Sequence[str] | None = None,
        num_threads: int | None = None,
        seed: int = 0,
        max_points: int = DEFAULT_MAX_POINTS,
        cloud_cache: int = CLOUD_CACHE_SIZE,
    ) -> None:
        if model is None:
            if not DEFAULT_MODEL_PATH.is_file():
                raise ModelFormatError(
                    f"no bundled model at {DEFAULT_MODEL_PATH}; pass model=PATH (CLI: --model PATH) "
                    "to an ONNX file from `m23d export`"
                )
            model = DEFAULT_MODEL_PATH
        if not _is_int(max_points) or max_points < MIN_MAX_POINTS:
            raise InputShapeError(f"max_points must be an integer >= {MIN_MAX_POINTS}, got {max_points!r}")
        if not _is_int(seed) or seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
        if not _is_int(cloud_cache) or cloud_cache < 0:
            raise ConfigError(f"cloud_cache must be an integer >= 0 (clouds kept), got {cloud_cache!r}")
        if num_threads is not None and not _is_int(num_threads):
            raise ConfigError(f"num_threads must be an integer >= 1 or None, got {num_threads!r}")
        keep_freed_memory()  # process-wide, once: m23d_infer.memory
        self.model_path = Path(model)
        self.graph = MatcherGraph(self.model_path, providers=providers, num_threads=num_threads)
        self.num_threads = num_threads
        self._features: FeatureGraph | None = None  # the colour pose's XFeat graph, loaded on first use
        self.info = self.graph.info
        self.config = self.info.config
        self.seed = int(seed)
        self.max_points = int(max_points)
        self.clouds = CloudCache(int(cloud_cache))
        h, w = self.config.image_size()
        self.image_patches = image_patches(h, w, self.config.patches)

    def register(
        self,
        image: np.ndarray,
        cloud: np.ndarray,
        K: np.ndarray,
        depth: np.ndarray | None = None,
        dist: np.ndarray | None = None,
        T_init: np.ndarray | None = None,
        search: bool = False,
        up=None,
        camera_up=None,
        time_budget_s: float | None = None,
        depth_pose: bool = False,
        cloud_colors: np.ndarray | None = None,
        color_pose: bool = False,
    ) -> Registration:
        """Estimate the pose of the camera that took ``image`` relative to ``cloud``.

        Args:
            image: (H, W, 3) uint8 RGB; grey (H, W), RGBA and 16-bit are accepted too. Resized to
                the model's size (K scaled to match); the aspect ratio must match the model's, and
                the image may be at most ``MAX_UPSCALE`` (4) times smaller than the model's input
                per axis (e.g. >= 40x40 px for a 160x160 model; smaller is refused, not blown up).
            cloud: (N, 3) float points in the cloud frame, metres (extra columns are ignored). Up to
                10 % NaN/Inf rows are dropped with a warning; a cloud spanning more than 100 m or far
                sparser than the model's voxel size (millimetres?) is refused.
            K: (3, 3) intrinsics of ``image`` in pixels.
            depth: optional (H, W) depth of the image in metres (0 = no depth). Alone it only marks which
                image patches can match; with ``depth_pose`` it also gives the pose.
            dist: optional OpenCV distortion coefficients of ``image`` (4, 5, 8, 12 or 14; used by PnP).
            T_init: optional pose prior, a (4, 4) camera-from-cloud guess (as ``T_cam_from_cloud``). The
                cloud is moved into the prior camera's frame and cropped to its view frustum, widened by
                ``MatchingConfig.prior_margin_deg`` beyond each image edge, up to ``prior_max_range`` m
                (so the cloud may be a room- or building-scale map in any frame; the 100 m extent limit
                applies to the crop); the pose found is composed back, so ``T_cam_from_cloud`` is in the
                cloud's own frame, and ``moved_from_prior_deg`` / ``_m`` say how far it is from the prior.
                A frustum holding fewer than ``prior_min_points`` points (after voxelisation) gives
                ``success=False`` with the reason. None (default): no prior, no crop.
            search: the cloud's frame is unknown (a scan or map in its own frame, no prior): register it
                seen from each guess of :func:`m23d_infer.hypotheses.pose_hypotheses` (headings about
                ``up``, or about each axis without one) and keep the accepted pose with the most inliers
                (else the found pose with the most). ``search_tried`` / ``search_best`` report it, and
                ``timings`` are the sums over the guesses tried. Not combined with ``T_init``. With
                ``color_pose`` the guesses are the colour search's base cameras instead (one pass, below).
            up: with ``search``, the cloud frame's up axis ("z", "-y", ... or a 3-vector); None: unknown.
            camera_up: with ``search``, the up direction in the camera frame (an IMU's gravity, negated);
                None: a level camera, the image's up (0, -1, 0).
            time_budget_s: with ``search``, stop trying guesses once this many seconds have passed
                (the guess running then is finished); None: try them all. Not with ``color_pose``.
            depth_pose: an RGB-D registration (needs ``depth``): the depth, back-projected into the camera frame,
                is registered to the cloud (:mod:`m23d_infer.postprocess.depth_pose`: FPFH + RANSAC + ICP, with
                the image model's pose as a second ICP start); ``success`` is then the ICP's fitness and the matched
                surface's stability against ``MatchingConfig.depth_min_fitness`` and ``depth_min_stability``,
                ``confidence`` the fitness, ``inliers`` the image matches
                within ``pnp_reprojection_px`` of the pose, ``pose_source`` which start won. It needs no frame
                search (not combined with ``search``) and takes a prior as usual.
            cloud_colors: (N, 3) RGB or (N, 4) RGBA colours of the cloud's rows, uint8 (or floats in [0, 1]);
                alpha 0 marks a point without a colour. Used by ``color_pose``, and with ``depth_pose`` the RGB-D
                pose ends with a coloured ICP on the image's colours (:mod:`m23d_infer.postprocess.color_icp`;
                ``depth_color_shift_m`` says how far it moved the pose; the verdict stays the geometric ICP's).
            color_pose: a photo against a coloured cloud (needs ``cloud_colors``): the cloud is rendered from
                start views and the image matched to each rendering with XFeat keypoints
                (:mod:`m23d_infer.postprocess.color_pose`; the image model's pose is one more start). The
                start views turn the camera about its own axes, up to ``MatchingConfig.color_search_limit_deg``,
                from the cloud's frame or the prior's camera; ``success`` is then the colour pose's PnP inliers
                against ``color_min_inliers``, ``pose_source`` "color" or "image+color", ``color_inliers`` and
                ``color_matches`` its support, and ``pixels``/``points``/``inliers`` its image-to-cloud matches (not
                the image model's); the pose is PnP's refined against the photo's intensities
                (:mod:`m23d_infer.postprocess.photometric`; ``color_direct_shift_m`` says how far). With
                ``search`` (a coloured scan in its own frame) the start views are the frame search's guesses
                (cameras around the cloud, looking at its centre), each turned up to
                ``color_frame_search_limit_deg``, all in one search (``search_tried``: the guesses,
                ``search_best``: the one whose view won); the image model's pose is then no start. Not combined
                with a non-zero ``dist``. With ``depth_pose``
                too, both run independently and the RGB-D pose is returned, accepted only when both are and the
                colour pose lies within ``rgbd_color_agreement_m`` RMSE of it (``pose_source`` "depth+color",
                ``pose_agreement_m``).

        Returns:
            Registration with ``T_cam_from_cloud`` (x_cam = R p + t) and ``success``/``reason``.
            Inputs that are valid but cannot be registered (no overlap, too few matches, points
            behind the camera, ...) give ``success=False`` with a reason, never an exception.

        Raises:
            InputShapeError (IntrinsicsError, ImageAspectError, PriorPoseError): invalid image, cloud, K,
                depth, distortion or prior (not a finite rigid 4x4), with a message saying what to fix.
            ModelFormatError: the graph failed to run on valid inputs (not an m23d model after all).
        """
        if depth_pose and depth is None:
            raise ConfigError("depth_pose registers the image's depth to the cloud: pass depth (H, W, metres)")
        if color_pose:
            if cloud_colors is None:
                raise ConfigError("color_pose renders the cloud in its colours: pass cloud_colors (N, 3)")
            if dist is not None and np.any(np.asarray(dist, np.float64) != 0):
                raise ConfigError(
                    "color_pose does not model lens distortion: undistort the image (cv2.undistort) and pass dist=None"
                )
        if search:
            if depth_pose:
                raise ConfigError("depth_pose finds the cloud's frame by itself (a global registration): drop search")
            if T_init is not None:
                raise ConfigError("search and T_init do not go together: a prior already says where the camera is")
            if not color_pose:
                return self._register_search(image, cloud, K, depth, dist, up, camera_up, time_budget_s)
            if time_budget_s is not None:
                raise ConfigError("time_budget_s bounds the image model's frame search; color_pose's is one pass")
        elif up is not None or camera_up is not None or time_budget_s is not None:
            raise ConfigError("up, camera_up and time_budget_s only apply with search=True")
        cfg = self.config
        use_colors = color_pose or (depth_pose and cloud_colors is not None)
        colored = self._colored_cloud(cloud, cloud_colors) if use_colors else None
        color_bases = None  # color_pose with search: the frame search's guesses as the colour search's bases
        if search:
            color_bases = self._frame_guesses(colored[0], up, camera_up)
        prior = None if T_init is None else check_prior(T_init)
        prior_fields: dict = {}  # the Registration's prior_* fields (none without a prior)
        timer = _Timer()
        total_start = time.perf_counter()
        with timer("image"):
            prepared = prepare_image(image, K, cfg.image_size())
            depth_model = self._resize_depth(depth, prepared.original_hw)
            dist = validate_distortion(dist)
            photo = rgb_image(image) if use_colors else None  # (H, W, 3) uint8 RGB: colour pose, coloured ICP
        key, known = None, None  # the cloud's cache key and its prepared entry, when it was seen before
        with timer("voxel"):
            if prior is None:
                pts = validate_cloud(cloud, dtype=np.float64)
                if self.clouds.size:
                    key = cloud_key(pts, repr((self.max_points, self.seed, cfg.points, cfg.patches)))
                    known = self.clouds.get(key)
                points0, centre = (known.points0, known.centre) if known else self._prepare_cloud(pts)
                del pts
            else:
                points0, centre, n_frustum, reason = self._prepare_prior_cloud(cloud, prior, prepared.K)
                prior_fields = {"prior_used": True, "prior_points": n_frustum}
                if reason:
                    return self._failure(reason, timer, total_start, **prior_fields)
        with timer("pyramid"):
            pyramid = known.pyramid if known else build_point_pyramid(points0, cfg.points, self.info.neighbor_limits)
        with timer("partition"):
            point_patches = (
                known.patches if known else partition_points(pyramid.points[0], pyramid.points[-1], cfg.patches)
            )
            img_valid = image_node_valid(depth_model, self.image_patches, cfg.patches)
        if key is not None and known is None:
            self.clouds.put(key, PreparedCloud(points0, centre, pyramid, point_patches))
        reason = self._no_patches(point_patches.node_valid, img_valid, len(points0))
        if reason:
            return self._failure(reason, timer, total_start, cloud_reused=known is not None, **prior_fields)
        with timer("graph"):
            out = self._run_graph(prepared.tensor, pyramid, known)
        with timer("coarse"):
            coarse = coarse_match(
                out["img_coarse"], out["pcd_coarse"], img_valid, point_patches.node_valid, cfg.matching
            )
        with timer("fine"):
            fine = fine_match(
                out["img_fine"][0], out["pcd_fine"], coarse, self.image_patches, point_patches, cfg.matching
            )
        matched_points = pyramid.points[0][fine.point_indices]
        with timer("pnp"):
            pnp = solve_pnp(fine.pixels, matched_points, prepared.K, dist, cfg.matching, self.seed)
        with timer("refine"):
            pnp = self._refine(pnp, out, pyramid.points[0], fine.pixels, matched_points, prepared.K, dist)
        depth_fields: dict = {}
        if depth_pose:
            with timer("depth"):
                frame = _frame_of(colored[0], prior, centre) if colored is not None else None
                pnp, depth_fields = self._depth_pose(
                    pnp,
                    depth,
                    K,
                    dist,
                    points0,
                    fine.pixels,
                    matched_points,
                    prepared.K,
                    None if colored is None else (photo, frame, colored[1]),
                )

        sx, sy = prepared.scale
        pixels = np.empty_like(fine.pixels, dtype=np.float64)
        pixels[:, 0] = (fine.pixels[:, 0] + 0.5) / sx - 0.5
        pixels[:, 1] = (fine.pixels[:, 1] + 0.5) / sy - 0.5
        inliers = np.asarray(pnp.inliers, dtype=bool)
        need = required_correspondences(cfg.matching)
        pnp_reason = pnp.reason
        if len(fine) < need:
            pnp_reason = (
                f"only {len(fine)} pixel-point matches passed fine matching (at least {need} are needed): the image "
                "and the cloud do not seem to show the same scene"
            )
        coverage = inlier_coverage(fine.pixels, inliers, cfg.image_size(), cfg.matching.coverage_grid)
        if depth_pose:
            success, reason = self._accept_depth(pnp.success, pnp.reason, depth_fields)
        else:
            success, reason = self._accept(pnp.success, pnp_reason, inliers, coverage)
        T = pnp.T_cam_from_cloud if pnp.success else np.eye(4)
        if not np.isfinite(T).all():  # solve_pnp guards this; never report a non-finite pose
            T, success, reason = np.eye(4), False, "the pose is not finite"
        points_out = matched_points
        if centre is not None:  # x_cam = R (p - c) + t = R p + (t - R c)
            if pnp.success:
                T = T.copy()
                T[:3, 3] = T[:3, 3] - T[:3, :3] @ centre
            points_out = matched_points.astype(np.float64) + centre
        if prior is not None:  # the pose and points were in the prior camera's frame: x_cam = T (P p)
            if pnp.success:
                T = T @ prior
                deg, metres = pose_difference(T, prior)
                prior_fields.update(moved_from_prior_deg=deg, moved_from_prior_m=metres)
            points_out = from_frame(prior, points_out)
        color_fields: dict = {}
        scores = np.asarray(fine.scores, dtype=np.float32)
        if color_pose:
            with timer("color"):
                # with depth_pose too, the colour pose gets no start from the depth pose: the two stay independent;
                # in an unknown frame (search) the image model's pose is no start either (it saw the cloud unmoved)
                T_image = T if pnp.success and not depth_pose and color_bases is None else None
                base = prior if color_bases is None else color_bases
                cp, color_ok, color_reason, color_fields = self._color_pose(photo, K, colored, base, T_image)
                if color_bases is not None:
                    color_fields.update(search_tried=len(color_bases), search_best=cp.base if cp.base >= 0 else None)
            if cp.found:  # the correspondences reported are the colour pose's
                pixels, points_out, scores, inliers = cp.pixels, cp.points, cp.scores, cp.inliers
                coverage = inlier_coverage(pixels, inliers, prepared.original_hw, cfg.matching.coverage_grid)
            if depth_pose:  # the RGB-D pose, accepted only where the colour pose agrees with it
                T, success, reason, agreement = self._agree(T, pnp.success, success, reason, cp, color_ok, colored[0])
                color_fields.update(pose_source="depth+color", pose_agreement_m=agreement)
                depth_fields.pop("pose_source", None)
            else:
                T, success, reason = cp.T_cam_from_cloud, color_ok, color_reason
                pnp = replace(pnp, success=cp.found)
        t = self._timings(timer, total_start)
        return Registration(
            T_cam_from_cloud=T,
            pixels=pixels,
            points=np.asarray(points_out, dtype=np.float64),
            scores=scores,
            inliers=inliers,
            success=success,
            reason="" if success else (reason or "pose rejected"),
            pose_found=bool(pnp.success and np.isfinite(T).all()),
            confidence=self._confidence_of(depth_fields, color_fields, inliers) if success else 0.0,
            inlier_coverage=coverage,
            timings=t,
            cloud_reused=known is not None,
            **prior_fields,
            **depth_fields,
            **color_fields,
        )

    # ---- helpers ----
    def _run_graph(self, image_tensor: np.ndarray, pyramid, known: PreparedCloud | None) -> dict[str, np.ndarray]:
        """The graph's outputs; for a cloud seen before (``known``), its cloud part is run once and kept, and
        each call runs the image part and the head on it (the same outputs to the bit: graph_parts)."""
        if known is not None:
            if known.features is None:
                known.features = self.graph.run_cloud(pyramid.graph_inputs())
            if known.features is not None:
                return self.graph.run_with_cloud(image_tensor, known.features)
        return self.graph.run({"image": image_tensor, **pyramid.graph_inputs()})

    def _colored_cloud(self, cloud, colors) -> tuple[np.ndarray, np.ndarray]:
        """The coloured cloud (colour pose, coloured ICP): (M, 3) float64 points with their (M, 3) uint8 colours, the
        rows with finite coordinates (as ``validate_cloud`` keeps them) and a colour (alpha > 0)."""
        pts = np.asarray(cloud)
        cols, known = validate_colors(colors, len(pts) if pts.ndim == 2 else -1)
        validate_cloud(cloud, dtype=np.float64)  # the cloud's own checks and messages first
        keep = known & np.isfinite(pts[:, :3].astype(np.float64)).all(axis=1)
        if keep.sum() < MIN_COLORED_POINTS:
            raise InputShapeError(
                f"only {int(keep.sum())} points have a colour (at least {MIN_COLORED_POINTS} are needed to use the "
                "colours): colour more of the cloud, or drop cloud_colors"
            )
        return np.ascontiguousarray(pts[keep, :3], dtype=np.float64), cols[keep]

    def _color_pose(self, photo, K, colored, base, T_image) -> tuple[ColorPose, bool, str, dict]:
        """``register(color_pose=True)`` in the cloud's own frame (``photo``: the image as (H, W, 3) uint8 RGB;
        ``base``: the prior, None, or the frame search's guesses) -> (colour pose, accepted, reason, fields)."""
        m = self.config.matching
        if self._features is None:
            self._features = FeatureGraph(num_threads=self.num_threads)
        points, colors = colored
        starts = {} if T_image is None else {"image": T_image}
        cp = color_pose(photo, np.asarray(K, np.float64), points, colors, m, self._features, base, starts, self.seed)
        fields = {
            "pose_source": "image+color" if cp.start == "image" else "color",
            "color_inliers": int(cp.num_inliers),
            "color_matches": int(cp.num_matches),
            "color_direct_shift_m": float(cp.direct_shift_m) if cp.found else None,
        }
        if not cp.found:
            return cp, False, cp.reason, fields
        if cp.num_inliers < m.color_min_inliers:
            reason = (
                f"only {cp.num_inliers} of {cp.num_matches} image-to-rendering matches fit the colour pose "
                f"(color_min_inliers {m.color_min_inliers}): too few to trust; the pose is returned but may be off, "
                "or the image and the coloured cloud do not show the same view"
            )
            return cp, False, reason, fields
        return cp, True, "", fields

    def _agree(self, T_depth, depth_found, depth_ok, depth_reason, cp, color_ok, points):
        """``depth_pose`` and ``color_pose`` together: the RGB-D pose, accepted when both poses are and the colour
        pose lies within ``MatchingConfig.rgbd_color_agreement_m`` RMSE of it over the coloured points ->
        (pose, accepted, reason, agreement in m or None)."""
        from m23d_infer.metrics import rmse

        limit = self.config.matching.rgbd_color_agreement_m
        if not (depth_found and cp.found):
            return T_depth, False, depth_reason or cp.reason, None
        step = max(1, len(points) // AGREEMENT_POINTS)
        agreement = float(rmse(points[::step], cp.T_cam_from_cloud, T_depth))
        if not depth_ok:
            return T_depth, False, depth_reason, agreement
        if not color_ok:
            return T_depth, False, "the colour pose, needed to confirm the RGB-D pose, was rejected", agreement
        if agreement >= limit:
            reason = (
                f"the colour and RGB-D poses disagree by {agreement:.3f} m RMSE (rgbd_color_agreement_m {limit:g}): "
                "one of them is wrong, or both are near misses"
            )
            return T_depth, False, reason, agreement
        return T_depth, True, "", agreement

    def _confidence_of(self, depth_fields: dict, color_fields: dict, inliers: np.ndarray) -> float:
        """Registration.confidence: the depth fitness (depth_pose), the colour pose's inliers on the image
        model's scale (color_pose), or the image model's inliers."""
        if depth_fields:
            return depth_fields["depth_fitness"]
        if color_fields:
            n = float(color_fields["color_inliers"])
            return n / (n + CONFIDENCE_HALF_INLIERS)
        return self._confidence(inliers)

    def _frame_guesses(self, pts: np.ndarray, up, camera_up) -> list[np.ndarray]:
        """The frame search's camera-from-cloud guesses for (N, 3) ``pts`` (:func:`pose_hypotheses` with the
        model's ``search_headings`` at :func:`search_distance`; ``camera_up`` None: a level camera)."""
        m = self.config.matching
        cam_up = IMAGE_UP if camera_up is None else parse_up(camera_up)
        distance = search_distance(pts, m.search_distance_m, m.search_distance_spread)
        return pose_hypotheses(pts, up, m.search_headings, distance, cam_up)

    def _register_search(self, image, cloud, K, depth, dist, up, camera_up, time_budget_s) -> Registration:
        """``register(search=True)``: every guess of the cloud's frame, the best supported pose."""
        if time_budget_s is not None and not (_is_number(time_budget_s) and time_budget_s > 0):
            raise ConfigError(f"time_budget_s must be a positive number of seconds or None, got {time_budget_s!r}")
        pts = validate_cloud(cloud, dtype=np.float64)
        guesses = self._frame_guesses(pts, up, camera_up)
        start = time.perf_counter()
        best, best_key, best_index, tried, timings = None, None, -1, 0, {}
        for i, T_h in enumerate(guesses):
            if time_budget_s is not None and tried and time.perf_counter() - start > time_budget_s:
                break
            reg = self.register(image, to_frame(T_h, pts), K, depth=depth, dist=dist)
            tried += 1
            for k, v in reg.timings.items():
                timings[k] = timings.get(k, 0.0) + v
            key = (reg.success, reg.pose_found, reg.num_inliers)
            if best_key is None or key > best_key:
                best, best_key, best_index = (reg, T_h), key, i
        reg, T_h = best
        T = reg.T_cam_from_cloud @ T_h if reg.pose_found else np.eye(4)
        return replace(
            reg,
            T_cam_from_cloud=T,
            points=from_frame(T_h, reg.points),
            timings=timings,
            search_tried=tried,
            search_best=best_index,
        )

    def _prepare_cloud(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Check, (re-centre,) voxelise and cap validated (N, 3) float64 points -> (stage-0 points f32, centre or
        None)."""
        cfg = self.config
        check_cloud_extent(pts)
        points0, centre = self._voxelise(pts)
        need = cfg.patches.min_points_per_node + 1
        if len(points0) < need:
            raise InputShapeError(
                f"after voxelisation at {cfg.points.voxel_size:g} m the point cloud has {len(points0)} points; a point "
                f"patch needs at least {need}: pass a larger or denser cloud in metres (if it is in kilometres, "
                "multiply by 1000)"
            )
        check_point_spacing(points0, cfg.points.voxel_size, max(cfg.points.radii()))
        return points0, centre

    def _prepare_prior_cloud(
        self, cloud, prior: np.ndarray, K_model: np.ndarray
    ) -> tuple[np.ndarray | None, np.ndarray | None, int, str]:
        """The cloud moved into the prior camera's frame, cropped to its widened view frustum (``K_model``: the
        model-size intrinsics), (re-centred,) voxelised and capped -> (stage-0 points f32, centre or None, points
        in the frustum, "" or the reason why too few are left)."""
        cfg, m = self.config, self.config.matching
        pts = validate_cloud(cloud, dtype=np.float64)
        cam = to_frame(prior, pts)
        inside = frustum_mask(cam, K_model, cfg.image_size(), m.prior_margin_deg, m.prior_max_range)
        n_in = int(inside.sum())
        need = min(max(m.prior_min_points, cfg.patches.min_points_per_node + 1), self.max_points)
        n0, points0, centre = 0, None, None
        if n_in >= need:
            cam = cam[inside]
            check_cloud_extent(cam)
            points0, centre = self._voxelise(cam)
            n0 = len(points0)
        if n0 >= need:
            check_point_spacing(points0, cfg.points.voxel_size, max(cfg.points.radii()))
            return points0, centre, n_in, ""
        frustum = (
            f"the pose prior's view frustum (widened by prior_margin_deg={m.prior_margin_deg:g} deg, up to "
            f"prior_max_range={m.prior_max_range:g} m) holds {n_in} of the cloud's {len(pts)} points"
        )
        if n_in >= need:
            frustum += f", {n0} after voxelisation at {cfg.points.voxel_size:g} m"
        hint = "check the prior (camera-from-cloud, x_cam = R p + t, metres) or widen the margin or range"
        inverse = np.linalg.inv(prior)
        n_inv = int(
            frustum_mask(to_frame(inverse, pts), K_model, cfg.image_size(), m.prior_margin_deg, m.prior_max_range).sum()
        )
        if n_inv >= max(need, 2 * n_in):
            hint = (
                f"its inverse would hold {n_inv}: is the prior the camera's pose in the cloud (cloud-from-camera, "
                "e.g. a 7-Scenes pose.txt)? pass its inverse"
            )
        return None, None, n_in, f"{frustum}; at least {need} are needed: {hint}"

    def _voxelise(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(Re-centre,) voxelise and cap float64 points -> (stage-0 points f32, centre or None)."""
        cfg = self.config
        centre = None
        if float(np.abs(pts).max()) > RECENTRE_ABOVE:
            centre = np.round(np.median(pts, axis=0))  # the median: a few stray far points cannot pull it off the scene
            pts = pts - centre
        points0 = voxel_downsample(pts, cfg.points.voxel_size)
        del pts
        if len(points0) > self.max_points:
            keep = np.random.default_rng(self.seed).choice(len(points0), self.max_points, replace=False)
            points0 = points0[np.sort(keep)]
        return points0, centre

    def _no_patches(self, point_valid: np.ndarray, img_valid: np.ndarray | None, n_points: int) -> str:
        p = self.config.patches
        if not np.any(point_valid):
            return (
                f"no point patch has more than {p.min_points_per_node} points: the cloud ({n_points} points after "
                "voxelisation) is too small or too sparse for the model"
            )
        if img_valid is not None and not np.any(img_valid):
            return f"the depth map has no valid depth (0 < z <= {p.max_depth:g} m) in any image patch"
        return ""

    def _failure(self, reason: str, timer: _Timer, total_start: float, **prior_fields) -> Registration:
        return Registration(
            T_cam_from_cloud=np.eye(4),
            pixels=np.zeros((0, 2)),
            points=np.zeros((0, 3)),
            scores=np.zeros(0, np.float32),
            inliers=np.zeros(0, bool),
            success=False,
            reason=reason,
            timings=self._timings(timer, total_start),
            **prior_fields,
        )

    @staticmethod
    def _timings(timer: _Timer, total_start: float) -> dict[str, float]:
        t = timer.timings
        for name in PREPROCESS_STAGES + ("graph",) + POSTPROCESS_STAGES:
            t.setdefault(name, 0.0)
        t["preprocess"] = sum(t[name] for name in PREPROCESS_STAGES)
        t["postprocess"] = sum(t[name] for name in POSTPROCESS_STAGES)
        t["total"] = time.perf_counter() - total_start
        return t

    def _resize_depth(self, depth: np.ndarray | None, image_hw: tuple[int, int]) -> np.ndarray | None:
        """The image's (H, W) depth (m) checked against the image and resized to the model's size."""
        if depth is None:
            return None
        try:
            depth = np.asarray(depth, dtype=np.float32)
        except (TypeError, ValueError) as exc:
            raise InputShapeError(f"depth must be a numeric (H, W) array in metres: {exc}") from None
        if depth.shape != tuple(image_hw):
            raise InputShapeError(
                f"depth has shape {depth.shape} but the image is {tuple(image_hw)}; pass the image's own depth"
            )
        return resize_depth(np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0), self.config.image_size())

    def _refine(
        self,
        pnp: PnPResult,
        out: dict,
        points0: np.ndarray,
        pixels: np.ndarray,
        matched_points: np.ndarray,
        K: np.ndarray,
        dist: np.ndarray | None,
    ) -> PnPResult:
        """PnP's pose refined by guided matching (``MatchingConfig.refine_*``), its inliers among the fine
        correspondences re-counted under the refined pose; ``pnp`` itself when it failed or refinement is off."""
        m = self.config.matching
        if not pnp.success:
            return pnp
        ref = refine_pose(
            pnp.R, pnp.t, K, out["img_fine"][0], out["pcd_fine"], points0, m, self.config.patches.pixel_stride, dist
        )
        if not ref.refined:
            return pnp
        err, z = reprojection_errors(pixels, matched_points, K, dist, ref.R, ref.t)
        return replace(pnp, R=ref.R, t=ref.t, inliers=(err < m.pnp_reprojection_px) & (z > 0))

    def _depth_pose(
        self, pnp, depth, K, dist, points0, pixels, matched_points, K_model, colored=None
    ) -> tuple[PnPResult, dict]:
        """The RGB-D pose (``register(depth_pose=True)``) in the frame of ``points0``, as a PnPResult (inliers: the
        image matches within ``pnp_reprojection_px`` of it) and the Registration's depth fields. ``colored``:
        (the image as (H, W, 3) uint8 RGB, the coloured cloud points in the frame of ``points0``, their RGB) for the
        coloured ICP, or None."""
        m, p = self.config.matching, self.config.patches
        depth = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0)
        cam = depth_points(depth, np.asarray(K, np.float64), p.max_depth, dist)
        T_image = pnp.T_cam_from_cloud if pnp.success else None
        dp = depth_pose(cam, points0, m, T_image, self.seed)
        fields = {
            "pose_source": {"depth": "depth", "image": "image+depth"}.get(dp.source, "depth"),
            "depth_fitness": float(dp.fitness),
            "depth_rmse_m": float(dp.rmse_m) if np.isfinite(dp.rmse_m) else None,
            "depth_stability": float(dp.stability),
        }
        if not dp.found:
            return replace(pnp, success=False, reason=dp.reason), fields
        T_cam = dp.T_cam_from_cloud
        if colored is not None and m.depth_color_voxel_m > 0:
            photo, points, colors = colored
            v, u = depth_pixels(depth, p.max_depth)
            ref = refine_with_colors(
                T_cam,
                cam,
                photo[v, u],
                points,
                colors,
                m.depth_color_voxel_m,
                m.depth_color_distance_m,
                m.depth_color_geometric_weight,
            )
            T_cam = ref.T_cam_from_cloud
            fields["depth_color_shift_m"] = ref.shift_m
        R, t = T_cam[:3, :3], T_cam[:3, 3]
        err, z = reprojection_errors(pixels, matched_points, K_model, dist, R, t)
        inliers = (err < m.pnp_reprojection_px) & (z > 0)
        return replace(pnp, success=True, reason="", R=R, t=t, inliers=inliers), fields

    def _accept_depth(self, found: bool, reason: str, fields: dict) -> tuple[bool, str]:
        """The RGB-D acceptance rule: the ICP's fitness >= MatchingConfig.depth_min_fitness and the matched
        surface's stability >= depth_min_stability."""
        m = self.config.matching
        if not found:
            return False, reason
        fit, stab = fields["depth_fitness"], fields["depth_stability"]
        if fit < m.depth_min_fitness:
            return False, (
                f"the cloud explains {fit:.0%} of the depth under the best pose (depth_min_fitness "
                f"{m.depth_min_fitness:g}): the depth and the cloud do not seem to show the same surface"
            )
        if stab < m.depth_min_stability:
            return False, (
                f"the matched surface could slide (stability {stab:.3f} below depth_min_stability "
                f"{m.depth_min_stability:g}: mostly one plane or a corridor), so the pose along it is a guess"
            )
        return True, ""

    def _accept(
        self, pnp_success: bool, reason: str, inliers: np.ndarray, coverage: float | None = None
    ) -> tuple[bool, str]:
        """The acceptance rule (MatchingConfig: min_inliers, min_inlier_ratio, min_inlier_coverage)."""
        m = self.config.matching
        if not pnp_success:
            return False, reason
        n = int(inliers.sum())
        if n < m.min_inliers:
            return False, f"only {n} RANSAC inliers (need {m.min_inliers})"
        ratio = n / max(len(inliers), 1)
        if ratio < m.min_inlier_ratio:
            return False, f"inlier ratio {ratio:.3f} below {m.min_inlier_ratio}"
        if coverage is not None and coverage < m.min_inlier_coverage:
            return False, (
                f"inliers cover {coverage:.3f} of the image's {m.coverage_grid}x{m.coverage_grid} cells, "
                f"below {m.min_inlier_coverage}"
            )
        return True, ""

    @staticmethod
    def _confidence(inliers: np.ndarray) -> float:
        n = float(np.count_nonzero(inliers))
        return n / (n + CONFIDENCE_HALF_INLIERS)


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _is_number(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and np.isfinite(x)
