"""Coarse nodes and their patches: point nodes (last pyramid stage) and image nodes (docs/DESIGN.md §3, "Patches").

Point patches: every stage-0 point joins its nearest node (a last-stage point);
a node keeps at most ``max_points_per_node`` of its own points, nearest first,
and is valid when more than ``min_points_per_node`` points joined it.

Image patches: levels l = 0..L-1 with square cells of ``cell_px * 2**l`` pixels,
a grid of (H/cell) x (W/cell) nodes per level. A node's pixels are every
``pixel_stride``-th pixel of its cell, given as flat indices into the
(H/s) x (W/s) fine map (``graph_io``: fine entry (y, x) is pixel (u, v) = (s*x, s*y)).
Node order = finest level first, row-major inside a level: the rows of the
model's ``img_coarse``.

Pixels follow the OpenCV convention: integer (u, v) is the centre of the pixel
in column u, row v.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from m23d_infer.config import PatchConfig
from m23d_infer.errors import ConfigError, InputShapeError

__all__ = ["PointPatches", "ImagePatches", "partition_points", "image_patches", "image_node_valid"]


# --------------------------------------------------------------------------- point patches
@dataclass
class PointPatches:
    """Stage-0 points grouped by their nearest node.

    Attributes:
        node_indices: (M, P) int64 stage-0 indices of each node's points, nearest
            to the node first, padded with N0 (P = max_points_per_node).
        node_masks: (M, P) bool, True for real entries.
        node_valid: (M,) bool, node_sizes > min_points_per_node.
        point_to_node: (N0,) int64 nearest node of every stage-0 point.
        node_sizes: (M,) int64 number of points that joined each node (before truncation).
    """

    node_indices: np.ndarray
    node_masks: np.ndarray
    node_valid: np.ndarray
    point_to_node: np.ndarray
    node_sizes: np.ndarray

    @property
    def num_nodes(self) -> int:
        return len(self.node_indices)


def partition_points(points0: np.ndarray, nodes: np.ndarray, cfg: PatchConfig) -> PointPatches:
    """Assign stage-0 points to their nearest node (vectorised).

    Args:
        points0: (N0, 3) stage-0 points (m).
        nodes: (M, 3) node positions (m), normally the last pyramid stage.
        cfg: patch config (``max_points_per_node``, ``min_points_per_node``).

    Returns:
        PointPatches (see its attributes).
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points0, np.float64)
    c = np.asarray(nodes, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or c.ndim != 2 or c.shape[1] != 3:
        raise InputShapeError(f"points0 and nodes must be (N, 3); got {p.shape} and {c.shape}")
    if len(c) == 0:
        raise InputShapeError("partition_points needs at least one node")
    n0, m, cap = len(p), len(c), int(cfg.max_points_per_node)
    if len(p):
        dist, owner = cKDTree(c).query(p, k=1, workers=-1)
        owner = np.asarray(owner, np.int64)
    else:
        dist, owner = np.zeros(0), np.zeros(0, np.int64)
    sizes = np.bincount(owner, minlength=m).astype(np.int64)
    # Sort by (node, distance, index); rank of each point inside its node.
    order = np.lexsort((np.arange(n0), dist, owner))
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    rank = np.arange(n0) - starts[owner[order]]
    keep = rank < cap
    node_indices = np.full((m, cap), n0, np.int64)
    node_indices[owner[order][keep], rank[keep]] = order[keep]
    return PointPatches(
        node_indices=node_indices,
        node_masks=node_indices < n0,
        node_valid=sizes > int(cfg.min_points_per_node),
        point_to_node=owner,
        node_sizes=sizes,
    )


# --------------------------------------------------------------------------- image patches
@dataclass
class ImagePatches:
    """Image nodes of all levels for a model input of height x width.

    Attributes:
        height, width: model input size (px).
        stride: fine-map stride s (``pixel_stride``).
        cells: cell edge (px) per level.
        grid_shapes: (rows, cols) of the node grid per level.
        pixel_index: per level an (M_l, P_l) int64 array of flat indices into
            the (H/s)*(W/s) fine map; P_l = (cell_l / s)**2, pixels row-major in the cell.
        node_level_offset: (L,) first node index of each level in the concatenated order.
        num_nodes: M = sum of M_l.
    """

    height: int
    width: int
    stride: int
    cells: tuple[int, ...]
    grid_shapes: tuple[tuple[int, int], ...]
    pixel_index: list[np.ndarray]
    node_level_offset: tuple[int, ...]
    num_nodes: int

    @property
    def fine_shape(self) -> tuple[int, int]:
        """(H/s, W/s): shape of the fine map the pixel indices point into."""
        return (self.height // self.stride, self.width // self.stride)

    @property
    def num_levels(self) -> int:
        return len(self.cells)

    def level_slice(self, level: int) -> slice:
        """Rows of ``img_coarse`` that belong to ``level``."""
        start = self.node_level_offset[level]
        return slice(start, start + len(self.pixel_index[level]))

    def node_level(self) -> np.ndarray:
        """(M,) int64 level of every node."""
        return np.concatenate([np.full(len(p), level, np.int64) for level, p in enumerate(self.pixel_index)])

    def pixel_uv(self, flat_fine_idx: np.ndarray) -> np.ndarray:
        """Flat fine-map indices (K,) -> (K, 2) float64 model pixels (u, v) = (s*x, s*y)."""
        idx = np.asarray(flat_fine_idx, np.int64).reshape(-1)
        ws = self.width // self.stride
        return np.stack([(idx % ws) * self.stride, (idx // ws) * self.stride], axis=1).astype(np.float64)

    def node_centers_uv(self) -> np.ndarray:
        """(M, 2) float64 (u, v) centre of every node's cell, in model pixels.

        A cell of edge c at grid (row, col) covers pixels col*c .. col*c + c - 1,
        so its centre is u = col*c + (c - 1)/2 (pixel-centre convention); same for v.
        """
        out = []
        for c, (gh, gw) in zip(self.cells, self.grid_shapes):
            rows, cols = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
            out.append(np.stack([cols.ravel() * c + (c - 1) / 2, rows.ravel() * c + (c - 1) / 2], axis=1))
        return np.concatenate(out).astype(np.float64)


def image_patches(height: int, width: int, cfg: PatchConfig) -> ImagePatches:
    """Image nodes of ``cfg.image_levels`` levels for a model input of height x width (px)."""
    s = int(cfg.pixel_stride)
    cells = tuple(int(cfg.cell_px) * 2**level for level in range(cfg.image_levels))
    for c in cells:
        if height % c or width % c or height <= 0 or width <= 0:
            raise ConfigError(f"image size {height}x{width} must be positive multiples of the patch cell {c} px")
        if c % s:
            raise ConfigError(f"patch cell {c} px must be a multiple of pixel_stride {s}")
    ws = width // s
    pixel_index, grids, offsets, total = [], [], [], 0
    for c in cells:
        gh, gw, q = height // c, width // c, c // s
        # fine coordinates of node (r, k), pixel (j, i): y = r*q + j, x = k*q + i
        y = np.arange(gh)[:, None, None, None] * q + np.arange(q)[None, None, :, None]
        x = np.arange(gw)[None, :, None, None] * q + np.arange(q)[None, None, None, :]
        flat = (y * ws + x).reshape(gh * gw, q * q).astype(np.int64)
        pixel_index.append(flat)
        grids.append((gh, gw))
        offsets.append(total)
        total += gh * gw
    return ImagePatches(height, width, s, cells, tuple(grids), pixel_index, tuple(offsets), total)


def image_node_valid(depth: np.ndarray | None, patches: ImagePatches, cfg: PatchConfig) -> np.ndarray:
    """(M,) bool validity of the image nodes.

    Args:
        depth: (H, W) depth in metres at model resolution, or None. A node is
            valid when any of its (stride-sampled) pixels has 0 < z <= max_depth;
            NaN counts as missing. Without depth all nodes are valid.
    """
    if depth is None:
        return np.ones(patches.num_nodes, bool)
    d = np.asarray(depth, np.float64)
    if d.shape != (patches.height, patches.width):
        raise InputShapeError(
            f"depth must be {patches.height}x{patches.width} (the model input size), got shape {d.shape}; "
            "resize it with the image"
        )
    s = patches.stride
    with np.errstate(invalid="ignore"):
        ok = ((d[::s, ::s] > 0) & (d[::s, ::s] <= cfg.max_depth)).reshape(-1)
    return np.concatenate([ok[idx].any(axis=1) for idx in patches.pixel_index])
