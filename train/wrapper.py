"""``M23DTrainModel``: the inference Matcher plus the training-only parts, and one step's objective.

    model = M23DTrainModel(build_matcher(cfg), cfg, train_cfg)
    out = model(sample, StepContext(epoch=0, step=0, generator=g))
    out.loss.backward()

The matcher is ``model.matcher`` (exported as is); the ID-MAE branches and the
SRLM policy live in ``model.aux`` (an ``nn.ModuleDict``) and are saved only
under the checkpoint's ``train_state["aux_model"]``, so export never sees them.

One step (paper eq. 13, Algorithm 1):

1. ``Matcher.encode`` -> tokens f_i1, f_p1 and fine features; ``match_tokens``
   on the *unmasked* tokens -> coarse descriptors (exactly the inference path);
   L_d = coarse + fine circle loss.
2. Masks (``mask_strategy``): random / SMS / policy sample (after the RL
   warm-up; before it, ``rl`` uses random and ``srlm`` SMS masks).
   SMS runs on the (detached) coarse descriptors of the same tokens (level-0
   image nodes are the token grid), the features whose cosine similarity the
   matcher is trained to make mean "corresponds".
3. Point MAE on f_p1 (always, when enabled), image MAE on f_i1 from
   ``imae_start_epoch`` on (point MAE first, paper §III-D).
4. RL (policy acting): the reconstructed tokens (f_ir and the point decoder's
   features; the originals for a branch that is off) go through
   ``match_tokens`` without gradient; L_i = their coarse circle loss;
   R = 1/(L_i + delta); L_t from the sampled masks' log-probabilities.
5. L = g1 L_imae + g2 L_pmae + g3 L_t + g4 L_d.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn

from m23d.train.config import TrainConfig
from m23d.train.dataset import TrainSample
from m23d.train.losses import coarse_matching_loss, fine_matching_loss, sample_fine_pairs
from m23d.train.mae import ImageMAE, PointMAE
from m23d.train.srlm import (
    MaskPolicy,
    policy_loss,
    random_masks,
    reward_from_loss,
    sample_masks,
    similarity_masks,
    token_log_probs,
)
from m23d_infer.config import MatcherConfig

__all__ = ["M23DTrainModel", "StepContext", "StepOutput", "LOSS_TERMS"]

#: Every loss term a step reports (logged every step; NaN in any of them stops training).
LOSS_TERMS = ("loss", "L_d", "L_coarse", "L_fine", "L_pmae", "L_imae", "L_t")


@dataclass
class StepContext:
    """Where training is: decides the schedule (image MAE start, RL warm-up) and the randomness.

    Attributes:
        epoch: current epoch (0-based).
        step: global optimiser step (0-based).
        generator: CPU torch generator for this step's sampling (masks, fine pairs).
        reward_baseline: running mean of R (None before the first RL step).
    """

    epoch: int = 0
    step: int = 0
    generator: torch.Generator | None = None
    reward_baseline: float | None = None


@dataclass
class StepOutput:
    """One step's objective.

    Attributes:
        loss: the total loss (scalar tensor).
        terms: every loss term (tensors, see ``LOSS_TERMS``); absent branches are 0.
        stats: floats for the log (mask sizes, reward, GT sizes, ...).
        reward: R of this step (None when the policy did not act).
    """

    loss: torch.Tensor
    terms: dict[str, torch.Tensor]
    stats: dict[str, float] = field(default_factory=dict)
    reward: float | None = None


class M23DTrainModel(nn.Module):
    """Matcher + ID-MAE + SRLM policy (see the module docstring).

    Args:
        matcher: the inference network (``m23d.models.build_matcher``).
        cfg: its config.
        train_cfg: which auxiliary parts exist and the loss settings.
    """

    def __init__(self, matcher: nn.Module, cfg: MatcherConfig, train_cfg: TrainConfig):
        super().__init__()
        self.matcher = matcher
        self.cfg, self.tcfg = cfg, train_cfg.resolve(cfg)
        t = cfg.transformer
        self.aux = nn.ModuleDict()
        if train_cfg.uses_mae and train_cfg.point_mae:
            self.aux["point_mae"] = PointMAE(
                t.d_model,
                t.num_heads,
                t.ffn_dim,
                train_cfg.mae_encoder_blocks,
                train_cfg.point_decoder_blocks,
                train_cfg.mae_local_k,
            )
        if train_cfg.uses_mae and train_cfg.image_mae:
            self.aux["image_mae"] = ImageMAE(
                t.d_model,
                t.num_heads,
                t.ffn_dim,
                train_cfg.mae_encoder_blocks,
                train_cfg.image_decoder_self_blocks,
                train_cfg.mae_local_k,
                cross_modal=train_cfg.cross_modal,
            )
        if train_cfg.uses_policy:
            self.aux["policy"] = MaskPolicy(
                t.coarse_dim,
                train_cfg.policy_hidden,
                use_similarity=train_cfg.mask_strategy == "srlm",
                prior_logit=train_cfg.policy_prior_logit,
            )

    # ------------------------------------------------------------------ schedule
    def policy_acts(self, ctx: StepContext) -> bool:
        return "policy" in self.aux and ctx.epoch >= self.tcfg.rl_warmup_epochs

    def image_mae_active(self, ctx: StepContext) -> bool:
        return "image_mae" in self.aux and ctx.epoch >= self.tcfg.imae_start_epoch

    # ------------------------------------------------------------------ step
    def forward(self, sample: TrainSample, ctx: StepContext) -> StepOutput:
        """The objective of one pair (see the module docstring). ``sample`` must be on this model's device."""
        tc = self.tcfg
        m = self.matcher
        enc = m.encode(sample.image, sample.points, sample.neighbors, sample.subsampling, sample.upsampling)
        img_coarse, pcd_coarse = m.match_tokens(enc.img_tokens, enc.pcd_tokens, enc.token_grid)
        l_coarse = coarse_matching_loss(img_coarse, pcd_coarse, sample.coarse_gt, tc)
        pairs = sample_fine_pairs(sample.fine_gt, tc.fine_max_pairs, ctx.generator)
        l_fine = fine_matching_loss(enc.img_fine, enc.pcd_fine, pairs, sample.img_geom, sample.pcd_geom, tc)
        l_d = tc.coarse_weight * l_coarse + tc.fine_weight * l_fine

        zero = l_d.new_zeros(())
        terms = {"L_d": l_d, "L_coarse": l_coarse, "L_fine": l_fine, "L_pmae": zero, "L_imae": zero, "L_t": zero}
        stats: dict[str, float] = {
            "gt_coarse": float(len(sample.coarse_gt)),
            "gt_fine": float(len(sample.fine_gt)),
        }
        reward = None
        if tc.uses_mae:
            num_img = enc.img_tokens.shape[0]
            img_mask, pcd_mask, logp = self._masks(img_coarse[:num_img], pcd_coarse, ctx, stats)
            stats["mask_img"], stats["mask_pcd"] = float(img_mask.sum()), float(pcd_mask.sum())
            rec_img, rec_pcd = enc.img_tokens, enc.pcd_tokens
            if "point_mae" in self.aux:
                out = self.aux["point_mae"](enc.pcd_tokens, sample.points[-1], pcd_mask)
                terms["L_pmae"], rec_pcd = out.loss, out.features
            if self.image_mae_active(ctx):
                out = self.aux["image_mae"](enc.img_tokens, enc.img_pos, enc.token_grid, enc.pcd_tokens, img_mask)
                terms["L_imae"], rec_img = out.loss, out.features
            if logp is not None:
                with torch.no_grad():
                    r_img, r_pcd = m.match_tokens(rec_img, rec_pcd, enc.token_grid)
                    l_i = coarse_matching_loss(r_img, r_pcd, sample.coarse_gt, tc)
                reward = reward_from_loss(l_i, tc.rl_delta)
                base = reward if ctx.reward_baseline is None else ctx.reward_baseline
                advantage = reward - base if tc.rl_baseline_momentum > 0 else reward
                terms["L_t"] = policy_loss(logp[0], logp[1], advantage, tc.rl_objective)
                stats["L_i"], stats["reward"] = float(l_i), reward
        total = tc.gamma1 * terms["L_imae"] + tc.gamma2 * terms["L_pmae"] + tc.gamma3 * terms["L_t"] + tc.gamma4 * l_d
        terms = {"loss": total, **terms}
        return StepOutput(loss=total, terms=terms, stats=stats, reward=reward)

    def _masks(self, img_feats: torch.Tensor, pcd_feats: torch.Tensor, ctx: StepContext, stats: dict):
        """(img_mask (T,), pcd_mask (N,), (logp_img, logp_pcd) or None) for this step's strategy."""
        tc = self.tcfg
        strategy = tc.mask_strategy
        t, n = img_feats.shape[0], pcd_feats.shape[0]
        dev = img_feats.device
        sms = None
        if strategy in ("similarity", "srlm"):
            sms = similarity_masks(img_feats.detach(), pcd_feats.detach(), tc.sms_threshold, tc.k1, tc.k2)
            stats["sms_img"], stats["sms_pcd"] = float(sms.img_mask.sum()), float(sms.pcd_mask.sum())
        if strategy == "similarity" or (strategy == "srlm" and not self.policy_acts(ctx)):
            return sms.img_mask.to(dev), sms.pcd_mask.to(dev), None
        if strategy == "random" or (strategy == "rl" and not self.policy_acts(ctx)):
            a, b = random_masks(t, n, tc.k1, tc.k2, ctx.generator)
            return a.to(dev), b.to(dev), None
        p_img, p_pcd = self.aux["policy"](img_feats, pcd_feats, sms, tc.k1, tc.k2)
        a_img, a_pcd = sample_masks(p_img, p_pcd, ctx.generator)
        stats["p_img_mean"], stats["p_pcd_mean"] = float(p_img.detach().mean()), float(p_pcd.detach().mean())
        return a_img, a_pcd, (token_log_probs(p_img, a_img), token_log_probs(p_pcd, a_pcd))


def finite_terms(terms: dict[str, torch.Tensor]) -> str | None:
    """The name of the first non-finite loss term (single terms before their sums), or None when all are finite."""
    aggregate = {"L_d": 1, "loss": 2}  # sums: report the term that caused them first
    for name, value in sorted(terms.items(), key=lambda kv: aggregate.get(kv[0], 0)):
        if not math.isfinite(float(value.detach())):
            return name
    return None
