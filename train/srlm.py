"""Similarity-based RL Masking (SRLM, paper §III-C and Algorithm 1): training-only.

* **SMS** (similarity-based masking selection): cosine similarity maps
  image->point (I2P) and point->image (P2I); a token's score is its best match;
  tokens whose score exceeds the threshold (0.5) are candidates, and the top-k
  of them (k1 = 35 image tokens, k2 = 15 point tokens, clipped to the token
  counts) are masked. Scores and masks are the policy's state.
* **RLR** (RL-driven refinement): ``MaskPolicy`` maps the state to factorised
  Bernoulli mask probabilities per token; masks are sampled; the reward is
  R = 1 / (L_i + delta) with L_i the (detached) circle loss of matching the
  MAE-reconstructed tokens; the paper aggregates the per-token
  log-probabilities as

      logprob = 1/2 * log[1 + mean_i(log pi(a_i|s)) * mean_p(log pi(a_p|s))]

  and sets L_t = -logprob * R (``aggregated_logprob`` / ``policy_loss``).

Note on the sign (tested in tests/test_train_srlm.py): both means are <= 0, so
their product is >= 0 and *grows* as the sampled masks become *less* likely;
minimising the literal L_t = -logprob * R (R > 0) therefore lowers the
probability of every sampled mask, most for the best-rewarded ones. The
default ``rl_objective="corrected"`` minimises L_t = +logprob * R instead
(equivalently -logprob' * R with logprob' = -logprob, the same aggregate of
the negative log-likelihoods with its sign fixed), which raises the
likelihood of rewarded masks. ``rl_objective="paper"`` keeps the literal form.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "SMSResult",
    "similarity_masks",
    "random_masks",
    "topk_mask",
    "MaskPolicy",
    "sample_masks",
    "token_log_probs",
    "aggregated_logprob",
    "policy_loss",
    "reward_from_loss",
]

_EPS = 1e-6


@dataclass
class SMSResult:
    """Similarity-based masking selection for one pair.

    Attributes:
        img_scores: (T,) best cosine similarity of every image token to any point token (I2P).
        pcd_scores: (N,) best cosine similarity of every point token to any image token (P2I).
        img_mask: (T,) bool, the top-k1 image candidates (score > threshold).
        pcd_mask: (N,) bool, the top-k2 point candidates.
    """

    img_scores: torch.Tensor
    pcd_scores: torch.Tensor
    img_mask: torch.Tensor
    pcd_mask: torch.Tensor


def topk_mask(scores: torch.Tensor, k: int, threshold: float | None = None) -> torch.Tensor:
    """(n,) bool: the ``k`` highest scores among those > ``threshold`` (k clipped to what is available)."""
    cand = torch.ones_like(scores, dtype=torch.bool) if threshold is None else scores > threshold
    k = min(int(k), int(cand.sum()))
    mask = torch.zeros_like(scores, dtype=torch.bool)
    if k > 0:
        masked_scores = torch.where(cand, scores, torch.full_like(scores, -math.inf))
        mask[torch.topk(masked_scores, k).indices] = True
    return mask


@torch.no_grad()
def similarity_masks(img_feats: torch.Tensor, pcd_feats: torch.Tensor, threshold: float, k1: int, k2: int) -> SMSResult:
    """SMS on image tokens (T, D) and point tokens (N, D) (any scale: cosine similarity is used)."""
    sim = F.normalize(img_feats.float(), dim=1) @ F.normalize(pcd_feats.float(), dim=1).t()  # I2P (T, N)
    img_scores = sim.max(dim=1).values
    pcd_scores = sim.max(dim=0).values  # P2I = the transposed map's row maxima
    return SMSResult(img_scores, pcd_scores, topk_mask(img_scores, k1, threshold), topk_mask(pcd_scores, k2, threshold))


def random_masks(
    num_img: int, num_pcd: int, k1: int, k2: int, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Uniformly random masks of min(k1, T) image and min(k2, N) point tokens (Table V, M2)."""
    out = []
    for n, k in ((num_img, k1), (num_pcd, k2)):
        m = torch.zeros(n, dtype=torch.bool)
        m[torch.randperm(n, generator=generator)[: min(k, n)]] = True
        out.append(m)
    return out[0], out[1]


class _TokenPolicy(nn.Module):
    """Per-token MLP: state (n, D + extra) -> mask logit (n,)."""

    def __init__(self, feat_dim: int, extra: int, hidden: int):
        super().__init__()
        self.norm = nn.LayerNorm(feat_dim)
        self.mlp = nn.Sequential(nn.Linear(feat_dim + extra, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        nn.init.zeros_(self.mlp[-1].weight)  # start exactly at the prior
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, feats: torch.Tensor, extra: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([self.norm(feats), extra], dim=1)).squeeze(1)


class MaskPolicy(nn.Module):
    """Policy pi_theta(a | s) with factorised Bernoulli mask probabilities per token.

    State per token: its (detached) feature, and with ``use_similarity`` its SMS
    score and SMS mask bit. The logit is the MLP output plus a fixed prior:
    with similarity, +prior for SMS-selected tokens and -2*prior for the others
    (the state "constrained by similarity-based priors"); without similarity
    (Table V, M4) the logit of k/n, so about k tokens are masked at the start.
    """

    def __init__(self, feat_dim: int, hidden: int, use_similarity: bool, prior_logit: float):
        super().__init__()
        self.use_similarity = bool(use_similarity)
        self.prior_logit = float(prior_logit)
        extra = 2 if self.use_similarity else 0
        self.image = _TokenPolicy(feat_dim, extra, hidden)
        self.point = _TokenPolicy(feat_dim, extra, hidden)

    def _prior(self, n: int, k: int, sms_mask: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
        if self.use_similarity:
            m = sms_mask.to(like.dtype)
            return m * self.prior_logit - (1.0 - m) * 2.0 * self.prior_logit
        p = min(max(min(k, n) / max(n, 1), 1e-3), 1 - 1e-3)
        return torch.full((n,), math.log(p / (1 - p)), dtype=like.dtype, device=like.device)

    def forward(
        self, img_feats: torch.Tensor, pcd_feats: torch.Tensor, sms: SMSResult | None, k1: int, k2: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mask probabilities (T,) and (N,) in (0, 1) for image tokens (T, D) and point tokens (N, D).

        ``sms`` is required when the policy uses similarity. Features are detached here.
        """
        probs = []
        for head, feats, k, scores, mask in (
            (self.image, img_feats, k1, None if sms is None else sms.img_scores, None if sms is None else sms.img_mask),
            (self.point, pcd_feats, k2, None if sms is None else sms.pcd_scores, None if sms is None else sms.pcd_mask),
        ):
            feats = feats.detach()
            if self.use_similarity:
                if sms is None:
                    raise ValueError("a similarity policy needs the SMS state")
                extra = torch.stack([scores.to(feats), mask.to(feats)], dim=1)
            else:
                extra = feats.new_zeros((feats.shape[0], 0))
            logits = head(feats, extra) + self._prior(feats.shape[0], k, mask, feats)
            probs.append(torch.sigmoid(logits))
        return probs[0], probs[1]


def sample_masks(
    p_img: torch.Tensor, p_pcd: torch.Tensor, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bernoulli samples (bool) of the two probability vectors (no gradient)."""
    with torch.no_grad():
        a_img = torch.bernoulli(p_img.detach().cpu(), generator=generator).bool().to(p_img.device)
        a_pcd = torch.bernoulli(p_pcd.detach().cpu(), generator=generator).bool().to(p_pcd.device)
    return a_img, a_pcd


def token_log_probs(probs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """log pi(a_j | s) per token: log p where a_j = mask, log(1 - p) where a_j = keep. (n,) -> (n,)."""
    p = probs.clamp(_EPS, 1 - _EPS)
    a = actions.to(p.dtype)
    return a * torch.log(p) + (1 - a) * torch.log1p(-p)


def aggregated_logprob(logp_img: torch.Tensor, logp_pcd: torch.Tensor) -> torch.Tensor:
    """The paper's aggregate: 1/2 * log[1 + mean(Prob_i) * mean(Prob_p)], Prob = log pi(a|s) per token."""
    return 0.5 * torch.log1p(logp_img.mean() * logp_pcd.mean())


def reward_from_loss(matching_loss: torch.Tensor | float, delta: float) -> float:
    """R = 1 / (L_i + delta), L_i detached."""
    value = float(matching_loss.detach()) if torch.is_tensor(matching_loss) else float(matching_loss)
    return 1.0 / (value + delta)


def policy_loss(
    logp_img: torch.Tensor, logp_pcd: torch.Tensor, reward: float, objective: str = "corrected"
) -> torch.Tensor:
    """L_t from the per-token log-probabilities of the sampled masks and the (baselined) reward.

    objective "paper": L_t = -logprob * R (literal; lowers the likelihood of rewarded masks).
    objective "corrected": L_t = +logprob * R (raises it; see the module docstring).
    """
    agg = aggregated_logprob(logp_img, logp_pcd)
    if objective == "paper":
        return -agg * reward
    if objective == "corrected":
        return agg * reward
    raise ValueError(f"unknown rl objective {objective!r}")
