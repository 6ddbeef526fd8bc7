"""ResNet + FPN image encoder (docs/DESIGN.md §3, "Image backbone").

GroupNorm (groups = min(max_groups, channels // min_group_channels)) and
LeakyReLU everywhere. Encoder: 7x7 stride-2 stem, then ``blocks_per_stage``
BasicBlocks at 1/2, 1/4, 1/8 (the first block of every stage after the first
is strided). Decoder (FPN, LoFTR style): 1x1 laterals, bilinear x2 upsampling
with ``align_corners=True``, 3x3 convs, up to 1/2; a last bilinear x2 and a
3x3 conv give the full-resolution fine map.

Shapes for an input of (1, 1, H, W), H and W multiples of 8:
    coarse  (1, coarse_dim, H/8, W/8)
    fine    (1, fine_dim, H/s, W/s)   s = ``fine_stride`` (1 = full resolution)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from m23d_infer.config import ImageBackboneConfig

from .layers import group_count


def _norm(channels: int, cfg: ImageBackboneConfig) -> nn.GroupNorm:
    return nn.GroupNorm(group_count(channels, cfg.max_groups, cfg.min_group_channels), channels)


def _up2(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)


class ConvBlock(nn.Module):
    """Conv2d (no bias) -> GroupNorm -> LeakyReLU. (1, C_in, H, W) -> (1, C_out, H/stride, W/stride)."""

    def __init__(self, in_dim: int, out_dim: int, kernel_size: int, stride: int, cfg: ImageBackboneConfig):
        super().__init__()
        self.conv = nn.Conv2d(in_dim, out_dim, kernel_size, stride, padding=kernel_size // 2, bias=False)
        self.norm = _norm(out_dim, cfg)
        self.act = nn.LeakyReLU(cfg.negative_slope)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(self.conv(x)))


class BasicBlock(nn.Module):
    """ResNet BasicBlock: 3x3(stride)-GN-LReLU-3x3-GN + shortcut, then LReLU.

    The shortcut is a 1x1 conv + GN when the width or the stride changes.
    (1, C_in, H, W) -> (1, C_out, ceil(H/stride), ceil(W/stride)).
    """

    def __init__(self, in_dim: int, out_dim: int, stride: int, cfg: ImageBackboneConfig):
        super().__init__()
        self.conv1 = nn.Conv2d(in_dim, out_dim, 3, stride, padding=1, bias=False)
        self.norm1 = _norm(out_dim, cfg)
        self.conv2 = nn.Conv2d(out_dim, out_dim, 3, 1, padding=1, bias=False)
        self.norm2 = _norm(out_dim, cfg)
        self.act = nn.LeakyReLU(cfg.negative_slope)
        if stride != 1 or in_dim != out_dim:
            self.shortcut = nn.Sequential(nn.Conv2d(in_dim, out_dim, 1, stride, bias=False), _norm(out_dim, cfg))
        else:
            self.shortcut = nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.act(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return self.act(y + self.shortcut(x))


class FPNLevel(nn.Module):
    """One top-down FPN step: lateral(skip) + up2(reduce(top)) -> 3x3-GN-LReLU-3x3.

    ``reduce`` (1x1) is applied before upsampling; a 1x1 conv commutes with
    bilinear interpolation, so this equals reducing after it, at 1/4 the cost.
    skip (1, C_skip, 2h, 2w), top (1, C_top, h, w) -> (1, C_skip, 2h, 2w).
    """

    def __init__(self, skip_dim: int, top_dim: int, cfg: ImageBackboneConfig):
        super().__init__()
        self.lateral = nn.Conv2d(skip_dim, skip_dim, 1)
        self.reduce = nn.Conv2d(top_dim, skip_dim, 1, bias=False)
        self.smooth = nn.Sequential(
            ConvBlock(skip_dim, skip_dim, 3, 1, cfg), nn.Conv2d(skip_dim, skip_dim, 3, padding=1)
        )

    def forward(self, skip: torch.Tensor, top: torch.Tensor) -> torch.Tensor:
        return self.smooth(self.lateral(skip) + _up2(self.reduce(top)))


class ImageBackbone(nn.Module):
    """ResNet encoder + FPN decoder; see the module docstring for shapes."""

    def __init__(self, cfg: ImageBackboneConfig, input_dim: int = 1):
        super().__init__()
        self.cfg = cfg
        self.stem = ConvBlock(input_dim, cfg.stem_dim, 7, 2, cfg)
        stages = []
        in_dim = cfg.stem_dim
        for i, dim in enumerate(cfg.stage_dims):
            blocks = [
                BasicBlock(in_dim if b == 0 else dim, dim, 2 if (i > 0 and b == 0) else 1, cfg)
                for b in range(cfg.blocks_per_stage)
            ]
            stages.append(nn.Sequential(*blocks))
            in_dim = dim
        self.stages = nn.ModuleList(stages)
        dims = cfg.stage_dims
        self.coarse_out = nn.Conv2d(dims[-1], cfg.coarse_dim, 1)
        # Top-down levels, coarse to fine: level j merges stage (S-2-j) with the level above.
        tops = [cfg.coarse_dim] + list(dims[::-1][1:-1])
        self.fpn = nn.ModuleList(FPNLevel(skip, top, cfg) for skip, top in zip(dims[::-1][1:], tops))
        self.fine_out = nn.Conv2d(dims[0], cfg.fine_dim, 3, padding=1)

    def forward(self, image: torch.Tensor, fine_stride: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """image (1, C_in, H, W) -> coarse (1, coarse_dim, H/8, W/8), fine (1, fine_dim, H/s, W/s).

        ``fine_stride`` s evaluates the last 3x3 conv at every s-th pixel only:
        identical to ``full_res_fine[..., ::s, ::s]`` without computing the rest.
        """
        x = self.stem(image)
        skips = []
        for stage in self.stages:
            x = stage(x)
            skips.append(x)
        coarse = self.coarse_out(skips[-1])
        y = coarse
        for level, skip in zip(self.fpn, skips[::-1][1:]):
            y = level(skip, y)
        y = _up2(y)
        fine = F.conv2d(y, self.fine_out.weight, self.fine_out.bias, stride=fine_stride, padding=1)
        return coarse, fine
