"""Intermodal Dual-MAE (ID-MAE, paper §III-B): training-only, on the matcher's lowest-resolution tokens.

Inputs are the matcher's tokens after the input Linear and positional encoding
(``Matcher.encode``): image tokens f_i1 (T, C) on a (gh, gw) grid and point
tokens f_p1 (N, C) at the last pyramid stage (the coarse nodes).

* ``PointMAE``: the visible point tokens go through a Transformer encoder with
  *local* self-attention (each token attends to its k nearest visible tokens
  in 3-D); masked slots get a learnable mask token; the decoder alternates a
  point cross-attention (every slot -> its k nearest encoded visible tokens)
  and a local self-attention over all slots; a head maps every slot to 3-D.
  ``L_pmae`` = mean over masked nodes of ||P_pred - P||^2 against the node
  coordinates (the coarsest pyramid level, centred), paper eq. (1).
  Masked slots carry no positional encoding (otherwise the answer would be
  in the input); the local neighbourhoods tell them *which* tokens are
  near, and the prediction is an offset from the mean of those visible
  neighbours.
* ``ImageMAE``: the visible image tokens go through an encoder of local
  self-attention on the token grid; masked slots get a learnable mask token
  plus their positional encoding -> f_ic; decoder = one cross-attention with
  bilinear similarity s_ab = f_p^a^T W f_ic^b (queries f_ic, keys = values =
  point tokens, paper eqs. (2)-(3)), then three self-attention blocks -> f_ir.
  Target f_i2 = the same encoder applied to the unmasked tokens, under a
  stop-gradient; ``L_imae`` = mean (f_i2 - f_ir)^2 over all tokens, eq. (4).
  ``cross_modal=False`` (Table IV, F3) drops the cross-attention.

Shapes: batch size 1, tokens are 2-D (T, C) / (N, C).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from m23d.models.transformer import TransformerLayer

__all__ = ["knn_indices", "LocalAttentionLayer", "BilinearCrossAttention", "PointMAE", "ImageMAE", "MAEOutput"]


def knn_indices(queries: torch.Tensor, support: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (Q, min(k, S)) of the k nearest ``support`` rows (S, D) of every query (Q, D), nearest first."""
    k = min(int(k), support.shape[0])
    d = torch.cdist(queries.float(), support.float())
    return torch.topk(d, k, dim=1, largest=False).indices


class LocalAttentionLayer(nn.Module):
    """Post-LN transformer layer whose attention is restricted to given neighbours.

    x = LN(q + Attn(q, memory[idx])); x = LN(x + FFN(x)).
    query (Q, C), memory (S, C), idx (Q, k) int64 into memory -> (Q, C).
    """

    def __init__(self, d_model: int, num_heads: int, ffn_dim: int):
        super().__init__()
        if d_model % num_heads:
            raise ValueError(f"d_model {d_model} is not divisible by num_heads {num_heads}")
        self.h, self.dh = num_heads, d_model // num_heads
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.ffn = nn.Sequential(nn.Linear(d_model, ffn_dim), nn.ReLU(), nn.Linear(ffn_dim, d_model))
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, query: torch.Tensor, memory: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        nq, k = idx.shape
        q = self.q(query).reshape(nq, self.h, self.dh) / math.sqrt(self.dh)
        key, val = self.kv(memory).chunk(2, dim=-1)
        key = key[idx].reshape(nq, k, self.h, self.dh)
        val = val[idx].reshape(nq, k, self.h, self.dh)
        attn = torch.softmax(torch.einsum("qhd,qkhd->qhk", q, key), dim=-1)
        y = torch.einsum("qhk,qkhd->qhd", attn, val).reshape(nq, -1)
        x = self.norm1(query + self.out(y))
        return self.norm2(x + self.ffn(x))


class BilinearCrossAttention(nn.Module):
    """Cross-attention with the paper's bilinear similarity (eqs. 2-3).

    logits[b, a] = f_ic[b]^T W^T f_p[a] / sqrt(C)   (= s_ab / sqrt(C), W learnable C x C)
    f = LN(f_ic + Out(softmax_a(logits) V(f_p)));  f = LN(f + FFN(f)).
    f_ic (T, C), f_p (N, C) -> (T, C). The 1/sqrt(C) only rescales W (stable start).
    """

    def __init__(self, d_model: int, ffn_dim: int):
        super().__init__()
        self.W = nn.Parameter(torch.eye(d_model))
        self.value = nn.Linear(d_model, d_model)
        self.out = nn.Linear(d_model, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.ffn = nn.Sequential(nn.Linear(d_model, ffn_dim), nn.ReLU(), nn.Linear(ffn_dim, d_model))
        self.norm2 = nn.LayerNorm(d_model)

    def similarity(self, f_ic: torch.Tensor, f_p: torch.Tensor) -> torch.Tensor:
        """s_ab = f_p[a]^T W f_ic[b], returned as (T, N) [b, a]."""
        return f_ic @ self.W.t() @ f_p.t()

    def forward(self, f_ic: torch.Tensor, f_p: torch.Tensor) -> torch.Tensor:
        attn = torch.softmax(self.similarity(f_ic, f_p) / math.sqrt(f_ic.shape[1]), dim=-1)
        x = self.norm1(f_ic + self.out(attn @ self.value(f_p)))
        return self.norm2(x + self.ffn(x))


@dataclass
class MAEOutput:
    """loss: scalar; features: (n, C) reconstructed token features (decoder output) for every slot."""

    loss: torch.Tensor
    features: torch.Tensor


class PointMAE(nn.Module):
    """Masked point-token autoencoder with local attention (see the module docstring)."""

    def __init__(self, d_model: int, num_heads: int, ffn_dim: int, encoder_blocks: int, decoder_blocks: int, k: int):
        super().__init__()
        self.k = int(k)
        self.encoder = nn.ModuleList(LocalAttentionLayer(d_model, num_heads, ffn_dim) for _ in range(encoder_blocks))
        self.mask_token = nn.Parameter(torch.randn(d_model) * 0.02)
        self.cross = nn.ModuleList(LocalAttentionLayer(d_model, num_heads, ffn_dim) for _ in range(decoder_blocks))
        self.local_self = nn.ModuleList(LocalAttentionLayer(d_model, num_heads, ffn_dim) for _ in range(decoder_blocks))
        self.head = nn.Sequential(nn.Linear(d_model, d_model), nn.ReLU(), nn.Linear(d_model, 3))

    def forward(self, tokens: torch.Tensor, nodes: torch.Tensor, mask: torch.Tensor) -> MAEOutput:
        """
        Args:
            tokens: (N, C) point tokens f_p1 (after Linear + 3-D PE).
            nodes: (N, 3) node coordinates (m), the coarsest pyramid level (the target).
            mask: (N,) bool, True = masked.

        Returns:
            MAEOutput: loss = mean over masked nodes of the squared 3-D error (m^2);
            features = decoder output (N, C).
        """
        mask = mask.bool()
        vis = ~mask
        n_vis, n_mask = int(vis.sum()), int(mask.sum())
        if n_mask == 0 or n_vis == 0:
            return MAEOutput(tokens.sum() * 0.0, tokens)
        xyz = nodes - nodes.mean(dim=0, keepdim=True)
        vis_xyz = xyz[vis]
        x = tokens[vis]
        idx_vv = knn_indices(vis_xyz, vis_xyz, self.k)
        for layer in self.encoder:
            x = layer(x, x, idx_vv)
        full = torch.empty_like(tokens)
        full[vis] = x
        full[mask] = self.mask_token.to(tokens.dtype)
        idx_av = knn_indices(xyz, vis_xyz, self.k)  # every slot -> its nearest visible tokens
        idx_aa = knn_indices(xyz, xyz, self.k)
        for cross, local in zip(self.cross, self.local_self):
            full = cross(full, x, idx_av)
            full = local(full, full, idx_aa)
        anchor = vis_xyz[idx_av].mean(dim=1)  # (N, 3) mean of the visible neighbours
        pred = anchor + self.head(full)
        loss = ((pred[mask] - xyz[mask]) ** 2).sum(dim=1).mean()
        return MAEOutput(loss, full)


class ImageMAE(nn.Module):
    """Masked image-token autoencoder with cross-modal guided reconstruction (see the module docstring)."""

    def __init__(
        self,
        d_model: int,
        num_heads: int,
        ffn_dim: int,
        encoder_blocks: int,
        decoder_self_blocks: int,
        k: int,
        cross_modal: bool = True,
    ):
        super().__init__()
        self.k = int(k)
        self.encoder = nn.ModuleList(LocalAttentionLayer(d_model, num_heads, ffn_dim) for _ in range(encoder_blocks))
        self.mask_token = nn.Parameter(torch.randn(d_model) * 0.02)
        self.cross = BilinearCrossAttention(d_model, ffn_dim) if cross_modal else None
        self.decoder = nn.ModuleList(TransformerLayer(d_model, num_heads, ffn_dim) for _ in range(decoder_self_blocks))

    @staticmethod
    def grid_coordinates(grid: tuple[int, int], like: torch.Tensor) -> torch.Tensor:
        """(gh*gw, 2) integer (row, col) of the row-major token grid, as ``like``'s dtype/device."""
        gh, gw = int(grid[0]), int(grid[1])
        r, c = torch.meshgrid(torch.arange(gh), torch.arange(gw), indexing="ij")
        return torch.stack([r.reshape(-1), c.reshape(-1)], dim=1).to(like)

    def encode(self, x: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """Local self-attention encoder over tokens x (n, C) at grid coords (n, 2)."""
        idx = knn_indices(coords, coords, self.k)
        for layer in self.encoder:
            x = layer(x, x, idx)
        return x

    def forward(
        self,
        tokens: torch.Tensor,
        pos: torch.Tensor,
        grid: tuple[int, int],
        pcd_tokens: torch.Tensor,
        mask: torch.Tensor,
    ) -> MAEOutput:
        """
        Args:
            tokens: (T, C) image tokens f_i1 (after Linear + 2-D PE), row-major on ``grid``.
            pos: (T, C) the positional encoding that was added to them.
            grid: (gh, gw) with gh * gw = T.
            pcd_tokens: (N, C) point tokens f_p1 (keys/values of the cross-attention).
            mask: (T,) bool, True = masked.

        Returns:
            MAEOutput: loss = mean (f_i2 - f_ir)^2 over all tokens and channels;
            features = f_ir (T, C).
        """
        mask = mask.bool()
        vis = ~mask
        coords = self.grid_coordinates(grid, tokens)
        with torch.no_grad():
            target = self.encode(tokens, coords)  # f_i2, stop-gradient
        f_ic = torch.empty_like(tokens)
        if bool(vis.any()):
            f_ic[vis] = self.encode(tokens[vis], coords[vis])
        f_ic[mask] = self.mask_token.to(tokens.dtype) + pos[mask]
        x = f_ic
        if self.cross is not None:
            x = self.cross(x, pcd_tokens)
        for layer in self.decoder:
            x = layer(x, x)
        return MAEOutput(F.mse_loss(x, target.detach()), x)
