"""KPFCNN point encoder/decoder (docs/DESIGN.md §3, "Point backbone").

Stage 0 runs on the input (voxelised) points, stage i >= 1 on the voxel
centroids of stage i. Neighbour arrays come from outside the network
(``m23d_infer.preprocess.pyramid``), padded with the support size ("shadow").

Encoder (widths w_i = ``stage_dims[i]``, radius r_i, sigma s_i per stage):
    stage 0:   KPConvBlock(input_dim -> init_dim) + Residual(init_dim -> w_0)
    stage i:   Residual(w_{i-1} -> w_{i-1}, strided, r_{i-1}: subsampling[i-1], max-pool shortcut)
               + Residual(w_{i-1} -> w_i, r_i) + Residual(w_i -> w_i, r_i)
Decoder, i = S-2 .. 0:
    x = Unary(cat(interp(x, upsampling[i]), enc_i) -> decoder_dims[S-2-i]); finally Linear -> fine_dim,
    interp = inverse-squared-distance weights over the ``interp_neighbors`` nearest upsampling neighbours.
"""

from __future__ import annotations

import torch
from torch import nn

from m23d_infer.config import PointBackboneConfig

from .kpconv import KPConv, gather_rows, pad_shadow_features, pad_shadow_points, real_neighbor_mask
from .layers import PointGroupNorm, UnaryBlock

#: Squared distances (m^2) are clamped to at least this before inverting them.
#: (A clamp, not "+ eps": the dynamo exporter's optimizer drops "x + 1e-8" as an add of zero.)
_INTERP_EPS = 1e-8


def max_pool(feats: torch.Tensor, neighbor_indices: torch.Tensor) -> torch.Tensor:
    """Max over neighbours: feats (N, C), indices (M, K) padded with N -> (M, C).

    The shadow row is 0, as in KPConv's reference (padding never beats 0).

    When a gradient is needed, the maximum is taken again as one ``gather`` of the winning rows,
    whose backward is an (N+1, C) scatter; ``amax``'s backward builds an (M, K, C) mask and
    gradient, which made it the costliest backward op of a ``lite`` training step. The values are
    the same; only exact ties differ (``amax`` splits their gradient, this gives it to the first
    neighbour). Without a gradient (inference, export) it is the plain ``amax`` (ONNX ReduceMax).
    """
    padded = pad_shadow_features(feats)
    if not (torch.is_grad_enabled() and padded.requires_grad):
        return gather_rows(padded, neighbor_indices).amax(dim=1)
    with torch.no_grad():
        winner = gather_rows(padded, neighbor_indices).max(dim=1).indices  # (M, C): first maximal neighbour
    return torch.gather(padded, 0, torch.gather(neighbor_indices, 1, winner))


def interpolate(
    feats: torch.Tensor,
    q_points: torch.Tensor,
    s_points: torch.Tensor,
    neighbor_indices: torch.Tensor,
    k: int = 0,
) -> torch.Tensor:
    """Inverse-squared-distance interpolation from a coarse stage to a finer one.

    Args:
        feats: (N, C) features of the support (coarser stage).
        q_points: (M, 3) query points (finer stage), m.
        s_points: (N, 3) support points, m.
        neighbor_indices: (M, K) indices into the support, nearest first, padded with N.
        k: use only the first k neighbours (the k nearest); 0 = all K.
    Returns:
        (M, C): sum_j w_j f_j / sum_j w_j with w_j = 1 / max(|q - p_j|^2, eps), padding weight 0.
    """
    if k > 0:
        neighbor_indices = neighbor_indices[:, :k]
    neighbors = gather_rows(pad_shadow_points(s_points), neighbor_indices)  # (M, K, 3)
    d2 = torch.sum((neighbors - q_points.unsqueeze(1)) ** 2, dim=-1)  # (M, K)
    real = real_neighbor_mask(neighbor_indices, s_points.shape[0])
    weights = torch.where(real, 1.0 / torch.clamp(d2, min=_INTERP_EPS), torch.zeros_like(d2))
    weights = weights / torch.clamp(weights.sum(dim=1, keepdim=True), min=_INTERP_EPS)
    gathered = gather_rows(pad_shadow_features(feats), neighbor_indices)  # (M, K, C)
    return torch.matmul(weights.unsqueeze(1), gathered).squeeze(1)


class KPConvBlock(nn.Module):
    """KPConv -> GroupNorm -> LeakyReLU. Same arguments as :class:`ResidualBlock.forward`."""

    def __init__(self, in_dim: int, out_dim: int, radius: float, sigma: float, layer: int, cfg: PointBackboneConfig):
        super().__init__()
        self.conv = KPConv(in_dim, out_dim, cfg.kernel_size, radius, sigma, cfg.kernel_seed, layer)
        self.norm = PointGroupNorm(out_dim, cfg.max_groups)
        self.act = nn.LeakyReLU(cfg.negative_slope)

    def forward(self, s_feats, q_points, s_points, neighbor_indices):
        return self.act(self.norm(self.conv(s_feats, q_points, s_points, neighbor_indices)))


class ResidualBlock(nn.Module):
    """Bottleneck KPConv residual block (middle width out_dim // 4).

    Unary(in -> mid) -> KPConv(mid -> mid) -> GN -> LReLU -> Unary(mid -> out, no act)
    plus shortcut (max-pool over neighbours when strided; Unary(in -> out, no act)
    when the width changes), then LeakyReLU.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        radius: float,
        sigma: float,
        layer: int,
        cfg: PointBackboneConfig,
        strided: bool = False,
    ):
        super().__init__()
        mid = max(1, out_dim // 4)
        g, slope = cfg.max_groups, cfg.negative_slope
        self.strided = strided
        self.unary1 = UnaryBlock(in_dim, mid, g, slope) if in_dim != mid else nn.Identity()
        self.conv = KPConvBlock(mid, mid, radius, sigma, layer, cfg)
        self.unary2 = UnaryBlock(mid, out_dim, g, slope, activation=False)
        self.shortcut = UnaryBlock(in_dim, out_dim, g, slope, activation=False) if in_dim != out_dim else nn.Identity()
        self.act = nn.LeakyReLU(slope)

    def forward(
        self, s_feats: torch.Tensor, q_points: torch.Tensor, s_points: torch.Tensor, neighbor_indices: torch.Tensor
    ) -> torch.Tensor:
        """s_feats (N, C_in), q_points (M, 3), s_points (N, 3), neighbor_indices (M, K) -> (M, C_out).

        Not strided: queries == support (M == N)."""
        x = self.unary2(self.conv(self.unary1(s_feats), q_points, s_points, neighbor_indices))
        shortcut = max_pool(s_feats, neighbor_indices) if self.strided else s_feats
        return self.act(x + self.shortcut(shortcut))


class PointBackbone(nn.Module):
    """KPFCNN; see the module docstring."""

    def __init__(self, cfg: PointBackboneConfig):
        super().__init__()
        if len(cfg.stage_dims) != cfg.num_stages or len(cfg.decoder_dims) != cfg.num_stages - 1:
            raise ValueError("PointBackboneConfig: need len(stage_dims) == num_stages == len(decoder_dims) + 1")
        self.cfg = cfg
        radii, sigmas, dims = cfg.radii(), cfg.sigmas(), cfg.stage_dims
        layer = iter(range(10**6))  # distinct kernel rotations per KPConv
        self.stem = KPConvBlock(cfg.input_dim, cfg.init_dim, radii[0], sigmas[0], next(layer), cfg)
        self.stem_res = ResidualBlock(cfg.init_dim, dims[0], radii[0], sigmas[0], next(layer), cfg)
        self.down = nn.ModuleList()
        self.enc = nn.ModuleList()
        for i in range(1, cfg.num_stages):
            self.down.append(
                ResidualBlock(dims[i - 1], dims[i - 1], radii[i - 1], sigmas[i - 1], next(layer), cfg, strided=True)
            )
            self.enc.append(
                nn.ModuleList(
                    [
                        ResidualBlock(dims[i - 1], dims[i], radii[i], sigmas[i], next(layer), cfg),
                        ResidualBlock(dims[i], dims[i], radii[i], sigmas[i], next(layer), cfg),
                    ]
                )
            )
        self.dec = nn.ModuleList()
        up_dim = dims[-1]
        for j, out_dim in enumerate(cfg.decoder_dims):
            skip_dim = dims[cfg.num_stages - 2 - j]
            self.dec.append(UnaryBlock(up_dim + skip_dim, out_dim, cfg.max_groups, cfg.negative_slope))
            up_dim = out_dim
        self.fine_out = nn.Linear(up_dim, cfg.fine_dim)

    def forward(
        self,
        points: list[torch.Tensor],
        neighbors: list[torch.Tensor],
        subsampling: list[torch.Tensor],
        upsampling: list[torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """
        Args:
            points: S tensors (N_i, 3), m.
            neighbors: S tensors (N_i, K_i) int64, padded with N_i.
            subsampling: S-1 tensors (N_{i+1}, K_i) int64, stage-(i+1) queries into stage i, padded with N_i.
            upsampling: S-1 tensors (N_i, K_{i+1}) int64, stage-i queries into stage i+1, padded with N_{i+1}.
        Returns:
            coarse (N_{S-1}, stage_dims[-1]) and fine (N_0, fine_dim), not normalised.
        """
        p = points
        x = torch.ones_like(p[0][:, :1]).expand(-1, self.cfg.input_dim)
        x = self.stem(x, p[0], p[0], neighbors[0])
        x = self.stem_res(x, p[0], p[0], neighbors[0])
        skips = [x]
        for i in range(1, self.cfg.num_stages):
            x = self.down[i - 1](x, p[i], p[i - 1], subsampling[i - 1])
            for block in self.enc[i - 1]:
                x = block(x, p[i], p[i], neighbors[i])
            skips.append(x)
        coarse = x
        for j, unary in enumerate(self.dec):
            i = self.cfg.num_stages - 2 - j
            up = interpolate(x, p[i], p[i + 1], upsampling[i], self.cfg.interp_neighbors)
            x = unary(torch.cat([up, skips[i]], dim=1))
        return coarse, self.fine_out(x)
