"""Circle losses against hand-computed small examples."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from m23d.train.config import TrainConfig
from m23d.train.gt import CoarseGT, FineGT, ImageGeometry, PointGeometry
from m23d.train.losses import coarse_matching_loss, feature_distances, fine_matching_loss, weighted_circle_loss
from m23d_infer.config import get_config


def _softplus(x: float) -> float:
    return math.log1p(math.exp(x))


def _lse(values) -> float:
    return math.log(sum(math.exp(v) for v in values))


def test_weighted_circle_loss_2x2_by_hand():
    d = torch.tensor([[0.5, 1.0], [1.2, 0.3]], dtype=torch.float64)
    pos = torch.tensor([[True, False], [False, True]])
    neg = ~pos
    g, mp, mn, op, on = 10.0, 0.1, 1.4, 0.1, 1.4
    loss = weighted_circle_loss(pos, neg, d, mp, mn, op, on, g)

    # Row 0: positive d=0.5 -> a_p = 0.5-0.1 = 0.4, logit = 10*(0.5-0.1)*0.4 = 1.6; the other entry has logit 0.
    #        negative d=1.0 -> a_n = 1.4-1.0 = 0.4, logit = 10*(1.4-1.0)*0.4 = 1.6; the other entry has logit 0.
    row0 = _softplus(_lse([1.6, 0.0]) + _lse([1.6, 0.0])) / g
    # Row 1: positive d=0.3 -> logit 10*0.2*0.2 = 0.4; negative d=1.2 -> logit 10*0.2*0.2 = 0.4.
    row1 = _softplus(_lse([0.0, 0.4]) + _lse([0.4, 0.0])) / g
    # Columns: col 0 = positive 0.5 (1.6), negative 1.2 (0.4); col 1 = positive 0.3 (0.4), negative 1.0 (1.6).
    col0 = _softplus(_lse([1.6, 0.0]) + _lse([0.0, 0.4])) / g
    col1 = _softplus(_lse([0.0, 0.4]) + _lse([1.6, 0.0])) / g
    expected = ((row0 + row1) / 2 + (col0 + col1) / 2) / 2
    assert loss.item() == pytest.approx(expected, rel=1e-12)


def test_weighted_circle_loss_ignores_anchors_without_both_and_handles_empty():
    d = torch.tensor([[0.5, 1.0], [1.2, 0.3]], dtype=torch.float64, requires_grad=True)
    pos = torch.tensor([[True, False], [False, False]])
    neg = torch.tensor([[False, True], [False, False]])
    loss = weighted_circle_loss(pos, neg, d, 0.1, 1.4, 0.1, 1.4, 10.0)
    # only row 0 is an anchor with both; no column has both (col 0: pos only, col 1: neg only)
    row0 = _softplus(_lse([1.6, 0.0]) + _lse([0.0, 1.6])) / 10.0
    assert loss.item() == pytest.approx(row0, rel=1e-12)
    empty = weighted_circle_loss(torch.zeros(2, 2, dtype=torch.bool), neg, d, 0.1, 1.4, 0.1, 1.4, 10.0)
    assert empty.item() == 0.0 and empty.requires_grad
    empty.backward()  # attached, finite gradient


def test_coarse_loss_by_hand():
    cfg = TrainConfig()
    # unit 2-D descriptors at known angles: distance = sqrt(2 - 2 cos)
    ang_img = [0.0, math.pi / 2]
    ang_pcd = [0.3, math.pi / 2 + 1.2]
    img = torch.tensor([[math.cos(a), math.sin(a)] for a in ang_img], dtype=torch.float64)
    pcd = torch.tensor([[math.cos(a), math.sin(a)] for a in ang_pcd], dtype=torch.float64)
    gt = CoarseGT(
        img_nodes=torch.tensor([0, 1]),
        pcd_nodes=torch.tensor([0, 1]),
        img_overlaps=torch.tensor([0.5, 0.25]),
        pcd_overlaps=torch.tensor([0.4, 0.35]),
    )
    loss = coarse_matching_loss(img, pcd, gt, cfg)

    def dist(a, b):
        return math.sqrt(2 - 2 * math.cos(a - b) + 1e-8)

    # (0,0): min 0.4 > 0.3 -> positive, weight sqrt(0.4); max 0.5 -> not negative.
    # (1,1): min 0.25 -> not positive; max 0.35 -> not negative (ignored). (0,1), (1,0): overlap 0 -> negative.
    g = 40.0
    d00, d01, d10 = dist(ang_img[0], ang_pcd[0]), dist(ang_img[0], ang_pcd[1]), dist(ang_img[1], ang_pcd[0])
    pos_logit = g * (d00 - 0.1) * max(0.0, d00 - 0.1) * math.sqrt(0.4)
    neg01 = g * (1.4 - d01) * max(0.0, 1.4 - d01)
    neg10 = g * (1.4 - d10) * max(0.0, 1.4 - d10)
    # only row 0 and column 0 have both a positive and a negative
    row0 = _softplus(_lse([pos_logit, 0.0]) + _lse([0.0, neg01])) / g
    col0 = _softplus(_lse([pos_logit, 0.0]) + _lse([0.0, neg10])) / g
    assert loss.item() == pytest.approx((row0 + col0) / 2, rel=1e-6)  # overlaps are float32


def _geometry(img_pts, img_uv, pcd_pts, pcd_uv):
    img = ImageGeometry(
        points=torch.tensor(img_pts, dtype=torch.float32),
        valid=torch.ones(len(img_pts), dtype=torch.bool),
        uv=torch.tensor(img_uv, dtype=torch.float32),
        fine_shape=(1, len(img_pts)),
        stride=2,
    )
    pcd = PointGeometry(
        points_cam=torch.tensor(pcd_pts, dtype=torch.float32),
        uv=torch.tensor(pcd_uv, dtype=torch.float32),
        in_front=torch.ones(len(pcd_pts), dtype=torch.bool),
    )
    return img, pcd


def test_fine_loss_by_hand():
    cfg = TrainConfig().resolve(get_config("small"))  # radii 0.0375 m / 8 px, negatives 0.10 m / 12 px
    # pixel i <-> point i coincide; pixel/point 0 and 1 are 1 m and 50 px apart (negatives);
    # pixel/point 2 is 6 cm / 10 px from 0 (neither positive nor negative: ignored)
    img_pts = [[0, 0, 2], [1, 0, 2], [0.06, 0, 2]]
    img_uv = [[10, 10], [60, 10], [20, 10]]
    img, pcd = _geometry(img_pts, img_uv, img_pts, img_uv)
    ang_img = [0.0, 1.0, 0.2]
    ang_pcd = [0.1, 1.3, 0.25]
    img_feats = torch.tensor([[math.cos(a), math.sin(a)] for a in ang_img], dtype=torch.float32)
    img_fine = img_feats.t().reshape(1, 2, 1, 3)
    pcd_fine = torch.tensor([[math.cos(a), math.sin(a)] for a in ang_pcd], dtype=torch.float32)
    pairs = FineGT(pixels=torch.tensor([0, 1, 2]), points=torch.tensor([0, 1, 2]))
    loss = fine_matching_loss(img_fine, pcd_fine, pairs, img, pcd, cfg)

    g = 24.0
    D = [[math.sqrt(2 - 2 * math.cos(a - b) + 1e-8) for b in ang_pcd] for a in ang_img]

    def pos(i):
        return g * (D[i][i] - 0.1) * max(0.0, D[i][i] - 0.1)

    def neg(i, j):
        return g * (1.4 - D[i][j]) * max(0.0, 1.4 - D[i][j])

    # pos = diagonal; neg: (0,1), (1,0), (1,2), (2,1); (0,2), (2,0) ignored (6 cm, 10 px)
    rows = [
        _softplus(_lse([pos(0), 0, 0]) + _lse([0, neg(0, 1), 0])) / g,
        _softplus(_lse([0, pos(1), 0]) + _lse([neg(1, 0), 0, neg(1, 2)])) / g,
        _softplus(_lse([0, 0, pos(2)]) + _lse([0, neg(2, 1), 0])) / g,
    ]
    cols = [
        _softplus(_lse([pos(0), 0, 0]) + _lse([0, neg(1, 0), 0])) / g,
        _softplus(_lse([0, pos(1), 0]) + _lse([neg(0, 1), 0, neg(2, 1)])) / g,
        _softplus(_lse([0, 0, pos(2)]) + _lse([0, neg(1, 2), 0])) / g,
    ]
    expected = (np.mean(rows) + np.mean(cols)) / 2
    assert loss.item() == pytest.approx(expected, rel=1e-5)


def test_feature_distances_range():
    a = torch.nn.functional.normalize(torch.randn(5, 8), dim=1)
    d = feature_distances(a, a)
    assert torch.allclose(torch.diagonal(d), torch.zeros(5), atol=1e-3)
    assert float(d.max()) <= 2.0 + 1e-4
