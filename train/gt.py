"""Ground truth for the matching losses, from the image depth and the GT pose (CPU, vectorised numpy/torch).

Two products, both as in 2D3D-MATR:

* **node overlaps** (coarse loss): for every (image patch, point patch) pair,
  the fraction of the image patch's depth pixels whose nearest patch point
  (in 3-D) lies closer than ``radius_3d`` *and* projects closer than
  ``radius_2d`` to the pixel, and the same fraction seen from the point
  patch. Pairs with both fractions > 0 are returned. (2D3D-MATR first keeps
  the pairs whose enclosing spheres meet; here a KD-tree ball query over
  (pixel, point) pairs gives the same result without per-pair blocks.)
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
    "CoarseGT",
    "FineGT",
    "ImageGeometry",
    "PointGeometry",
    "image_geometry",
    "point_geometry",
    "node_overlaps",
    "fine_correspondences",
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


def _nearest_per_group(a: np.ndarray, group: np.ndarray, by_dist: np.ndarray) -> np.ndarray:
    """Indices of the pairs with the smallest distance in every (a, group) combination.

    ``by_dist`` is ``np.argsort(dist, kind="stable")`` (shared by all groupings of the same pairs);
    ties go to the lower pair index. ``a`` >= 0; ``group`` >= -1. Returns indices sorted by (a, group).
    """
    span = int(group.max()) + 2 if len(group) else 1
    key = a[by_dist].astype(np.int64) * span + (group[by_dist].astype(np.int64) + 1)
    _, first = np.unique(key, return_index=True)  # first occurrence in distance order = nearest
    return by_dist[first]


@torch.no_grad()
def node_overlaps(
    img: ImageGeometry,
    image_patches: ImagePatches,
    pcd: PointGeometry,
    point_patches: PointPatches,
    radius_3d: float,
    radius_2d: float,
) -> CoarseGT:
    """Overlap ratios of every overlapping (image node, point node) pair (see the module docstring).

    For a pixel p of image patch I and point patch P: p overlaps P when the
    nearest point of P to p (in 3-D) is closer than ``radius_3d`` and its
    projection lies within ``radius_2d`` of p; symmetrically for a point of P
    and the nearest depth pixel of I. img_overlap = overlapping depth pixels /
    depth pixels of I; pcd_overlap = overlapping points / points of P (points
    behind the camera never overlap but count in their patch's size).

    Computed from the (pixel, point) pairs closer than ``radius_3d`` (a KD-tree
    ball query), which contain every nearest neighbour that can pass the test,
    so no (patch, patch, pixels, points) block is ever built.

    Args:
        img: the image's fine pixels (``image_geometry``).
        image_patches: image nodes of all levels; node order = rows of ``img_coarse``.
        pcd: stage-0 points in the camera frame (``point_geometry``).
        point_patches: point nodes (``partition_points``); invalid nodes get no pairs.
        radius_3d: m; radius_2d: px.

    Returns:
        CoarseGT of the pairs with both overlaps > 0.
    """
    from scipy.spatial import cKDTree

    empty_l, empty_f = torch.zeros(0, dtype=torch.long), torch.zeros(0)
    n0 = pcd.points_cam.shape[0]
    node_idx = np.asarray(point_patches.node_indices, np.int64)
    node_mask = np.asarray(point_patches.node_masks, bool)
    num_pcd_nodes = len(node_idx)
    patch_of_point = np.full(n0 + 1, -1, np.int64)  # a point belongs to at most one patch
    rows = np.repeat(np.arange(num_pcd_nodes), node_idx.shape[1])
    flat = node_idx.reshape(-1)
    patch_of_point[flat[node_mask.reshape(-1)]] = rows[node_mask.reshape(-1)]
    patch_of_point = patch_of_point[:n0]
    pcd_size = node_mask.sum(1)
    pcd_ok = np.asarray(point_patches.node_valid, bool)

    valid_px = np.flatnonzero(img.valid.numpy())
    usable = np.flatnonzero(pcd.in_front.numpy() & (patch_of_point >= 0))
    if len(valid_px) == 0 or len(usable) == 0:
        return CoarseGT(empty_l, empty_l.clone(), empty_f, empty_f.clone())
    px_xyz = img.points.numpy()[valid_px].astype(np.float64)
    pt_xyz = pcd.points_cam.numpy()[usable].astype(np.float64)
    pairs = cKDTree(px_xyz).sparse_distance_matrix(cKDTree(pt_xyz), radius_3d, output_type="ndarray")
    if len(pairs) == 0:
        return CoarseGT(empty_l, empty_l.clone(), empty_f, empty_f.clone())
    keep = pairs["v"] < radius_3d  # strict, as the reference
    pix = valid_px[pairs["i"][keep]]  # fine-map index
    pts = usable[pairs["j"][keep]]  # stage-0 index
    d3 = pairs["v"][keep]
    d2 = np.linalg.norm(img.uv.numpy()[pix].astype(np.float64) - pcd.uv.numpy()[pts], axis=1)
    ok2 = d2 < radius_2d
    patch_p = patch_of_point[pts]

    by_dist = np.argsort(d3, kind="stable")
    # image side: per (pixel, point patch), the nearest point decides
    sel = _nearest_per_group(pix, patch_p, by_dist)
    sel = sel[ok2[sel]]
    img_pix, img_patch = pix[sel], patch_p[sel]

    num_fine = img.points.shape[0]
    out = []
    for level, pix_index in enumerate(image_patches.pixel_index):
        pix_index = np.asarray(pix_index, np.int64)
        m_l = len(pix_index)
        node_of_pixel = np.full(num_fine, -1, np.int64)
        node_of_pixel[pix_index] = np.repeat(np.arange(m_l), pix_index.shape[1]).reshape(pix_index.shape)
        img_size = img.valid.numpy()[pix_index].sum(1)
        # image-side counts for (image node, point node)
        inode = node_of_pixel[img_pix]
        ok = inode >= 0
        key_i = inode[ok] * num_pcd_nodes + img_patch[ok]
        # point side: per (point, image node of this level), the nearest depth pixel decides
        inode_all = node_of_pixel[pix]
        sel_p = _nearest_per_group(pts, inode_all, by_dist)
        sel_p = sel_p[ok2[sel_p] & (inode_all[sel_p] >= 0)]
        key_p = inode_all[sel_p] * num_pcd_nodes + patch_p[sel_p]
        ki, ci = np.unique(key_i, return_counts=True)
        kp, cp = np.unique(key_p, return_counts=True)
        both, ia, ib = np.intersect1d(ki, kp, assume_unique=True, return_indices=True)
        inodes, pnodes = both // num_pcd_nodes, both % num_pcd_nodes
        good = pcd_ok[pnodes] & (img_size[inodes] > 0)
        r_i = ci[ia] / np.maximum(img_size[inodes], 1)
        r_p = cp[ib] / np.maximum(pcd_size[pnodes], 1)
        out.append((inodes[good] + image_patches.node_level_offset[level], pnodes[good], r_i[good], r_p[good]))
    cat = [np.concatenate([o[k] for o in out]) for k in range(4)]
    return CoarseGT(
        img_nodes=torch.from_numpy(cat[0].astype(np.int64)),
        pcd_nodes=torch.from_numpy(cat[1].astype(np.int64)),
        img_overlaps=torch.from_numpy(cat[2].astype(np.float32)),
        pcd_overlaps=torch.from_numpy(cat[3].astype(np.float32)),
    )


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
