"""Fourier positional encodings of image token coordinates and point node coordinates."""

from __future__ import annotations

import torch
from torch import nn


class FourierEmbedding(nn.Module):
    """x (..., D) -> (..., D * (2L + 1)): [sin(2^l x), cos(2^l x) for l < L] per coordinate, then x itself.

    Layout of the last axis: for each input coordinate d, L sines then L cosines
    (D * 2L values), followed by the D raw coordinates.
    """

    def __init__(self, num_frequencies: int):
        super().__init__()
        self.num_frequencies = num_frequencies
        self.register_buffer("frequencies", 2.0 ** torch.arange(num_frequencies, dtype=torch.float32), persistent=False)

    def output_dim(self, input_dim: int) -> int:
        return input_dim * (2 * self.num_frequencies + 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        angles = x.unsqueeze(-1) * self.frequencies  # (..., D, L)
        emb = torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)  # (..., D, 2L)
        return torch.cat([emb.flatten(-2), x], dim=-1)


class PositionalEncoding(nn.Module):
    """Fourier embedding followed by Linear -> d_model. (T, D) -> (T, d_model)."""

    def __init__(self, input_dim: int, num_frequencies: int, d_model: int):
        super().__init__()
        self.embed = FourierEmbedding(num_frequencies)
        self.proj = nn.Linear(self.embed.output_dim(input_dim), d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.embed(x))


def _axis_coords(n, like: torch.Tensor) -> torch.Tensor:
    """n values spread evenly over [-1, 1] (n may be a traced size). -> (n,)"""
    idx = torch.arange(n, dtype=like.dtype, device=like.device)
    return idx / torch.clamp(idx[-1:], min=1.0) * 2.0 - 1.0


def token_coordinates(height, width, like: torch.Tensor) -> torch.Tensor:
    """Normalised (row, col) of a height x width token grid, row-major: (height*width, 2) in [-1, 1].

    Row 0 / col 0 map to -1, the last row / col to +1 (as kornia's
    ``create_meshgrid(normalized_coordinates=True)``). ``like`` gives dtype/device.
    """
    rows = _axis_coords(height, like)
    cols = _axis_coords(width, like)
    grid = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1)  # (h, w, 2)
    return grid.reshape(-1, 2)


def centered(points: torch.Tensor) -> torch.Tensor:
    """(N, 3) -> (N, 3): node coordinates minus their mean (m)."""
    return points - points.mean(dim=0, keepdim=True)
