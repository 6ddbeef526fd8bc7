"""Ground truth for the matching losses, from the image depth and the GT pose (CPU, vectorised torch).

Two products, both as in 2D3D-MATR:

* **node overlaps** (coarse loss): for every (image patch, point patch) pair
  whose enclosing spheres come within ``radius_3d`` of each other, the fraction
  of the image patch's depth pixels whose nearest patch point (in 3-D) lies
  closer than ``radius_3d`` *and* projects closer than ``radius_2d`` to the
  pixel, and the same fraction seen from the point patch. Pairs with both
  fractions > 0 are returned.
* **pixel-point pairs** (fine loss): every stage-0 point that projects onto a
  pixel of the fine map (stride ``s``) whose back-projected depth point lies
  within ``radius_3d`` of it (and the pixel within ``radius_2d`` of the
  projection): one (fine pixel, point) pair per such point.

Frames: ``T_cam_from_cloud`` maps cloud points into the camera frame
(x_cam = R p + t). Pixels: OpenCV convention, integer (u, v) = pixel centre,
u = fx X/Z + cx. Depth in metres at the model resolution (0 or NaN = missing).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from m23d_infer.preprocess.patches import ImagePatches, PointPatches

#: A point behind the camera gets this pixel coordinate (never within any 2-D radius).
FAR_PIXEL = 1e8

__all__ = [
    "CoarseGT", "FineGT", "ImageGeometry", "PointGeometry", "image_geometry", "point_geometry",
    "node_overlaps", "fine_correspondences",
]


@dataclass
class ImageGeometry:
    """The fine-map pixels of one image, back-projected with its depth.

    Attributes:
        points: (Hs*Ws, 3) float32 camera-frame points (m) of the fine pixels (0 where invalid).
        valid: (Hs*Ws,) bool, depth present and 0 < z <= max_depth.
        uv: (Hs*Ws, 2) float32 model pixel (u, v) = (s*x, s*y) of fine entry (y, x).
        fine_shape: (Hs, Ws).
        stride: s.
    """

    points: torch.Tensor
    valid: torch.Tensor
    uv: torch.Tensor
    fine_shape: tuple[int, int]
    stride: int


@dataclass
class PointGeometry:
    """Stage-0 points in the camera frame and their projections.

    Attributes:
        points_cam: (N0, 3) float32 camera-frame points (m).
        uv: (N0, 2) float32 projected pixel (u, v); FAR_PIXEL for points with z <= 0.
        in_front: (N0,) bool, z > 0.
    """

    points_cam: torch.Tensor
    uv: torch.Tensor
    in_front: torch.Tensor


@dataclass
class CoarseGT:
    """Overlapping (image node, point node) pairs.

    Attributes:
        img_nodes: (C,) int64 image node index (rows of ``img_coarse``, all levels).
        pcd_nodes: (C,) int64 point node index (rows of ``pcd_coarse``).
        img_overlaps: (C,) float32 fraction of the image patch's depth pixels that overlap.
        pcd_overlaps: (C,) float32 fraction of the point patch's points that overlap.
    """

    img_nodes: torch.Tensor
    pcd_nodes: torch.Tensor
    img_overlaps: torch.Tensor
    pcd_overlaps: torch.Tensor

    def __len__(self) -> int:
        return int(self.img_nodes.numel())


@dataclass
class FineGT:
    """Ground-truth pixel-point pairs.

    Attributes:
        pixels: (G,) int64 flat indices into the (Hs, Ws) fine map.
        points: (G,) int64 stage-0 point indices.
    """

    pixels: torch.Tensor
    points: torch.Tensor

    def __len__(self) -> int:
        return int(self.pixels.numel())


def image_geometry(depth: np.ndarray, K: np.ndarray, stride: int, max_depth: float) -> ImageGeometry:
    """Back-project the fine-map pixels (every ``stride``-th pixel) of a depth map.

    Args:
        depth: (H, W) depth (m) at the model resolution; 0, negative or NaN = missing.
        K: (3, 3) intrinsics at the model resolution.
        stride: fine-map stride s (``PatchConfig.pixel_stride``).
        max_depth: depths above this (m) count as missing (``PatchConfig.max_depth``).
    """
    d = np.asarray(depth, np.float64)[::stride, ::stride]
    hs, ws = d.shape
    ys, xs = np.meshgrid(np.arange(hs), np.arange(ws), indexing="ij")
    u, v = (xs * stride).astype(np.float64), (ys * stride).astype(np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0) & (d <= max_depth)
    z = np.where(valid, d, 0.0)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    pts = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=-1).reshape(-1, 3)
    uv = np.stack([u, v], axis=-1).reshape(-1, 2)
    return ImageGeometry(
        points=torch.from_numpy(pts.astype(np.float32)),
        valid=torch.from_numpy(valid.reshape(-1)),
        uv=torch.from_numpy(uv.astype(np.float32)),
        fine_shape=(hs, ws),
        stride=int(stride),
    )


def point_geometry(points0: np.ndarray, K: np.ndarray, T_cam_from_cloud: np.ndarray) -> PointGeometry:
    """Move stage-0 points (cloud frame, m) into the camera and project them with K."""
    p = np.asarray(points0, np.float64)
    T = np.asarray(T_cam_from_cloud, np.float64)
    cam = p @ T[:3, :3].T + T[:3, 3]
    front = cam[:, 2] > 1e-9
    z = np.where(front, cam[:, 2], 1.0)
    uv = np.stack([K[0, 0] * cam[:, 0] / z + K[0, 2], K[1, 1] * cam[:, 1] / z + K[1, 2]], axis=1)
    uv[~front] = FAR_PIXEL
    return PointGeometry(
        points_cam=torch.from_numpy(cam.astype(np.float32)),
        uv=torch.from_numpy(uv.astype(np.float32)),
        in_front=torch.from_numpy(front),
    )


def _masked_sphere(points: torch.Tensor, masks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centres (B, 3) and radii (B,) of the masked points (B, K, 3); empty rows get radius 0."""
    w = masks.float()
    n = w.sum(1).clamp(min=1.0)
    centers = (points * w.unsqueeze(-1)).sum(1) / n.unsqueeze(-1)
    radii = (torch.linalg.norm(points - centers.unsqueeze(1), dim=-1) * w).amax(1)
    return centers, radii


@torch.no_grad()
def node_overlaps(
    img: ImageGeometry,
    image_patches: ImagePatches,
    pcd: PointGeometry,
    point_patches: PointPatches,
    radius_3d: float,
    radius_2d: float,
    chunk_elements: int = 1 << 22,
) -> CoarseGT:
    """Overlap ratios of every intersecting (image node, point node) pair (see the module docstring).

    Args:
        img: the image's fine pixels (``image_geometry``).
        image_patches: image nodes of all levels; node order = rows of ``img_coarse``.
        pcd: stage-0 points in the camera frame (``point_geometry``).
        point_patches: point nodes (``partition_points``); invalid nodes get no pairs.
        radius_3d: m; radius_2d: px.
        chunk_elements: bound on the elements of one (pairs, Ki, Kc) distance block (memory).

    Returns:
        CoarseGT with img/pcd overlaps > 0 on both sides.
    """
    pcd_idx = torch.from_numpy(np.asarray(point_patches.node_indices, np.int64))  # (Np, Kc) pad n0
    pcd_mask = torch.from_numpy(np.asarray(point_patches.node_masks, bool))
    pcd_node_ok = torch.from_numpy(np.asarray(point_patches.node_valid, bool)) & pcd_mask.any(1)
    pad = torch.full((1, 3), 0.0)
    pcd_pts = torch.cat([pcd.points_cam, pad])[pcd_idx]  # (Np, Kc, 3)
    pcd_uv = torch.cat([pcd.uv, pad[:, :2] + FAR_PIXEL])[pcd_idx]  # (Np, Kc, 2)
    pcd_mask = pcd_mask & torch.cat([pcd.in_front, torch.zeros(1, dtype=torch.bool)])[pcd_idx]
    pcd_centers, pcd_radii = _masked_sphere(pcd_pts, pcd_mask)

    out_img, out_pcd, out_io, out_po = [], [], [], []
    for level, pix in enumerate(image_patches.pixel_index):
        pix = torch.from_numpy(np.asarray(pix, np.int64))  # (Mi, Ki)
        img_pts, img_uv, img_mask = img.points[pix], img.uv[pix], img.valid[pix]
        img_centers, img_radii = _masked_sphere(img_pts, img_mask)
        img_ok = img_mask.any(1)
        reach = img_radii[:, None] + pcd_radii[None, :] + radius_3d
        near = torch.cdist(img_centers, pcd_centers) < reach
        near &= img_ok[:, None] & pcd_node_ok[None, :]
        ci, cp = torch.nonzero(near, as_tuple=True)
        if ci.numel() == 0:
            continue
        ki, kc = pix.shape[1], pcd_idx.shape[1]
        step = max(1, chunk_elements // (ki * kc))
        for s in range(0, ci.numel(), step):
            bi, bp = ci[s : s + step], cp[s : s + step]
            ip, iu, im = img_pts[bi], img_uv[bi], img_mask[bi]  # (b, Ki, .)
            pp, pu, pm = pcd_pts[bp], pcd_uv[bp], pcd_mask[bp]  # (b, Kc, .)
            dist = torch.cdist(ip, pp)  # (b, Ki, Kc)
            inf = torch.tensor(float("inf"))
            # image side: nearest real point of the patch for every pixel
            d_i, j_i = torch.where(pm[:, None, :], dist, inf).min(dim=2)
            nn_uv = torch.gather(pu, 1, j_i.unsqueeze(-1).expand(-1, -1, 2))
            ok_i = (d_i < radius_3d) & (torch.linalg.norm(iu - nn_uv, dim=-1) < radius_2d) & im
            # point side: nearest depth pixel of the patch for every point
            d_p, j_p = torch.where(im[:, :, None], dist, inf).min(dim=1)
            nn_uv = torch.gather(iu, 1, j_p.unsqueeze(-1).expand(-1, -1, 2))
            ok_p = (d_p < radius_3d) & (torch.linalg.norm(pu - nn_uv, dim=-1) < radius_2d) & pm
            r_i = ok_i.sum(1).float() / im.sum(1).clamp(min=1).float()
            r_p = ok_p.sum(1).float() / pm.sum(1).clamp(min=1).float()
            keep = (r_i > 0) & (r_p > 0)
            out_img.append(bi[keep] + image_patches.node_level_offset[level])
            out_pcd.append(bp[keep])
            out_io.append(r_i[keep])
            out_po.append(r_p[keep])
    if not out_img:
        empty_l, empty_f = torch.zeros(0, dtype=torch.long), torch.zeros(0)
        return CoarseGT(empty_l, empty_l.clone(), empty_f, empty_f.clone())
    return CoarseGT(torch.cat(out_img), torch.cat(out_pcd), torch.cat(out_io), torch.cat(out_po))


@torch.no_grad()
def fine_correspondences(img: ImageGeometry, pcd: PointGeometry, radius_3d: float, radius_2d: float) -> FineGT:
    """Ground-truth (fine pixel, stage-0 point) pairs (see the module docstring).

    Each point in front of the camera is rounded to its nearest fine-map pixel;
    the pair is kept when that pixel has depth, its back-projected point lies
    within ``radius_3d`` (m) of the point and the pixel within ``radius_2d``
    (px) of the point's projection.
    """
    hs, ws = img.fine_shape
    s = float(img.stride)
    x = torch.round(pcd.uv[:, 0] / s)
    y = torch.round(pcd.uv[:, 1] / s)
    inside = pcd.in_front & (x >= 0) & (x < ws) & (y >= 0) & (y < hs)
    pts = torch.nonzero(inside, as_tuple=True)[0]
    flat = (y[pts] * ws + x[pts]).long()
    ok = img.valid[flat]
    d3 = torch.linalg.norm(img.points[flat] - pcd.points_cam[pts], dim=1)
    d2 = torch.linalg.norm(img.uv[flat] - pcd.uv[pts], dim=1)
    ok &= (d3 < radius_3d) & (d2 < radius_2d)
    return FineGT(pixels=flat[ok], points=pts[ok])
