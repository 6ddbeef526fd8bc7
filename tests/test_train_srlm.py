"""SRLM: SMS picks the top-k of a constructed similarity map; the RL loss moves the policy the right way."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from m23d.train.srlm import (
    MaskPolicy,
    aggregated_logprob,
    policy_loss,
    random_masks,
    reward_from_loss,
    sample_masks,
    similarity_masks,
    token_log_probs,
    topk_mask,
)


def _constructed(cos_img):
    """Point tokens = basis e_0..e_{N-1}; image token i = cos_i e_{i mod N} + sin_i e_N (D = N+1).

    Then I2P score of image token i is cos_i, and the P2I score of point j is the
    largest cos_i over the image tokens i with i mod N == j (0 where none).
    """
    n = 8
    pcd = torch.eye(n, n + 1)
    img = torch.zeros(len(cos_img), n + 1)
    for i, c in enumerate(cos_img):
        img[i, i % n] = c
        img[i, n] = math.sqrt(1 - c * c)
    return img * 3.0, pcd * 0.5  # any scale: SMS uses cosine similarity


def test_sms_picks_topk_above_threshold():
    cos_img = [0.9, 0.2, 0.55, 0.95, 0.4, 0.7, 0.1, 0.3, 0.6, 0.45, 0.52, 0.0]
    img, pcd = _constructed(cos_img)
    sms = similarity_masks(img, pcd, threshold=0.5, k1=3, k2=2)
    np.testing.assert_allclose(sms.img_scores.numpy(), cos_img, atol=1e-6)
    assert sorted(torch.nonzero(sms.img_mask).flatten().tolist()) == [0, 3, 5]  # 0.95, 0.9, 0.7
    # P2I: point j = max over i in {j, j+8}: [0.9, 0.2, 0.55, 0.95, 0.4, 0.7, 0.1, 0.3] vs [0.6, .45, .52, 0]
    expect_p = [0.9, 0.45, 0.55, 0.95, 0.4, 0.7, 0.1, 0.3]
    np.testing.assert_allclose(sms.pcd_scores.numpy(), expect_p, atol=1e-6)
    assert sorted(torch.nonzero(sms.pcd_mask).flatten().tolist()) == [0, 3]


def test_sms_k_clipped_to_candidates_and_token_count():
    cos_img = [0.9, 0.2, 0.55, 0.95, 0.4]
    img, pcd = _constructed(cos_img)
    sms = similarity_masks(img, pcd, threshold=0.5, k1=35, k2=15)  # paper k's, larger than the counts
    assert sorted(torch.nonzero(sms.img_mask).flatten().tolist()) == [0, 2, 3]  # only 3 candidates
    assert int(sms.pcd_mask.sum()) == 3
    assert topk_mask(torch.tensor([0.1, 0.2]), 5).all()  # no threshold: clipped to n


def test_random_masks_counts_and_seed():
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    a = random_masks(40, 10, 35, 15, g1)
    b = random_masks(40, 10, 35, 15, g2)
    assert int(a[0].sum()) == 35 and int(a[1].sum()) == 10
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_aggregated_logprob_is_the_paper_formula():
    lp_i = torch.tensor([-0.1, -2.0, -0.5])
    lp_p = torch.tensor([-1.0, -0.2])
    expected = 0.5 * math.log(1 + ((-0.1 - 2.0 - 0.5) / 3) * ((-1.0 - 0.2) / 2))
    assert aggregated_logprob(lp_i, lp_p).item() == pytest.approx(expected, rel=1e-6)
    p = torch.tensor([0.8, 0.3])
    a = torch.tensor([True, False])
    np.testing.assert_allclose(token_log_probs(p, a).numpy(), [math.log(0.8), math.log(0.7)], rtol=1e-6)
    assert reward_from_loss(torch.tensor(1.5), 0.5) == pytest.approx(0.5)


def _toy(seed=0):
    torch.manual_seed(seed)
    t, n, d = 12, 6, 8
    img_feats, pcd_feats = torch.randn(t, d), torch.randn(n, d)
    policy = MaskPolicy(d, 16, use_similarity=False, prior_logit=2.0)
    torch.nn.init.normal_(policy.image.mlp[-1].weight, std=0.1)
    torch.nn.init.normal_(policy.point.mlp[-1].weight, std=0.1)
    return policy, img_feats, pcd_feats


def _first_step_gap_change(objective: str) -> float:
    """Mask A (image tokens 0-3, point tokens 0-1) earned R = 2, mask B (image 4-7, points 2-3) R = 0.5.

    One small SGD step on the sum of both samples' L_t; returns the change of
    log pi(A) - log pi(B) (deterministic first-order effect).
    """
    policy, img_feats, pcd_feats = _toy()
    t, n = img_feats.shape[0], pcd_feats.shape[0]
    a_img, b_img = torch.zeros(t, dtype=torch.bool), torch.zeros(t, dtype=torch.bool)
    a_img[:4], b_img[4:8] = True, True
    a_pcd, b_pcd = torch.zeros(n, dtype=torch.bool), torch.zeros(n, dtype=torch.bool)
    a_pcd[:2], b_pcd[2:4] = True, True
    opt = torch.optim.SGD(policy.parameters(), lr=1e-2)

    def gap():
        with torch.no_grad():
            pi, pp = policy(img_feats, pcd_feats, None, 4, 2)
            la = token_log_probs(pi, a_img).sum() + token_log_probs(pp, a_pcd).sum()
            lb = token_log_probs(pi, b_img).sum() + token_log_probs(pp, b_pcd).sum()
        return float(la - lb)

    before = gap()
    pi, pp = policy(img_feats, pcd_feats, None, 4, 2)
    loss = policy_loss(token_log_probs(pi, a_img), token_log_probs(pp, a_pcd), 2.0, objective) + policy_loss(
        token_log_probs(pi, b_img), token_log_probs(pp, b_pcd), 0.5, objective
    )
    opt.zero_grad()
    loss.backward()
    opt.step()
    return gap() - before


def test_rl_loss_pushes_towards_the_better_rewarded_masks():
    assert _first_step_gap_change("corrected") > 0


def test_literal_paper_rl_loss_pushes_away_from_them():
    # documents why "corrected" is the default (see m23d.train.srlm's docstring)
    assert _first_step_gap_change("paper") < 0


def test_sampled_policy_learns_the_rewarded_mask():
    """REINFORCE-style loop: masks are sampled, R = 1 / (L + delta) with L = fraction of tokens
    that differ from a hidden target mask; the policy's probabilities move to the target."""
    policy, img_feats, pcd_feats = _toy(1)
    t, n = img_feats.shape[0], pcd_feats.shape[0]
    target_i = torch.zeros(t, dtype=torch.bool)
    target_i[[1, 5, 9]] = True
    target_p = torch.zeros(n, dtype=torch.bool)
    target_p[[0, 4]] = True
    opt = torch.optim.Adam(policy.parameters(), lr=3e-2)
    g = torch.Generator().manual_seed(0)
    baseline = None

    def target_prob_gap():
        with torch.no_grad():
            pi, pp = policy(img_feats, pcd_feats, None, 3, 2)
        return float(pi[target_i].mean() - pi[~target_i].mean() + pp[target_p].mean() - pp[~target_p].mean())

    before = target_prob_gap()
    for _ in range(150):
        pi, pp = policy(img_feats, pcd_feats, None, 3, 2)
        ai, ap = sample_masks(pi, pp, g)
        err = ((ai != target_i).float().mean() + (ap != target_p).float().mean()) / 2
        r = reward_from_loss(err, 0.1)
        baseline = r if baseline is None else 0.9 * baseline + 0.1 * r
        loss = policy_loss(token_log_probs(pi, ai), token_log_probs(pp, ap), r - baseline, "corrected")
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = target_prob_gap()
    assert after > before + 0.5


def test_similarity_policy_starts_at_the_sms_prior_and_samples():
    cos_img = [0.9, 0.2, 0.55, 0.95, 0.4, 0.7, 0.1, 0.3]
    img, pcd = _constructed(cos_img)
    sms = similarity_masks(img, pcd, 0.5, 2, 2)
    policy = MaskPolicy(img.shape[1], 8, use_similarity=True, prior_logit=2.0)
    p_img, p_pcd = policy(img, pcd, sms, 2, 2)
    sel = sms.img_mask
    assert torch.allclose(p_img[sel], torch.sigmoid(torch.tensor(2.0)))
    assert torch.allclose(p_img[~sel], torch.sigmoid(torch.tensor(-4.0)))
    g = torch.Generator().manual_seed(0)
    a, b = sample_masks(p_img, p_pcd, g)
    assert a.dtype == torch.bool and a.shape == p_img.shape and b.shape == p_pcd.shape
