"""Matching losses: the weighted circle loss of 2D3D-MATR / GeoTransformer (paper eq. for L_i).

For an anchor i with positives P_i and negatives N_i (feature distances d):

    L_i = 1/g * log[1 + sum_P exp(g * a_p * (d - m_p)) * sum_N exp(g * a_n * (m_n - d))]
    a_p = max(0, d - o_p) * w_p   (w_p: optional positive weight, e.g. sqrt(overlap))
    a_n = max(0, o_n - d)         (a_p, a_n are detached)

with log-scale g, margins m_p / m_n and optima o_p / o_n. The loss is taken for
row anchors and column anchors of the (M, N) distance matrix (anchors with at
least one positive and one negative only) and the two means are averaged.

Feature distances are Euclidean, ``sqrt(2 - 2 cos)`` of L2-normalised
descriptors, in [0, 2].
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from m23d.train.config import TrainConfig
from m23d.train.gt import CoarseGT, FineGT, ImageGeometry, PointGeometry
from m23d_infer.errors import ConfigError

__all__ = [
    "weighted_circle_loss",
    "feature_distances",
    "coarse_matching_loss",
    "fine_matching_loss",
    "sample_fine_pairs",
]


def weighted_circle_loss(
    pos_masks: torch.Tensor,
    neg_masks: torch.Tensor,
    feat_dists: torch.Tensor,
    pos_margin: float,
    neg_margin: float,
    pos_optimal: float,
    neg_optimal: float,
    log_scale: float,
    pos_scales: torch.Tensor | None = None,
    neg_scales: torch.Tensor | None = None,
) -> torch.Tensor:
    """Weighted circle loss over an (M, N) distance matrix (see the module docstring).

    Args:
        pos_masks, neg_masks: (M, N) bool.
        feat_dists: (M, N) feature distances.
        pos_scales, neg_scales: optional (M, N) weights of the positive / negative pairs.

    Returns:
        Scalar. Zero (still attached to ``feat_dists``) when no anchor has both a
        positive and a negative.
    """
    pos_masks, neg_masks = pos_masks.bool(), neg_masks.bool()
    row_masks = (pos_masks.sum(-1) > 0) & (neg_masks.sum(-1) > 0)
    col_masks = (pos_masks.sum(-2) > 0) & (neg_masks.sum(-2) > 0)

    big = 1e5
    pos_w = torch.clamp(feat_dists - big * (~pos_masks).float() - pos_optimal, min=0.0)
    if pos_scales is not None:
        pos_w = pos_w * pos_scales
    pos_w = pos_w.detach()
    neg_w = torch.clamp(neg_optimal - (feat_dists + big * (~neg_masks).float()), min=0.0)
    if neg_scales is not None:
        neg_w = neg_w * neg_scales
    neg_w = neg_w.detach()

    pos_logits = log_scale * (feat_dists - pos_margin) * pos_w
    neg_logits = log_scale * (neg_margin - feat_dists) * neg_w
    # Entries outside the masks have weight 0 -> logit 0 -> exp = 1, exactly as the
    # reference implementation (their effect is a constant inside the log).
    loss_row = F.softplus(torch.logsumexp(pos_logits, -1) + torch.logsumexp(neg_logits, -1)) / log_scale
    loss_col = F.softplus(torch.logsumexp(pos_logits, -2) + torch.logsumexp(neg_logits, -2)) / log_scale

    terms = []
    if bool(row_masks.any()):
        terms.append(loss_row[row_masks].mean())
    if bool(col_masks.any()):
        terms.append(loss_col[col_masks].mean())
    if not terms:
        return feat_dists.sum() * 0.0
    return sum(terms) / len(terms)


def feature_distances(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Euclidean distances (M, N) between L2-normalised rows a (M, D) and b (N, D)."""
    return torch.sqrt(torch.clamp(2.0 - 2.0 * (a @ b.t()), min=0.0) + eps)


def coarse_matching_loss(
    img_coarse: torch.Tensor, pcd_coarse: torch.Tensor, gt: CoarseGT, cfg: TrainConfig
) -> torch.Tensor:
    """Coarse circle loss over all (image node, point node) pairs.

    Positives: min(img, pcd) overlap > ``coarse_positive_overlap``, weighted by
    sqrt(min overlap); negatives: max(img, pcd) overlap < ``coarse_negative_overlap``
    (pairs absent from ``gt`` have overlap 0).

    Args:
        img_coarse: (M, D) L2-normalised image node descriptors.
        pcd_coarse: (N, D) L2-normalised point node descriptors.
        gt: overlapping node pairs.
    """
    dists = feature_distances(img_coarse, pcd_coarse)
    dev = dists.device
    i, j = gt.img_nodes.to(dev), gt.pcd_nodes.to(dev)
    io, po = gt.img_overlaps.to(dev, dists.dtype), gt.pcd_overlaps.to(dev, dists.dtype)
    min_ov = torch.zeros_like(dists)
    max_ov = torch.zeros_like(dists)
    min_ov[i, j] = torch.minimum(io, po)
    max_ov[i, j] = torch.maximum(io, po)
    pos = min_ov > cfg.coarse_positive_overlap
    neg = max_ov < cfg.coarse_negative_overlap
    scales = torch.sqrt(min_ov * pos.float())
    return weighted_circle_loss(
        pos,
        neg,
        dists,
        cfg.coarse_positive_margin,
        cfg.coarse_negative_margin,
        cfg.coarse_positive_optimal,
        cfg.coarse_negative_optimal,
        cfg.coarse_log_scale,
        pos_scales=scales,
    )


def sample_fine_pairs(gt: FineGT, max_pairs: int, generator: torch.Generator | None = None) -> FineGT:
    """At most ``max_pairs`` GT pairs drawn without replacement (all of them when fewer)."""
    n = len(gt)
    if n <= max_pairs:
        return gt
    sel = torch.randperm(n, generator=generator)[:max_pairs]
    return FineGT(gt.pixels[sel], gt.points[sel])


def fine_matching_loss(
    img_fine: torch.Tensor,
    pcd_fine: torch.Tensor,
    pairs: FineGT,
    img: ImageGeometry,
    pcd: PointGeometry,
    cfg: TrainConfig,
) -> torch.Tensor:
    """Fine circle loss between the pixels and points of (already sampled) GT pairs.

    Among the sampled pixels (rows) and points (columns): positive when the 3-D
    distance (back-projected pixel vs. camera-frame point) < ``gt_radius_3d``
    AND the 2-D distance (pixel vs. projection) < ``gt_radius_2d``; negative
    when 3-D > ``fine_negative_radius_3d`` OR 2-D > ``fine_negative_radius_2d``.

    Args:
        img_fine: (1, Df, Hs, Ws) L2-normalised fine image map.
        pcd_fine: (N0, Df) L2-normalised fine point descriptors.
        pairs: GT pairs (see ``sample_fine_pairs``).
        img, pcd: the pair's geometry (``m23d.train.gt``).
    """
    if cfg.gt_radius_3d is None or cfg.fine_negative_radius_3d is None:
        raise ConfigError("the fine loss needs resolved GT radii: pass TrainConfig.resolve(matcher_config)")
    if len(pairs) == 0:
        return img_fine.sum() * 0.0 + pcd_fine.sum() * 0.0
    dev = pcd_fine.device
    pix, pts = pairs.pixels.to(dev), pairs.points.to(dev)
    d = img_fine.shape[1]
    img_feats = img_fine.reshape(d, -1).t()[pix]  # (G, Df)
    pcd_feats = pcd_fine[pts]  # (G, Df)
    ip, iu = img.points.to(dev)[pix], img.uv.to(dev)[pix]
    pp, pu = pcd.points_cam.to(dev)[pts], pcd.uv.to(dev)[pts]
    d3 = torch.cdist(ip, pp)
    d2 = torch.cdist(iu, pu)
    pos = (d3 < cfg.gt_radius_3d) & (d2 < cfg.gt_radius_2d)
    neg = (d3 > cfg.fine_negative_radius_3d) | (d2 > cfg.fine_negative_radius_2d)
    dists = feature_distances(img_feats, pcd_feats)
    return weighted_circle_loss(
        pos,
        neg,
        dists,
        cfg.fine_positive_margin,
        cfg.fine_negative_margin,
        cfg.fine_positive_optimal,
        cfg.fine_negative_optimal,
        cfg.fine_log_scale,
    )
