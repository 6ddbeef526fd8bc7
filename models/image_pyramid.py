"""Image token grid -> multi-level coarse image node descriptors (docs/DESIGN.md §3, "Patches")."""

from __future__ import annotations

import torch
from torch import nn

from m23d_infer.config import ImageBackboneConfig

from .image_backbone import BasicBlock


class ImagePyramid(nn.Module):
    """Token map (1, D, gh, gw) -> (M, D) node descriptors, M = sum_l gh/2^l * gw/2^l.

    Level 0 is the token map itself, level l >= 1 a stride-2 BasicBlock on level
    l-1; each level goes through its own 1x1 conv. Levels are concatenated finest
    first, each row-major (the order of ``graph_io``'s ``img_coarse``).
    Not normalised.
    """

    def __init__(self, dim: int, levels: int, norm_cfg: ImageBackboneConfig):
        super().__init__()
        self.down = nn.ModuleList(BasicBlock(dim, dim, 2, norm_cfg) for _ in range(levels - 1))
        self.heads = nn.ModuleList(nn.Conv2d(dim, dim, 1) for _ in range(levels))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        maps = [tokens]
        for block in self.down:
            maps.append(block(maps[-1]))
        outs = [head(m).flatten(2)[0].transpose(0, 1) for head, m in zip(self.heads, maps)]  # each (h_l*w_l, D)
        return torch.cat(outs, dim=0)
