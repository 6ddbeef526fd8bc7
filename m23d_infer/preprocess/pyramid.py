"""Grid-subsampling pyramid and radius neighbours for the KPConv point backbone.

Everything here runs outside the network (docs/DESIGN.md §3, "Neighbour pyramid"):

* stage 0 = the input points, already voxelised at ``cfg.voxel_size``;
* stage i (i >= 1) = voxel-centroid grid subsampling of stage i-1 at ``cfg.voxel_sizes()[i]``;
* ``neighbors[i]``   : stage i  queries into stage i   at radius r_i,   limit K_i,   pad N_i;
* ``subsampling[i]`` : stage i+1 queries into stage i  at radius r_i,   limit K_i,   pad N_i;
* ``upsampling[i]``  : stage i  queries into stage i+1 at radius 2 r_i, limit K_i+1, pad N_i+1.

Every list is sorted by distance (nearest first), holds the supports with
distance **strictly less** than the radius, is truncated to its limit and padded
with ``len(support)`` (the graph's "shadow" point). Ties in distance come out in
an unspecified order.

Neighbour search backend (measured with ``python bench/bench_neighbors.py`` on
the 2-core machine, see the docstring of ``DEFAULT_BACKEND``): Open3D
``core.nns.NearestNeighborSearch`` hybrid search, one index per support level,
reused for every query into that level. ``scipy.spatial.cKDTree`` gives the same
lists and is kept as the ``"scipy"`` backend (used for counts and as a fallback).

Units: metres. Frames: the cloud's own frame (nothing here moves points).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from m23d_infer import graph_io
from m23d_infer.config import PointBackboneConfig
from m23d_infer.errors import ConfigError, InputShapeError

#: Neighbour search backend used by default: "open3d" or "scipy".
#: Chosen by ``bench/bench_neighbors.py`` (self-queries, K = limit, one index per level).
DEFAULT_BACKEND = "open3d"

__all__ = [
    "PointPyramid",
    "voxel_downsample",
    "voxel_means",
    "build_point_pyramid",
    "radius_neighbors",
    "neighbor_counts",
    "calibrate_neighbor_limits",
    "NeighborIndex",
    "DEFAULT_BACKEND",
]


# --------------------------------------------------------------------------- voxel grid
def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Voxel-centroid grid subsampling.

    Args:
        points: (N, 3) points (m), any float dtype.
        voxel: voxel edge (m), > 0. Voxels are the cells ``floor(p / voxel)``.

    Returns:
        (M, 3) float32: the mean of the points in each occupied voxel, ordered by
        voxel key (x-major, then y, then z). M = 0 for an empty input.
    """
    return voxel_means(points, None, voxel)[0].astype(np.float32)


def voxel_means(points: np.ndarray, values: np.ndarray | None, voxel: float) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`voxel_downsample` that also averages per-point values (colours, intensities) over each voxel.

    Args:
        points: (N, 3) points (m).
        values: (N,) or (N, C) per-point values, or None.
        voxel: voxel edge (m), > 0.

    Returns:
        (M, 3) float64 voxel centroids in :func:`voxel_downsample`'s order, and the (M,) / (M, C) float64 means of
        ``values`` over the same voxels (None without values).
    """
    if not voxel > 0:
        raise ConfigError(f"voxel size must be > 0, got {voxel}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputShapeError(f"points must be (N, 3), got shape {pts.shape}")
    vals = None if values is None else np.asarray(values, np.float64)
    if vals is not None and len(vals) != len(pts):
        raise InputShapeError(f"values must have one row per point ({len(pts)}), got {len(vals)}")
    if len(pts) == 0:
        return np.zeros((0, 3)), None if vals is None else np.zeros((0, *vals.shape[1:]))
    cells = np.floor(pts / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    if np.prod(dims.astype(np.float64)) < 2**62:
        key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    else:  # astronomically large extent: fall back to row-unique (slower, same result)
        _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    m = len(counts)

    def means(columns: np.ndarray) -> np.ndarray:  # vectorised bincounts, not a loop over points
        out = np.empty((m, columns.shape[1]), np.float64)
        for c in range(columns.shape[1]):
            out[:, c] = np.bincount(inverse, weights=columns[:, c], minlength=m)
        return out / counts[:, None]

    if vals is None:
        return means(pts), None
    return means(pts), means(vals.reshape(len(vals), -1)).reshape(m, *vals.shape[1:])


# --------------------------------------------------------------------------- neighbour search
class NeighborIndex:
    """A radius/kNN index over one support set, built once and queried many times.

    Args:
        support: (N, 3) points (m).
        backend: "open3d" (``core.nns`` hybrid search) or "scipy" (cKDTree).
        max_radius: largest radius that will be queried (Open3D's hybrid index
            is built for it; ignored by scipy).
    """

    def __init__(self, support: np.ndarray, backend: str | None = None, max_radius: float | None = None):
        self.support = np.ascontiguousarray(support, dtype=np.float32)
        self.backend = backend or DEFAULT_BACKEND
        if self.backend not in ("open3d", "scipy"):
            raise ConfigError(f"unknown neighbour backend {self.backend!r}; use 'open3d' or 'scipy'")
        self._o3d = None
        self._tree = None
        self._o3d_radius = max_radius

    def __len__(self) -> int:
        return len(self.support)

    def _open3d(self, radius: float):
        if self._o3d is None or (self._o3d_radius is not None and radius > self._o3d_radius):
            import open3d as o3d

            nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(self.support))
            r = max(radius, self._o3d_radius or 0.0)
            if not nns.hybrid_index(float(r)):
                raise RuntimeError("Open3D could not build the hybrid neighbour index")
            self._o3d, self._o3d_radius = nns, r
        return self._o3d

    def _scipy(self):
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.support.astype(np.float64))
        return self._tree

    def query(self, queries: np.ndarray, radius: float, limit: int) -> np.ndarray:
        """Radius neighbours of ``queries``.

        Returns:
            (Q, limit) int64 indices into the support, nearest first, only
            supports with distance < ``radius``, padded with ``len(support)``.
        """
        q = np.ascontiguousarray(queries, dtype=np.float32)
        n = len(self.support)
        limit = int(limit)
        if limit < 1:
            raise ConfigError(f"neighbour limit must be >= 1, got {limit}")
        if len(q) == 0 or n == 0:
            return np.full((len(q), limit), n, np.int64)
        k = min(limit, n)
        if self.backend == "open3d":
            import open3d as o3d

            idx, _, _ = self._open3d(radius).hybrid_search(o3d.core.Tensor(q), float(radius), k)
            idx = idx.numpy().astype(np.int64, copy=False).reshape(len(q), k)
            idx[idx < 0] = n
        else:
            _, idx = self._scipy().query(q.astype(np.float64), k=k, distance_upper_bound=radius, workers=-1)
            idx = np.asarray(idx, np.int64).reshape(len(q), k)  # cKDTree pads with n already
        if k < limit:
            idx = np.concatenate([idx, np.full((len(q), limit - k), n, np.int64)], axis=1)
        return idx

    def counts(self, queries: np.ndarray, radius: float) -> np.ndarray:
        """(Q,) int64 number of supports with distance < radius of each query (no limit)."""
        q = np.asarray(queries, dtype=np.float64)
        if len(q) == 0 or len(self.support) == 0:
            return np.zeros(len(q), np.int64)
        # cKDTree's ball query is inclusive (<=); shrink by one float32 ulp-ish to match '<'.
        r = float(np.nextafter(np.float32(radius), np.float32(0)))
        return np.asarray(self._scipy().query_ball_point(q, r, return_length=True, workers=-1), np.int64)


def radius_neighbors(
    queries: np.ndarray, support: np.ndarray, radius: float, limit: int, backend: str | None = None
) -> np.ndarray:
    """Radius neighbours of ``queries`` (Q,3) in ``support`` (N,3) at ``radius`` (m).

    Returns:
        (Q, limit) int64 indices into ``support`` sorted by distance (nearest
        first), distance < radius, truncated to ``limit``, padded with N.
    """
    return NeighborIndex(support, backend, radius).query(queries, radius, limit)


def neighbor_counts(queries: np.ndarray, support: np.ndarray, radius: float) -> np.ndarray:
    """(Q,) int64: how many supports lie within distance < ``radius`` (m) of each query."""
    return NeighborIndex(support, "scipy").counts(queries, radius)


# --------------------------------------------------------------------------- pyramid
@dataclass
class PointPyramid:
    """The point backbone's inputs for one cloud (S stages).

    Attributes:
        points: S arrays (N_i, 3) float32, metres, cloud frame.
        neighbors: S arrays (N_i, K_i) int64, padded with N_i.
        subsampling: S-1 arrays (N_i+1, K_i) int64 (stage i+1 rows into stage i), padded with N_i.
        upsampling: S-1 arrays (N_i, K_i+1) int64 (stage i rows into stage i+1), padded with N_i+1.
        neighbor_limits: (K_0, ..., K_S-1).
    """

    points: list[np.ndarray]
    neighbors: list[np.ndarray]
    subsampling: list[np.ndarray]
    upsampling: list[np.ndarray]
    neighbor_limits: tuple[int, ...] = field(default=())

    @property
    def num_stages(self) -> int:
        return len(self.points)

    def lengths(self) -> list[int]:
        """N_i per stage."""
        return [len(p) for p in self.points]

    def graph_inputs(self) -> dict[str, np.ndarray]:
        """Graph inputs keyed by ``graph_io`` names (everything but "image")."""
        s = self.num_stages
        arrays = list(self.points) + list(self.neighbors) + list(self.subsampling) + list(self.upsampling)
        names = graph_io.input_names(s)[1:]
        assert len(names) == len(arrays), (names, len(arrays))
        return dict(zip(names, arrays))


def _check_limits(neighbor_limits: Sequence[int], cfg: PointBackboneConfig) -> tuple[int, ...]:
    limits = tuple(int(k) for k in neighbor_limits)
    if len(limits) != cfg.num_stages or min(limits, default=0) < 1:
        raise ConfigError(
            f"neighbor_limits must be {cfg.num_stages} positive ints (one per stage), got {tuple(neighbor_limits)}"
        )
    return limits


def _stage_points(points0: np.ndarray, cfg: PointBackboneConfig) -> list[np.ndarray]:
    pts = np.ascontiguousarray(points0, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputShapeError(f"points0 must be (N, 3), got shape {pts.shape}")
    if len(pts) == 0:
        raise InputShapeError("points0 is empty: the point cloud needs at least one point")
    voxels = cfg.voxel_sizes()
    stages = [pts]
    for i in range(1, cfg.num_stages):
        stages.append(voxel_downsample(stages[-1], voxels[i]))
    return stages


def build_point_pyramid(
    points0: np.ndarray,
    cfg: PointBackboneConfig,
    neighbor_limits: Sequence[int],
    backend: str | None = None,
) -> PointPyramid:
    """Build the S-stage grid pyramid and its neighbour lists (docs/DESIGN.md §3).

    Args:
        points0: (N0, 3) stage-0 points (m), already voxelised at ``cfg.voxel_size``
            (use ``voxel_downsample(cloud, cfg.voxel_size)``).
        cfg: the point backbone config (voxel sizes, radii, number of stages).
        neighbor_limits: (K_0, ..., K_S-1), stored with the model.
        backend: neighbour search backend ("open3d" default, or "scipy").

    Returns:
        PointPyramid with the layouts of ``graph_io``.
    """
    limits = _check_limits(neighbor_limits, cfg)
    radii = cfg.radii()
    stages = _stage_points(points0, cfg)
    s = cfg.num_stages
    # One index per support level. Level i is queried at r_i (neighbors[i],
    # subsampling[i]) and at 2 r_{i-1} (upsampling[i-1]).
    index = []
    for i in range(s):
        rmax = max(radii[i], 2 * radii[i - 1] if i > 0 else 0.0)
        index.append(NeighborIndex(stages[i], backend, rmax))
    neighbors = [index[i].query(stages[i], radii[i], limits[i]) for i in range(s)]
    subsampling = [index[i].query(stages[i + 1], radii[i], limits[i]) for i in range(s - 1)]
    upsampling = [index[i + 1].query(stages[i], 2 * radii[i], limits[i + 1]) for i in range(s - 1)]
    return PointPyramid(stages, neighbors, subsampling, upsampling, limits)


def calibrate_neighbor_limits(
    clouds: Iterable[np.ndarray],
    cfg: PointBackboneConfig,
    percentile: float = 80,
    cap: int | None = None,
) -> tuple[int, ...]:
    """Neighbour limits per stage from training clouds (docs/DESIGN.md §3).

    For each stage i, counts the stage-i neighbours within r_i of every stage-i
    point over all clouds (self included), takes the ``percentile``-th
    percentile (rounded up) and caps it at ``cap`` (default
    ``cfg.neighbor_limit_cap``).

    Args:
        clouds: iterable of (N, 3) stage-0 clouds (m), already voxelised at ``cfg.voxel_size``.

    Returns:
        (K_0, ..., K_S-1) ints, each in [1, cap].
    """
    cap = cfg.neighbor_limit_cap if cap is None else int(cap)
    if cap < 1:
        raise ConfigError(f"neighbour limit cap must be >= 1, got {cap}")
    radii = cfg.radii()
    counts: list[list[np.ndarray]] = [[] for _ in range(cfg.num_stages)]
    n_clouds = 0
    for cloud in clouds:
        n_clouds += 1
        for i, pts in enumerate(_stage_points(cloud, cfg)):
            counts[i].append(NeighborIndex(pts, "scipy").counts(pts, radii[i]))
    if n_clouds == 0:
        raise InputShapeError("calibrate_neighbor_limits needs at least one cloud")
    limits = []
    for c in counts:
        allc = np.concatenate(c)
        k = int(np.ceil(np.percentile(allc, percentile))) if allc.size else 1
        limits.append(int(min(max(k, 1), cap)))
    return tuple(limits)
