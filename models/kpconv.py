"""KPConv (rigid kernel points) with shadow-padded gathers.

Neighbour index arrays are padded with ``len(support)`` (the "shadow" point,
see docs/DESIGN.md §3). Inside the graph a shadow row is appended to the support
points (at 1e6 m, so every kernel influence on it is 0) and to the support
features (0), so every index, padding included, is in range for ONNX Gather.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch import nn

#: Coordinate of the shadow point (m); far enough that max(0, 1 - d/sigma) == 0.
SHADOW_COORD = 1e6


def pad_shadow_points(points: torch.Tensor) -> torch.Tensor:
    """(N, 3) -> (N+1, 3): append the shadow point at SHADOW_COORD."""
    return torch.cat([points, torch.full_like(points[:1], SHADOW_COORD)], dim=0)


def pad_shadow_features(feats: torch.Tensor) -> torch.Tensor:
    """(N, C) -> (N+1, C): append a zero feature row for the shadow point."""
    return torch.cat([feats, torch.zeros_like(feats[:1])], dim=0)


def gather_rows(table: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """table (N, C), indices (M, K) -> (M, K, C) = table[indices] (one flat index_select: ONNX Gather)."""
    return torch.index_select(table, 0, indices.reshape(-1)).reshape(indices.shape[0], indices.shape[1], -1)


def real_neighbor_mask(neighbor_indices: torch.Tensor, num_support: torch.Tensor | int) -> torch.Tensor:
    """(M, K) indices -> (M, K) bool, True where the index is a real support point (< N)."""
    return neighbor_indices < num_support


def _rotation_from_rng(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random 3x3 rotation (QR of a Gaussian matrix, sign-fixed)."""
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


@functools.lru_cache(maxsize=8)
def _optimized_layout(num_points: int, seed: int, restarts: int = 8, iterations: int = 2000) -> np.ndarray:
    """Repulsion-optimised kernel layout in the unit ball, one point fixed at the centre.

    As KPConv's ``kernel_point_optimization_debug`` (fixed='center'): points
    repel each other with a 1/d^2 force and are pulled to the centre by a
    linear force; the best of ``restarts`` random starts (lowest energy) is
    kept and rescaled so the mean radius of the non-centre points is 0.66.
    Deterministic in ``seed``. Returns (num_points, 3) float64.
    """
    rng = np.random.default_rng(seed)
    best, best_energy = None, math.inf
    for _ in range(restarts):
        pts = rng.uniform(-1.0, 1.0, size=(4 * num_points, 3))
        d2 = (pts**2).sum(1)
        pts = pts[(d2 < 0.5) & (d2 > 0.1)][:num_points]
        while len(pts) < num_points:  # extremely unlikely; keep it total
            pts = np.vstack([pts, rng.uniform(-0.5, 0.5, size=(1, 3))])
        pts[0] = 0.0
        step = 1e-2
        for _ in range(iterations):
            diff = pts[:, None, :] - pts[None, :, :]
            dist2 = (diff**2).sum(-1)
            grads = (diff / (dist2[..., None] ** 1.5 + 1e-6)).sum(1)
            grads = grads - 10.0 * pts  # descend: repulsion pushes out, attraction pulls in
            norms = np.linalg.norm(grads, axis=1)
            moves = np.minimum(step * norms, 0.05)
            moves[0] = 0.0
            pts = pts + (moves / (norms + 1e-6))[:, None] * grads
            step *= 0.9995
        diff = pts[:, None, :] - pts[None, :, :]
        dist = np.sqrt((diff**2).sum(-1)) + np.eye(num_points)
        energy = (1.0 / dist).sum() - num_points + 5.0 * (pts**2).sum()
        if energy < best_energy:
            best, best_energy = pts, energy
    radii = np.linalg.norm(best[1:], axis=1)
    return best * (0.66 / radii.mean())


def kernel_points(num_points: int, radius: float, seed: int, index: int = 0) -> np.ndarray:
    """Kernel points (num_points, 3) float32 in metres: point 0 at the centre, the
    rest a repulsion-optimised layout scaled to ``radius`` (mean radius 0.66 r),
    randomly rotated. The layout depends on ``seed`` only (computed once per
    process); the rotation on ``(seed, index)``, so every layer gets its own."""
    layout = _optimized_layout(num_points, seed)
    rotation = _rotation_from_rng(np.random.default_rng([seed, index]))
    return (radius * layout @ rotation).astype(np.float32)


class KPConv(nn.Module):
    """Rigid kernel-point convolution.

    out[q] = (1 / n_q) * sum_k sum_j h(|p_j - q - x_k|) f_j W_k,   h(d) = max(0, 1 - d / sigma),
    j over the real neighbours of q (n_q of them, at least 1), k over kernel points x_k.

    Args:
        in_dim, out_dim: feature widths; the weight is (kernel_size, in_dim, out_dim).
        kernel_size: number of kernel points (one at the centre).
        radius: kernel extent (m); the layout is scaled to it.
        sigma: influence distance (m).
        seed, index: seed of the kernel layout and index of this layer (its rotation);
            the result is the ``kernel_points`` buffer, saved with the weights.

    There is no bias: every KPConv here is followed by a GroupNorm.
    """

    def __init__(
        self, in_dim: int, out_dim: int, kernel_size: int, radius: float, sigma: float, seed: int, index: int = 0
    ):
        super().__init__()
        self.in_dim, self.out_dim, self.kernel_size = in_dim, out_dim, kernel_size
        self.radius, self.sigma = radius, sigma
        self.weight = nn.Parameter(torch.empty(kernel_size, in_dim, out_dim))
        nn.init.kaiming_uniform_(self.weight.view(kernel_size * in_dim, out_dim).T, a=math.sqrt(5))
        self.register_buffer("kernel_points", torch.from_numpy(kernel_points(kernel_size, radius, seed, index)))

    def forward(
        self, s_feats: torch.Tensor, q_points: torch.Tensor, s_points: torch.Tensor, neighbor_indices: torch.Tensor
    ) -> torch.Tensor:
        """
        Args:
            s_feats: (N, C_in) support features.
            q_points: (M, 3) query points (m).
            s_points: (N, 3) support points (m).
            neighbor_indices: (M, K) int64 indices into the support, padded with N.
        Returns:
            (M, C_out) features at the queries.
        """
        neighbors = gather_rows(pad_shadow_points(s_points), neighbor_indices) - q_points.unsqueeze(1)  # (M, K, 3)
        # |n - x|^2 = |n|^2 - 2 n.x + |x|^2 as one (M*K, 5) x (5, P) product of augmented
        # coordinates instead of an (M, K, P, 3) difference tensor (that broadcast Sub took a
        # third of ORT's time). Float32 cancellation: a neighbour within ~1e-3 r of a kernel
        # point gets an influence off by < 5e-4 (sqrt amplifies rounding near d = 0); the
        # centre kernel point on the query itself is exact; the shadow stays far beyond sigma.
        kp = self.kernel_points
        ones = torch.ones_like(neighbors[..., :1])
        n_aug = torch.cat([neighbors, (neighbors * neighbors).sum(-1, keepdim=True), ones], -1)  # (M, K, 5)
        k_aug = torch.cat([-2.0 * kp, torch.ones_like(kp[:, :1]), (kp * kp).sum(-1, keepdim=True)], -1)  # (P, 5)
        sq = torch.matmul(k_aug, n_aug.transpose(1, 2))  # (M, P, K)
        # influence = max(0, 1 - d / sigma), in place: d depends on inputs and buffers only (no gradient)
        influence = sq.clamp_(min=0.0).sqrt_().mul_(-1.0 / self.sigma).add_(1.0).clamp_(min=0.0)
        feats = gather_rows(pad_shadow_features(s_feats), neighbor_indices)  # (M, K, C_in)
        weighted = torch.matmul(influence, feats)  # (M, P, C_in)
        out = torch.matmul(weighted.reshape(weighted.shape[0], -1), self.weight.reshape(-1, self.out_dim))  # (M, C_out)
        count = real_neighbor_mask(neighbor_indices, s_points.shape[0]).sum(dim=1, keepdim=True)
        return out / torch.clamp(count, min=1).to(out.dtype)

    def extra_repr(self) -> str:
        return (
            f"{self.in_dim}, {self.out_dim}, kernel_size={self.kernel_size}, "
            f"radius={self.radius:.4g}, sigma={self.sigma:.4g}"
        )
