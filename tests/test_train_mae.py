"""ID-MAE modules: shapes, masking semantics, and losses that fall when overfitting one tiny input."""

from __future__ import annotations

import torch

from m23d.train.mae import BilinearCrossAttention, ImageMAE, LocalAttentionLayer, PointMAE, knn_indices


def test_knn_and_local_attention_shapes():
    x = torch.randn(30, 3)
    idx = knn_indices(x, x, 5)
    assert idx.shape == (30, 5) and torch.equal(idx[:, 0], torch.arange(30))  # self is nearest
    assert knn_indices(x, x[:3], 5).shape == (30, 3)  # k clipped to the support size
    layer = LocalAttentionLayer(16, 2, 32)
    f = torch.randn(30, 16)
    assert layer(f, f, idx).shape == (30, 16)


def test_local_attention_only_sees_its_neighbours():
    torch.manual_seed(0)
    layer = LocalAttentionLayer(8, 2, 16)
    mem = torch.randn(10, 8)
    q = torch.randn(4, 8)
    idx = torch.tensor([[0, 1], [2, 3], [0, 1], [4, 5]])
    out = layer(q, mem, idx)
    mem2 = mem.clone()
    mem2[6:] += 10.0  # rows nobody attends to
    assert torch.allclose(out, layer(q, mem2, idx))


def test_bilinear_similarity_is_fp_W_fi():
    att = BilinearCrossAttention(4, 8)
    with torch.no_grad():
        att.W.copy_(torch.randn(4, 4))
    f_ic, f_p = torch.randn(3, 4), torch.randn(5, 4)
    s = att.similarity(f_ic, f_p)
    assert torch.allclose(s[1, 2], f_p[2] @ att.W @ f_ic[1], atol=1e-5)


def test_point_mae_overfits_one_input():
    torch.manual_seed(0)
    n, d = 40, 16
    tokens = torch.randn(n, d)
    nodes = torch.rand(n, 3) * 2.0
    mask = torch.zeros(n, dtype=torch.bool)
    mask[::5] = True
    mae = PointMAE(d, 2, 32, encoder_blocks=1, decoder_blocks=1, k=6)
    opt = torch.optim.Adam(mae.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):
        out = mae(tokens, nodes, mask)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(out.loss.item())
    assert out.features.shape == (n, d)
    assert losses[-1] < 0.3 * losses[0]
    # nothing masked -> zero loss, still differentiable
    z = mae(tokens.requires_grad_(), nodes, torch.zeros(n, dtype=torch.bool))
    assert z.loss.item() == 0.0 and z.loss.requires_grad


def test_point_mae_masked_slots_do_not_see_their_own_token():
    torch.manual_seed(1)
    n, d = 20, 8
    mae = PointMAE(d, 2, 16, 1, 1, k=4)
    tokens, nodes = torch.randn(n, d), torch.rand(n, 3)
    mask = torch.zeros(n, dtype=torch.bool)
    mask[3] = True
    a = mae(tokens, nodes, mask)
    t2 = tokens.clone()
    t2[3] += 100.0  # the masked token's content must not matter
    b = mae(t2, nodes, mask)
    assert torch.allclose(a.loss, b.loss) and torch.allclose(a.features, b.features)


def test_image_mae_overfits_and_uses_points_only_with_cross_modal():
    torch.manual_seed(0)
    gh, gw, d = 4, 5, 16
    tokens, pos = torch.randn(gh * gw, d), torch.randn(gh * gw, d) * 0.1
    pcd = torch.randn(12, d)
    mask = torch.zeros(gh * gw, dtype=torch.bool)
    mask[[2, 7, 11, 18]] = True
    mae = ImageMAE(d, 2, 32, encoder_blocks=1, decoder_self_blocks=3, k=5, cross_modal=True)
    opt = torch.optim.Adam(mae.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):
        out = mae(tokens, pos, (gh, gw), pcd, mask)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(out.loss.item())
    assert out.features.shape == (gh * gw, d)
    assert losses[-1] < 0.5 * losses[0]
    # the target is stop-gradient: the loss's gradient reaches the tokens only through f_ir
    t = tokens.clone().requires_grad_()
    p = pcd.clone().requires_grad_()
    mae(t, pos, (gh, gw), p, mask).loss.backward()
    assert t.grad is not None and p.grad is not None and p.grad.abs().sum() > 0
    plain = ImageMAE(d, 2, 32, 1, 3, 5, cross_modal=False)
    p2 = pcd.clone().requires_grad_()
    out = plain(tokens, pos, (gh, gw), p2, mask)
    out.loss.backward()
    assert p2.grad is None  # no cross-modal guidance: the points are not used
