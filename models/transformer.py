"""Self/cross attention transformer over image tokens and point tokens.

Plain matmul/softmax attention (exports to a handful of ONNX ops that ORT runs
fast). Post-LayerNorm layers, ReLU FFN, no dropout (dropout=0 in the reference
configuration). Batch size is 1, so tokens are 2-D: (T, d_model).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from m23d_infer.config import TransformerConfig


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention with ``num_heads`` heads.

    query (T, D), memory (S, D) -> (T, D).
    """

    def __init__(self, d_model: int, num_heads: int):
        super().__init__()
        if d_model % num_heads:
            raise ValueError(f"d_model {d_model} is not divisible by num_heads {num_heads}")
        self.num_heads, self.head_dim = num_heads, d_model // num_heads
        self.q = nn.Linear(d_model, d_model)
        self.k = nn.Linear(d_model, d_model)
        self.v = nn.Linear(d_model, d_model)
        self.out = nn.Linear(d_model, d_model)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(x.shape[0], self.num_heads, self.head_dim).transpose(0, 1)  # (H, T, dh)

    def forward(self, query: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        q = self._heads(self.q(query) * (1.0 / math.sqrt(self.head_dim)))
        k = self._heads(self.k(memory))
        v = self._heads(self.v(memory))
        attn = torch.softmax(torch.matmul(q, k.transpose(1, 2)), dim=-1)  # (H, T, S)
        y = torch.matmul(attn, v).transpose(0, 1).reshape(query.shape[0], -1)  # (T, D)
        return self.out(y)


class TransformerLayer(nn.Module):
    """x = LN(x + Attn(x, memory)); x = LN(x + FFN(x)). query (T, D), memory (S, D) -> (T, D)."""

    def __init__(self, d_model: int, num_heads: int, ffn_dim: int):
        super().__init__()
        self.attention = MultiHeadAttention(d_model, num_heads)
        self.norm1 = nn.LayerNorm(d_model)
        self.ffn = nn.Sequential(nn.Linear(d_model, ffn_dim), nn.ReLU(), nn.Linear(ffn_dim, d_model))
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, query: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        x = self.norm1(query + self.attention(query, memory))
        return self.norm2(x + self.ffn(x))


class CrossModalBlock(nn.Module):
    """One ``self`` or ``cross`` block with separate layers for the image and the points.

    self:  img = L_img(img, img);   pcd = L_pcd(pcd, pcd)
    cross: img = L_img(img, pcd);   pcd = L_pcd(pcd, img)   (the image is updated first)
    img (T, D), pcd (N, D) -> same shapes.
    """

    def __init__(self, kind: str, d_model: int, num_heads: int, ffn_dim: int):
        super().__init__()
        if kind not in ("self", "cross"):
            raise ValueError(f"unknown transformer block {kind!r}: use 'self' or 'cross'")
        self.kind = kind
        self.img_layer = TransformerLayer(d_model, num_heads, ffn_dim)
        self.pcd_layer = TransformerLayer(d_model, num_heads, ffn_dim)

    def forward(self, img: torch.Tensor, pcd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.kind == "self":
            return self.img_layer(img, img), self.pcd_layer(pcd, pcd)
        img = self.img_layer(img, pcd)
        return img, self.pcd_layer(pcd, img)


class CrossModalTransformer(nn.Module):
    """``cfg.blocks`` in order. img (T, d_model), pcd (N, d_model) -> same shapes."""

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.blocks = nn.ModuleList(
            CrossModalBlock(kind, cfg.d_model, cfg.num_heads, cfg.ffn_dim) for kind in cfg.blocks
        )

    def forward(self, img: torch.Tensor, pcd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for block in self.blocks:
            img, pcd = block(img, pcd)
        return img, pcd
