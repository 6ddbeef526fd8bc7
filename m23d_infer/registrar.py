"""Registrar: image + cloud + K -> camera pose, through preprocess -> ONNX graph -> postprocess."""
from __future__ import annotations

import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from m23d_infer.errors import InputShapeError, ModelFormatError
from m23d_infer.graph import DEFAULT_MODEL_PATH, MatcherGraph
from m23d_infer.postprocess.matching import coarse_match, fine_match
from m23d_infer.postprocess.pnp import solve_pnp
from m23d_infer.preprocess.image import prepare_image, validate_intrinsics
from m23d_infer.preprocess.patches import image_node_valid, image_patches, partition_points
from m23d_infer.preprocess.pyramid import build_point_pyramid, voxel_downsample
from m23d_infer.preprocess.validate import validate_cloud
from m23d_infer.result import Registration

#: Default cap on stage-0 points after voxelisation (bounded memory and time).
DEFAULT_MAX_POINTS = 30000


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


class Registrar:
    """Registers camera images to point clouds with an exported m23d matcher.

    Args:
        model: path of an m23d ONNX file; None uses the bundled default model.
        providers: ONNX Runtime execution providers; None picks TensorRT/CUDA when present, else CPU.
        num_threads: intra-op threads of the graph (None: ONNX Runtime's default, all cores).
        seed: RANSAC seed; the same inputs and seed give the same pose.
        max_points: cap on the voxelised cloud (points beyond it are dropped by a seeded
            random subsample), keeping time and memory bounded.

    One Registrar may be shared by several threads.
    """

    def __init__(
        self,
        model: str | os.PathLike | None = None,
        providers: Sequence[str] | None = None,
        num_threads: int | None = None,
        seed: int = 0,
        max_points: int = DEFAULT_MAX_POINTS,
    ) -> None:
        if model is None:
            if not DEFAULT_MODEL_PATH.is_file():
                raise ModelFormatError(
                    f"no bundled model at {DEFAULT_MODEL_PATH}; pass model=PATH to an ONNX file from `m23d export`"
                )
            model = DEFAULT_MODEL_PATH
        if max_points < 16:
            raise InputShapeError(f"max_points must be >= 16, got {max_points}")
        self.model_path = Path(model)
        self.graph = MatcherGraph(self.model_path, providers=providers, num_threads=num_threads)
        self.info = self.graph.info
        self.config = self.info.config
        self.seed = int(seed)
        self.max_points = int(max_points)
        h, w = self.config.image_size()
        self.image_patches = image_patches(h, w, self.config.patches)

    def register(
        self,
        image: np.ndarray,
        cloud: np.ndarray,
        K: np.ndarray,
        depth: np.ndarray | None = None,
        dist: np.ndarray | None = None,
    ) -> Registration:
        """Estimate the pose of the camera that took ``image`` relative to ``cloud``.

        Args:
            image: (H, W, 3) uint8 RGB; grey (H, W), RGBA and 16-bit are accepted too. Resized to
                the model's size (K scaled to match); the aspect ratio must match the model's.
            cloud: (N, 3) float points in the cloud frame, metres (extra columns are ignored).
            K: (3, 3) intrinsics of ``image`` in pixels.
            depth: optional (H, W) depth of the image in metres (0 = no depth); only marks which
                image patches can match.
            dist: optional OpenCV distortion coefficients of ``image`` (used by PnP).

        Returns:
            Registration with ``T_cam_from_cloud`` (x_cam = R p + t) and ``success``/``reason``.
        """
        cfg = self.config
        timer = _Timer()
        total_start = time.perf_counter()
        with timer("image"):
            image = np.asarray(image)
            if image.ndim < 2:
                raise InputShapeError(f"image must be (H, W) or (H, W, C), got shape {image.shape}")
            K = validate_intrinsics(K, image.shape[:2])
            prepared = prepare_image(image, K, cfg.image_size())
            depth_model = self._resize_depth(depth, image.shape[:2])
        with timer("voxel"):
            points = validate_cloud(cloud)
            points0 = voxel_downsample(points, cfg.points.voxel_size)
            if len(points0) > self.max_points:
                keep = np.random.default_rng(self.seed).choice(len(points0), self.max_points, replace=False)
                points0 = points0[np.sort(keep)]
        with timer("pyramid"):
            pyramid = build_point_pyramid(points0, cfg.points, self.info.neighbor_limits)
        with timer("partition"):
            point_patches = partition_points(pyramid.points[0], pyramid.points[-1], cfg.patches)
            img_valid = image_node_valid(depth_model, self.image_patches, cfg.patches)
        with timer("graph"):
            inputs = {"image": prepared.tensor, **pyramid.graph_inputs()}
            out = self.graph.run(inputs)
        with timer("coarse"):
            coarse = coarse_match(out["img_coarse"], out["pcd_coarse"], img_valid, point_patches.node_valid, cfg.matching)
        with timer("fine"):
            fine = fine_match(out["img_fine"][0], out["pcd_fine"], coarse, self.image_patches, point_patches, cfg.matching)
        matched_points = pyramid.points[0][fine.point_indices]
        with timer("pnp"):
            pnp = solve_pnp(fine.pixels, matched_points, prepared.K, dist, cfg.matching, self.seed)

        t = timer.timings
        t["preprocess"] = t["image"] + t["voxel"] + t["pyramid"] + t["partition"]
        t["postprocess"] = t["coarse"] + t["fine"] + t["pnp"]
        t["total"] = time.perf_counter() - total_start

        sx, sy = prepared.scale
        pixels = np.empty_like(fine.pixels, dtype=np.float64)
        pixels[:, 0] = (fine.pixels[:, 0] + 0.5) / sx - 0.5
        pixels[:, 1] = (fine.pixels[:, 1] + 0.5) / sy - 0.5
        inliers = np.asarray(pnp.inliers, dtype=bool)
        success, reason = self._accept(pnp.success, pnp.reason, inliers)
        T = pnp.T_cam_from_cloud if pnp.success else np.eye(4)
        return Registration(
            T_cam_from_cloud=T,
            pixels=pixels,
            points=matched_points.astype(np.float32),
            scores=np.asarray(fine.scores, dtype=np.float32),
            inliers=inliers,
            success=success,
            reason="" if success else (reason or "pose rejected"),
            confidence=self._confidence(inliers),
            timings=t,
        )

    # ---- helpers ----
    def _resize_depth(self, depth: np.ndarray | None, image_hw: tuple[int, int]) -> np.ndarray | None:
        if depth is None:
            return None
        import cv2

        depth = np.asarray(depth, dtype=np.float32)
        if depth.shape != tuple(image_hw):
            raise InputShapeError(f"depth has shape {depth.shape} but the image is {tuple(image_hw)}; pass the image's own depth")
        h, w = self.config.image_size()
        depth = np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0)
        return cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)

    def _accept(self, pnp_success: bool, reason: str, inliers: np.ndarray) -> tuple[bool, str]:
        m = self.config.matching
        if not pnp_success:
            return False, reason
        n = int(inliers.sum())
        if n < m.min_inliers:
            return False, f"only {n} RANSAC inliers (need {m.min_inliers})"
        ratio = n / max(len(inliers), 1)
        if ratio < m.min_inlier_ratio:
            return False, f"inlier ratio {ratio:.3f} below {m.min_inlier_ratio}"
        return True, ""

    def _confidence(self, inliers: np.ndarray) -> float:
        n = float(np.count_nonzero(inliers))
        return n / (n + float(self.config.matching.min_inliers))
