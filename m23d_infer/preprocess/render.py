"""A coloured point cloud seen from a pose: a z-buffered splat rendering (the colour pose's view of the cloud).

Each point is drawn as a square of side ``2 r + 1`` pixels, ``r`` growing with the cloud's point spacing over the
point's depth (so a surface has no holes at any distance, up to ``max_splat_px``), and the nearest point wins
every pixel. The rendering keeps, per pixel, which point it shows, so a keypoint found in it names a 3-D point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RenderedView", "point_spacing", "render_cloud"]

#: Background grey of pixels that no point covers (XFeat finds few keypoints on a flat background).
BACKGROUND = 127


@dataclass(frozen=True)
class RenderedView:
    """``rgb`` (H, W, 3) uint8; ``point_index`` (H, W) int64: the cloud row each pixel shows, -1 for none."""

    rgb: np.ndarray
    point_index: np.ndarray

    @property
    def coverage(self) -> float:
        """Share of the pixels that show a point."""
        return float((self.point_index >= 0).mean())


def point_spacing(points: np.ndarray, sample: int = 2000, seed: int = 0) -> float:
    """Median distance (m) from a point to its nearest neighbour, over ``sample`` seeded points of (N, 3)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, np.float64)
    if len(pts) < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(pts), size=min(sample, len(pts)), replace=False)
    d, _ = cKDTree(pts).query(pts[idx], k=2)
    return float(np.median(d[:, 1]))


def render_cloud(
    points: np.ndarray,
    colors: np.ndarray,
    T_cam_from_cloud: np.ndarray,
    K: np.ndarray,
    hw: tuple[int, int],
    spacing_m: float,
    max_splat_px: int = 2,
    min_depth_m: float = 0.1,
) -> RenderedView:
    """Render ``points`` (N, 3) (cloud frame, m) with ``colors`` (N, 3) uint8 from the camera ``T_cam_from_cloud``
    (x_cam = R p + t) with intrinsics ``K`` (3, 3) into an image of ``hw`` = (H, W) pixels.

    ``spacing_m`` (:func:`point_spacing`) sets each point's splat: half-side ``r = round(f * spacing / (2 z))``,
    clipped to [0, ``max_splat_px``]. Points nearer than ``min_depth_m`` are not drawn.
    """
    h, w = int(hw[0]), int(hw[1])
    T = np.asarray(T_cam_from_cloud, np.float64)
    cam = np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]
    z = cam[:, 2]
    front = np.flatnonzero(z > min_depth_m)
    cam, z = cam[front], z[front]
    f = 0.5 * (K[0, 0] + K[1, 1])
    u = np.rint(K[0, 0] * cam[:, 0] / z + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * cam[:, 1] / z + K[1, 2]).astype(np.int64)
    r = np.clip(np.rint(f * spacing_m / (2.0 * z)), 0, max_splat_px).astype(np.int64)
    near = (u >= -r) & (u < w + r) & (v >= -r) & (v < h + r)
    front, z, u, v, r = front[near], z[near], u[near], v[near], r[near]
    lin_parts, z_parts, id_parts = [], [], []
    for radius in np.unique(r):
        sel = np.flatnonzero(r == radius)
        us, vs, zs, ids = u[sel], v[sel], z[sel], front[sel]
        for du in range(-radius, radius + 1):
            for dv in range(-radius, radius + 1):
                uu, vv = us + du, vs + dv
                inside = np.flatnonzero((uu >= 0) & (uu < w) & (vv >= 0) & (vv < h))
                lin_parts.append(vv[inside] * w + uu[inside])
                z_parts.append(zs[inside])
                id_parts.append(ids[inside])
    index = np.full(h * w, -1, np.int64)
    if lin_parts:
        # per pixel the nearest point, ties to the lower row: the least depth, then the least row among those
        lin, zz, ids = np.concatenate(lin_parts), np.concatenate(z_parts), np.concatenate(id_parts)
        nearest = np.full(h * w, np.inf)
        np.minimum.at(nearest, lin, zz)
        tied = np.flatnonzero(zz == nearest[lin])
        none = np.iinfo(np.int64).max
        first = np.full(h * w, none)
        np.minimum.at(first, lin[tied], ids[tied])
        drawn = first < none
        index[drawn] = first[drawn]
    rgb = np.full((h * w, 3), BACKGROUND, np.uint8)
    shown = index >= 0
    rgb[shown] = np.asarray(colors, np.uint8)[index[shown]]
    return RenderedView(rgb=rgb.reshape(h, w, 3), point_index=index.reshape(h, w))
