"""Small building blocks shared by the image and point networks."""
from __future__ import annotations

import torch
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
    KPConv/GeoTransformer (statistics over points and the channels of a group).
    """

    def __init__(self, channels: int, max_groups: int):
        super().__init__()
        self.norm = nn.GroupNorm(group_count(channels, max_groups), channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x.transpose(0, 1).unsqueeze(0)).squeeze(0).transpose(0, 1)


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm -> LeakyReLU on point features (N, C_in) -> (N, C_out)."""

    def __init__(self, in_dim: int, out_dim: int, max_groups: int, negative_slope: float, activation: bool = True):
        super().__init__()
        self.linear = nn.Linear(in_dim, out_dim, bias=False)
        self.norm = PointGroupNorm(out_dim, max_groups)
        self.act = nn.LeakyReLU(negative_slope) if activation else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(self.linear(x)))
