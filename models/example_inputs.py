"""Synthetic graph inputs with real neighbour structure (for export checks, FLOP counts, tests).

Not a data set: the cloud is a "room corner" (a bumpy floor and two walls)
sampled densely enough that, after voxelisation at the stage-0 voxel, the
surfaces are fully occupied, which gives neighbour counts like real scans.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from m23d_infer.config import MatcherConfig, PointBackboneConfig


def synthetic_cloud(num_points: int, voxel: float, seed: int = 0) -> np.ndarray:
    """(num_points, 3) float32 stage-0 points (m), voxelised at ``voxel``.

    A floor and two walls of side a = voxel * sqrt(num_points / 3) (about 2 m
    for 20k points at 2.5 cm), with smooth bumps; a random subset of the
    occupied voxels' centroids, so the count is exact (fewer if the surfaces
    hold fewer voxels, which does not happen for the default sizes).
    """
    from m23d_infer.preprocess.pyramid import voxel_downsample

    rng = np.random.default_rng(seed)
    side = voxel * np.sqrt(num_points / 3.0) * 1.05
    per_face = int(4 * (side / voxel) ** 2)
    u, v = rng.uniform(0, side, (2, 3, per_face))
    bump = 0.05 * side * np.sin(2.5 * u / side * np.pi) * np.cos(1.5 * v / side * np.pi)
    floor = np.stack([u[0], v[0], bump[0]], 1)
    wall_x = np.stack([np.zeros_like(u[1]) + 0.3 * bump[1], u[1], v[1]], 1)
    wall_y = np.stack([u[2], np.zeros_like(u[2]) - 0.3 * bump[2], v[2]], 1)
    cloud = voxel_downsample(np.concatenate([floor, wall_x, wall_y]), voxel)
    keep = rng.permutation(len(cloud))[:num_points]
    return cloud[np.sort(keep)]


def synthetic_image(height: int, width: int, seed: int = 0) -> np.ndarray:
    """(1, 1, H, W) float32: a smooth random grey image in [0, 1] minus its mean."""
    rng = np.random.default_rng(seed)
    low = rng.random((height // 8 + 2, width // 8 + 2))
    ys = np.linspace(0, low.shape[0] - 1.001, height)
    xs = np.linspace(0, low.shape[1] - 1.001, width)
    y0, x0 = ys.astype(int), xs.astype(int)
    fy, fx = (ys - y0)[:, None], (xs - x0)[None, :]
    img = (
        low[y0][:, x0] * (1 - fy) * (1 - fx)
        + low[y0 + 1][:, x0] * fy * (1 - fx)
        + low[y0][:, x0 + 1] * (1 - fy) * fx
        + low[y0 + 1][:, x0 + 1] * fy * fx
    )
    img = 0.8 * img + 0.2 * rng.random((height, width))
    return (img - img.mean()).astype(np.float32)[None, None]


def default_neighbor_limits(cfg: PointBackboneConfig, num_points: int = 4000, seed: int = 0) -> tuple[int, ...]:
    """Neighbour limits calibrated on one synthetic cloud (as training would on real clouds)."""
    from m23d_infer.preprocess.pyramid import calibrate_neighbor_limits

    return calibrate_neighbor_limits([synthetic_cloud(num_points, cfg.voxel_size, seed)], cfg)


def example_inputs(
    cfg: MatcherConfig,
    height: int | None = None,
    width: int | None = None,
    num_points: int = 4000,
    neighbor_limits: Sequence[int] | None = None,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Graph inputs keyed by ``graph_io`` names for a synthetic image and cloud.

    Args:
        cfg: matcher config; the image defaults to its native size.
        num_points: N0 (stage-0 points).
        neighbor_limits: (K_0..K_S-1); default: calibrated on this cloud.
    """
    from m23d_infer.preprocess.pyramid import build_point_pyramid, calibrate_neighbor_limits

    h = cfg.image_height if height is None else height
    w = cfg.image_width if width is None else width
    cfg.check_image_size(h, w)
    cloud = synthetic_cloud(num_points, cfg.points.voxel_size, seed)
    if neighbor_limits is None:
        neighbor_limits = calibrate_neighbor_limits([cloud], cfg.points)
    pyramid = build_point_pyramid(cloud, cfg.points, neighbor_limits)
    return {"image": synthetic_image(h, w, seed), **pyramid.graph_inputs()}
