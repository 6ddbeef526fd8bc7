"""Small building blocks shared by the image and point networks."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def group_count(channels: int, max_groups: int, min_group_channels: int = 1) -> int:
    """Number of GroupNorm groups for ``channels``.

    ``min(max_groups, channels // min_group_channels)``, lowered to the nearest
    divisor of ``channels`` (GroupNorm needs equal groups) and at least 1.
    """
    bound = max(1, min(max_groups, channels // max(1, min_group_channels)))
    for groups in range(bound, 0, -1):
        if channels % groups == 0:
            return groups
    return 1  # unreachable: 1 divides everything


class PointGroupNorm(nn.Module):
    """GroupNorm over the channels of a point feature matrix.

    Input/output: (N, C). All N points form one "image" of C channels, as in
    KPConv/GeoTransformer: the statistics of a group run over all points and
    the group's channels. (Computing it in the (N, C) layout with column
    reductions was 8 % faster in eager but 12 % slower in ONNX Runtime than
    this transposed GroupNorm, which ORT runs as InstanceNormalization.)
    """

    def __init__(self, channels: int, max_groups: int, eps: float = 1e-5):
        super().__init__()
        self.num_groups = group_count(channels, max_groups)
        self.num_channels, self.eps = channels, eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.group_norm(x.transpose(0, 1).unsqueeze(0), self.num_groups, self.weight, self.bias, self.eps)
        return y.squeeze(0).transpose(0, 1)

    def extra_repr(self) -> str:
        return f"{self.num_groups}, {self.num_channels}, eps={self.eps}"


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm -> LeakyReLU on point features (N, C_in) -> (N, C_out)."""

    def __init__(self, in_dim: int, out_dim: int, max_groups: int, negative_slope: float, activation: bool = True):
        super().__init__()
        self.linear = nn.Linear(in_dim, out_dim, bias=False)
        self.norm = PointGroupNorm(out_dim, max_groups)
        self.act = nn.LeakyReLU(negative_slope) if activation else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(self.linear(x)))
