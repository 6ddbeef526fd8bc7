"""Training samples: one image-cloud pair -> everything a training step needs (a torch Dataset).

Per pair (``PairDataset.load``), with the runtime's own preprocessing
(``m23d_infer.preprocess``), so training sees what inference sees:

1. read the pair (``m23d_infer.dataset.load_pair``);
2. augment the cloud (training split only): rotation about its centroid by
   uniform angles in [-a, a] per axis (after an optional heading turn,
   ``aug_yaw_rad``), translation N(0, s) per axis; the GT pose becomes
   ``T_cam_from_cloud @ inv(A)`` for the augmentation A; optionally thicken
   its surface with Gaussian noise (``aug_thickness_m``, :func:`thicken`);
3. voxelise at the stage-0 voxel, cap to ``points_cap`` points (random subset),
   add uniform +-``aug_noise`` per coordinate (training only);
4. image -> model input (``prepare_image``, K scaled), depth resized (nearest);
5. point pyramid, point and image patches, image node validity;
6. ground truth (``m23d.train.gt``): node overlaps and pixel-point pairs.

Randomness is a pure function of (seed, epoch, index): a resumed run draws
exactly the same augmentations.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from m23d.train.config import TrainConfig
from m23d.train.gt import (
    CoarseGT,
    FineGT,
    ImageGeometry,
    PointGeometry,
    fine_correspondences,
    image_geometry,
    node_overlaps,
    point_geometry,
)
from m23d.train.photometric import PhotometricConfig, augment_photometric
from m23d_infer.config import MatcherConfig
from m23d_infer.dataset import load_pair, metadata_root, read_metadata
from m23d_infer.errors import ConfigError, DataError
from m23d_infer.preprocess.image import prepare_image, resize_depth
from m23d_infer.preprocess.patches import ImagePatches, PointPatches, image_node_valid, image_patches, partition_points
from m23d_infer.preprocess.pyramid import PointPyramid, build_point_pyramid, voxel_downsample

__all__ = ["TrainSample", "PairDataset", "find_split", "rotation_matrix", "augmentation_transform", "thicken"]


@dataclass
class TrainSample:
    """One preprocessed pair.

    Attributes:
        image: (1, 1, H, W) float32 model input.
        pyramid: the point pyramid (numpy, ``graph_io`` layouts).
        points, neighbors, subsampling, upsampling: the pyramid as torch tensors (Matcher inputs).
        image_patches, point_patches: coarse nodes (``m23d_infer.preprocess.patches``).
        img_node_valid: (M,) bool image nodes with depth.
        img_geom, pcd_geom: fine pixels and stage-0 points in the camera frame (``m23d.train.gt``).
        coarse_gt, fine_gt: ground truth of the losses.
        K: (3, 3) intrinsics at the model resolution.
        T_cam_from_cloud: (4, 4) GT pose of the (augmented) cloud.
        depth: (H, W) depth (m) at the model resolution.
        scene_name, index: where it came from.
    """

    image: torch.Tensor
    pyramid: PointPyramid
    points: list[torch.Tensor]
    neighbors: list[torch.Tensor]
    subsampling: list[torch.Tensor]
    upsampling: list[torch.Tensor]
    image_patches: ImagePatches
    point_patches: PointPatches
    img_node_valid: np.ndarray
    img_geom: ImageGeometry
    pcd_geom: PointGeometry
    coarse_gt: CoarseGT
    fine_gt: FineGT
    K: np.ndarray
    T_cam_from_cloud: np.ndarray
    depth: np.ndarray
    scene_name: str = ""
    index: int = -1
    extras: dict = field(default_factory=dict)

    def to(self, device: torch.device | str) -> "TrainSample":
        """Move the network inputs to ``device`` (in place; GT stays on the CPU and moves lazily)."""
        self.image = self.image.to(device)
        for name in ("points", "neighbors", "subsampling", "upsampling"):
            setattr(self, name, [t.to(device) for t in getattr(self, name)])
        return self

    def graph_inputs(self) -> tuple[torch.Tensor, ...]:
        """Positional ``Matcher.forward`` inputs (order of ``graph_io.input_names``)."""
        return (self.image, *self.points, *self.neighbors, *self.subsampling, *self.upsampling)


def rotation_matrix(angles: np.ndarray) -> np.ndarray:
    """R = Rz(c) @ Ry(b) @ Rx(a) for angles (a, b, c) in radians."""
    a, b, c = angles
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


def augmentation_transform(cloud: np.ndarray, cfg: TrainConfig, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) A with p' = A p: rotation about the cloud's centroid, then a Gaussian translation.

    The rotation is a small one (``aug_rotation_rad`` per axis) after a heading turn about the cloud frame's y axis
    (``aug_yaw_rad``; drawn last, and only when non-zero, so runs without it draw the same numbers as before).
    """
    centroid = np.asarray(cloud, np.float64).mean(axis=0)
    R = rotation_matrix(rng.uniform(-cfg.aug_rotation_rad, cfg.aug_rotation_rad, 3))
    t = rng.normal(0.0, cfg.aug_translation_std, 3)
    if cfg.aug_yaw_rad > 0:
        R = R @ rotation_matrix(np.array([0.0, rng.uniform(-cfg.aug_yaw_rad, cfg.aug_yaw_rad), 0.0]))
    A = np.eye(4)
    A[:3, :3] = R
    A[:3, 3] = centroid - R @ centroid + t
    return A


def thicken(cloud: np.ndarray, max_sigma_m: float, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) cloud plus Gaussian noise per coordinate, its sigma (m) drawn uniformly in [0, ``max_sigma_m``]:
    the surface thickness of a cloud fused from real depth frames (sensor noise and pose errors)."""
    sigma = rng.uniform(0.0, max_sigma_m)
    return cloud + rng.normal(0.0, sigma, cloud.shape)


def find_split(data: str | Path, split: str) -> Path | None:
    """The ``<split>.pkl`` of a metadata folder: ``data/<split>.pkl`` or ``data/metadata/<split>.pkl``."""
    data = Path(data)
    for cand in (data / f"{split}.pkl", data / "metadata" / f"{split}.pkl"):
        if cand.is_file():
            return cand
    return None


def require_split(data: str | Path, split: str) -> Path:
    """:func:`find_split`, raising ``DataError`` (what was looked for, and where) when the split is missing."""
    found = find_split(data, split)
    if found is None:
        raise DataError(f"no {split}.pkl in {data} (nor in {Path(data) / 'metadata'}); expected 2D3D-MATR metadata")
    return found


class PairDataset(torch.utils.data.Dataset):
    """The pairs of one metadata split as ``TrainSample`` s.

    Args:
        metadata: path of the split's pickle (2D3D-MATR format).
        matcher_cfg, train_cfg: configs.
        neighbor_limits: (K_0..K_S-1) (``calibrate``); may be set later.
        augment: apply the training augmentation (also needs ``train_cfg.augment``).
        max_pairs: keep at most ``max_pairs`` entries, evenly spaced over the split (first and last
            included), so a capped validation still sees every scene rather than the first one.

    Raises:
        ConfigError: ``max_pairs`` < 1.
        DataError: no pairs in the split.
    """

    def __init__(
        self,
        metadata: str | Path,
        matcher_cfg: MatcherConfig,
        train_cfg: TrainConfig,
        neighbor_limits: tuple[int, ...] | None = None,
        augment: bool = False,
        max_pairs: int | None = None,
    ):
        self.metadata = Path(metadata)
        self.entries = read_metadata(self.metadata)
        if max_pairs is not None and int(max_pairs) < 1:
            raise ConfigError(f"max_pairs must be >= 1 or None, got {max_pairs}")
        if max_pairs is not None and int(max_pairs) < len(self.entries):
            keep = np.linspace(0, len(self.entries) - 1, int(max_pairs)).round().astype(int)
            self.entries = [self.entries[i] for i in keep]
        if not self.entries:
            raise DataError(f"{self.metadata} holds no pairs; nothing to train or validate on")
        self.root = metadata_root(self.metadata)
        self.mcfg, self.tcfg = matcher_cfg, train_cfg.resolve(matcher_cfg)
        self.neighbor_limits = None if neighbor_limits is None else tuple(int(k) for k in neighbor_limits)
        self.augment = bool(augment and train_cfg.augment)
        self.epoch = 0
        self._intrinsics: dict = {}
        h, w = matcher_cfg.image_size()
        matcher_cfg.check_image_size(h, w)
        self.image_patches = image_patches(h, w, matcher_cfg.patches)

    def __len__(self) -> int:
        return len(self.entries)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __getitem__(self, index: int) -> TrainSample:
        return self.load(index, self.epoch)

    def _rng(self, epoch: int, index: int, stream: int) -> np.random.Generator:
        return np.random.default_rng([self.tcfg.seed, epoch, index, stream])

    def _stage0(self, cloud: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        pts = voxel_downsample(cloud, self.mcfg.points.voxel_size)
        cap = self.tcfg.points_cap
        if cap is not None and len(pts) > cap:
            pts = pts[np.sort(rng.choice(len(pts), cap, replace=False))]
        return pts

    def calibration_clouds(self, limit: int | None = None) -> Iterator[np.ndarray]:
        """Stage-0 clouds (voxelised, capped, not augmented) of the first ``limit`` pairs."""
        n = len(self) if limit is None else min(len(self), int(limit))
        for i in range(n):
            pair = load_pair(self.entries[i], self.root, self._intrinsics)
            yield self._stage0(pair.cloud, self._rng(0, i, 1))

    def load(self, index: int, epoch: int = 0) -> TrainSample:
        """Preprocess pair ``index`` with the randomness of ``epoch`` (see the module docstring)."""
        if self.neighbor_limits is None:
            raise DataError("PairDataset needs neighbour limits before loading samples (calibrate first)")
        mcfg, tcfg = self.mcfg, self.tcfg
        pair = load_pair(self.entries[index], self.root, self._intrinsics)
        cloud = np.asarray(pair.cloud, np.float64)
        T = np.asarray(pair.T_cam_from_cloud, np.float64)
        rng = self._rng(epoch, index, 0)
        if self.augment:
            A = augmentation_transform(cloud, tcfg, rng)
            cloud = cloud @ A[:3, :3].T + A[:3, 3]
            T = T @ np.linalg.inv(A)
            if tcfg.aug_thickness_m > 0:
                cloud = thicken(cloud, tcfg.aug_thickness_m, rng)
        points0 = self._stage0(cloud, rng)
        if self.augment and tcfg.aug_noise > 0:
            points0 = (points0 + rng.uniform(-tcfg.aug_noise, tcfg.aug_noise, points0.shape)).astype(np.float32)
        if len(points0) < 2:
            raise DataError(f"{pair.cloud_file}: the cloud has {len(points0)} points after voxelisation")

        h, w = mcfg.image_size()
        prepared = prepare_image(pair.image, pair.K, (h, w))
        if self.augment and tcfg.photometric:  # at the model's size (4-16x cheaper than at the camera's)
            rgb = augment_photometric(prepared.rgb, PhotometricConfig(), self._rng(epoch, index, 2))
            prepared = prepare_image(rgb, prepared.K, (h, w))
        depth = resize_depth(np.nan_to_num(pair.depth, nan=0.0), (h, w))
        pyramid = build_point_pyramid(points0, mcfg.points, self.neighbor_limits)
        point_patches = partition_points(pyramid.points[0], pyramid.points[-1], mcfg.patches)
        img_valid = image_node_valid(depth, self.image_patches, mcfg.patches)

        img_geom = image_geometry(depth, prepared.K, mcfg.patches.pixel_stride, mcfg.patches.max_depth)
        pcd_geom = point_geometry(pyramid.points[0], prepared.K, T)
        coarse = node_overlaps(
            img_geom, self.image_patches, pcd_geom, point_patches, tcfg.gt_radius_3d, tcfg.gt_radius_2d
        )
        fine = fine_correspondences(img_geom, pcd_geom, tcfg.gt_radius_3d, tcfg.gt_radius_2d)

        def tens(arrays):
            return [torch.from_numpy(np.ascontiguousarray(a)) for a in arrays]

        return TrainSample(
            image=torch.from_numpy(prepared.tensor),
            pyramid=pyramid,
            points=tens(pyramid.points),
            neighbors=tens(pyramid.neighbors),
            subsampling=tens(pyramid.subsampling),
            upsampling=tens(pyramid.upsampling),
            image_patches=self.image_patches,
            point_patches=point_patches,
            img_node_valid=img_valid,
            img_geom=img_geom,
            pcd_geom=pcd_geom,
            coarse_gt=coarse,
            fine_gt=fine,
            K=prepared.K,
            T_cam_from_cloud=T,
            depth=depth,
            scene_name=pair.scene_name,
            index=int(index),
        )
