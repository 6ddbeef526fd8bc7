"""The M23D matcher network (inference part only; MAE/RL live in ``m23d.train``).

Data flow (docs/DESIGN.md §3), batch size 1:

    image (1,1,H,W) --ImageBackbone--> coarse (1,Ci,H/8,W/8) --resize to (gh,gw), Linear, +PE2d--> img tokens (T,D)
                                   \\-> fine (1,Df,H/s,W/s) --L2--> img_fine
    points/neighbours --PointBackbone--> coarse (N_last,Cp) --Linear, +PE3d--> pcd tokens (N_last,D)
                                     \\-> fine (N0,Df) --L2--> pcd_fine
    tokens --CrossModalTransformer--> shared Linear D->Dc --> img: ImagePyramid -> L2 -> img_coarse (M,Dc)
                                                         \\-> pcd: L2 -> pcd_coarse (N_last,Dc)

with (gh, gw) = cfg.token_grid(H, W), T = gh*gw, D = cfg.transformer.d_model,
s = cfg.patches.pixel_stride.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from m23d_infer import graph_io
from m23d_infer.config import ImageBackboneConfig, MatcherConfig
from m23d_infer.errors import InputShapeError

from .image_backbone import ImageBackbone
from .image_pyramid import ImagePyramid
from .point_backbone import PointBackbone
from .positional_encoding import PositionalEncoding, centered, token_coordinates
from .pretrained_encoder import HybridImageEncoder, PretrainedImageEncoder
from .transformer import CrossModalTransformer


@dataclass
class Encoded:
    """Everything before the transformer (what training's MAE/RL parts work on).

    Attributes:
        img_tokens: (T, D) image tokens after the input Linear + 2-D PE (f_i1), T = gh*gw, row-major.
        img_pos: (T, D) the 2-D PE that was added.
        token_grid: (gh, gw).
        pcd_tokens: (N_last, D) last-stage point tokens after the input Linear + 3-D PE (f_p1).
        pcd_pos: (N_last, D) the 3-D PE that was added.
        img_fine: (1, Df, H/s, W/s) L2-normalised over channels.
        pcd_fine: (N0, Df) L2-normalised.
    """

    img_tokens: torch.Tensor
    img_pos: torch.Tensor
    token_grid: tuple
    pcd_tokens: torch.Tensor
    pcd_pos: torch.Tensor
    img_fine: torch.Tensor
    pcd_fine: torch.Tensor


def _exporting() -> bool:
    return torch.jit.is_tracing() or torch.compiler.is_compiling()


class Matcher(nn.Module):
    """Image/point-cloud matcher. ``forward`` is exactly the ONNX graph (see ``m23d_infer.graph_io``)."""

    def __init__(self, cfg: MatcherConfig):
        super().__init__()
        self.cfg = cfg
        t = cfg.transformer
        self.image_backbone = build_image_encoder(cfg.image)
        self.point_backbone = PointBackbone(cfg.points)
        self.img_in_proj = nn.Linear(cfg.image.coarse_dim, t.d_model)
        self.pcd_in_proj = nn.Linear(cfg.points.stage_dims[-1], t.d_model)
        self.img_pe = PositionalEncoding(2, t.pe_frequencies, t.d_model)
        self.pcd_pe = PositionalEncoding(3, t.pe_frequencies, t.d_model)
        self.transformer = CrossModalTransformer(t)
        self.out_proj = nn.Linear(t.d_model, t.coarse_dim)
        self.image_pyramid = ImagePyramid(t.coarse_dim, cfg.patches.image_levels, cfg.image)

    # ------------------------------------------------------------------ parts
    def encode(
        self,
        image: torch.Tensor,
        points: list[torch.Tensor],
        neighbors: list[torch.Tensor],
        subsampling: list[torch.Tensor],
        upsampling: list[torch.Tensor],
    ) -> Encoded:
        """Backbones + token preparation.

        Args:
            image: (1, 1, H, W) float32, grey in [0, 1] minus its mean; H, W multiples of cfg.image_divisor().
            points, neighbors, subsampling, upsampling: the point pyramid (see
                ``PointBackbone.forward`` / ``graph_io``), S, S, S-1, S-1 tensors.
        Returns:
            :class:`Encoded`.
        """
        height, width = image.shape[2], image.shape[3]
        if not _exporting():
            self.cfg.check_image_size(int(height), int(width))
        cell = self.cfg.patches.cell_px
        grid = (height // cell, width // cell)
        coarse_map, fine_map = self.image_backbone(image, fine_stride=self.cfg.patches.pixel_stride)
        coarse_map = F.interpolate(coarse_map, size=grid, mode="bilinear", align_corners=True)
        img_feats = coarse_map.flatten(2)[0].transpose(0, 1)  # (T, Ci)
        img_pos = self.img_pe(token_coordinates(grid[0], grid[1], img_feats))
        img_tokens = self.img_in_proj(img_feats) + img_pos

        pcd_feats, pcd_fine = self.point_backbone(points, neighbors, subsampling, upsampling)
        pcd_pos = self.pcd_pe(centered(points[-1]))
        pcd_tokens = self.pcd_in_proj(pcd_feats) + pcd_pos
        return Encoded(
            img_tokens=img_tokens,
            img_pos=img_pos,
            token_grid=grid,
            pcd_tokens=pcd_tokens,
            pcd_pos=pcd_pos,
            img_fine=F.normalize(fine_map, dim=1),
            pcd_fine=F.normalize(pcd_fine, dim=1),
        )

    def match_tokens(
        self, img_tokens: torch.Tensor, pcd_tokens: torch.Tensor, token_grid: tuple
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Transformer + output projection + image pyramid.

        Args:
            img_tokens: (T, D), T = gh*gw row-major.
            pcd_tokens: (N_last, D).
            token_grid: (gh, gw).
        Returns:
            img_coarse (M, Dc) L2-normalised (levels finest first, row-major), pcd_coarse (N_last, Dc) L2-normalised.
        """
        img, pcd = self.transformer(img_tokens, pcd_tokens)
        img, pcd = self.out_proj(img), self.out_proj(pcd)
        img_map = img.transpose(0, 1).reshape(1, img.shape[1], token_grid[0], token_grid[1])
        img_coarse = self.image_pyramid(img_map)
        return F.normalize(img_coarse, dim=1), F.normalize(pcd, dim=1)

    # ------------------------------------------------------------------ graph
    def split_inputs(self, inputs: tuple[torch.Tensor, ...]) -> tuple[list, list, list, list]:
        """Positional graph inputs after ``image`` -> (points, neighbors, subsampling, upsampling) lists."""
        s = self.cfg.points.num_stages
        expected = len(graph_io.input_names(s)) - 1
        if len(inputs) != expected:
            raise InputShapeError(
                f"Matcher.forward takes the image and {expected} point-pyramid tensors "
                f"(order: graph_io.input_names({s})), got {len(inputs)}"
            )
        inputs = list(inputs)
        return inputs[:s], inputs[s : 2 * s], inputs[2 * s : 3 * s - 1], inputs[3 * s - 1 :]

    def forward(self, image: torch.Tensor, *pyramid: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The inference graph.

        Args (positional, order of ``graph_io.input_names``):
            image (1, 1, H, W), points_i (N_i, 3), neighbors_i (N_i, K_i),
            subsampling_i (N_{i+1}, K_i), upsampling_i (N_i, K_{i+1}).
        Returns:
            img_coarse (M, Dc), img_fine (1, Df, H/s, W/s), pcd_coarse (N_last, Dc), pcd_fine (N0, Df),
            all L2-normalised over the channel axis.
        """
        enc = self.encode(image, *self.split_inputs(pyramid))
        img_coarse, pcd_coarse = self.match_tokens(enc.img_tokens, enc.pcd_tokens, enc.token_grid)
        return img_coarse, enc.img_fine, pcd_coarse, enc.pcd_fine


def build_image_encoder(cfg: ImageBackboneConfig) -> nn.Module:
    """The image encoder ``cfg.encoder`` names (same interface: image -> coarse map, fine map)."""
    if cfg.encoder == "resnet_fpn":
        return ImageBackbone(cfg)
    if cfg.encoder == "resnet_fpn+xfeat":
        return HybridImageEncoder(cfg)
    return PretrainedImageEncoder(cfg)


def build_matcher(cfg: MatcherConfig, pretrained: bool = False) -> Matcher:
    """A randomly initialised matcher for ``cfg`` (eval mode is up to the caller).

    ``pretrained``: load a pretrained image encoder's weights from its wheel (a fresh training run);
    a matcher about to receive a checkpoint's ``state_dict`` needs no wheel.
    """
    matcher = Matcher(cfg)
    if pretrained and hasattr(matcher.image_backbone, "load_pretrained"):
        matcher.image_backbone.load_pretrained()
    return matcher
