"""Training hyper-parameters of M23D: one frozen dataclass, stored in every checkpoint.

The matcher's own sizes, radii and matching thresholds live in
``m23d_infer.config.MatcherConfig`` (never repeated here); this file holds only
what training alone uses: the optimiser, the augmentation, the ground-truth
radii and circle-loss settings (2D3D-MATR, ICCV 2023), and the training-only
M23D parts (ID-MAE, SRLM; paper §III-B..D, docs/DESIGN.md §4).

Units: metres in 3-D, pixels in the image, radians for angles.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from m23d_infer.config import MatcherConfig
from m23d_infer.errors import ConfigError
from m23d_infer.registrar import DEFAULT_MAX_POINTS

#: ``--mask-strategy`` values, the rows of the paper's Table V.
#:   none        M1: no masking and no MAE at all (the 2D3D-MATR baseline)
#:   random      M2: k1 / k2 tokens masked uniformly at random
#:   similarity  M3: SMS top-k masks (deterministic), no policy
#:   rl          M4: a policy without the similarity prior (random masks during warm-up)
#:   srlm        M5: SMS initial masks + RL-driven refinement (the full method)
MASK_STRATEGIES = ("none", "random", "similarity", "rl", "srlm")

#: ``rl_objective`` values (see ``m23d.train.srlm.policy_loss``).
RL_OBJECTIVES = ("corrected", "paper")


#: GT radii left at None -> factor x unit of the matcher config (``TrainConfig.resolve``).
GT_RADII = {
    "gt_radius_3d": (1.5, "voxel"),
    "gt_radius_2d": (4.0, "stride"),
    "fine_negative_radius_3d": (4.0, "voxel"),
    "fine_negative_radius_2d": (6.0, "stride"),
}


@dataclass(frozen=True)
class TrainConfig:
    """Everything the trainer needs besides the matcher config. Defaults = the paper's values."""

    # ---- schedule and optimiser (2D3D-MATR: Adam, lr 1e-4, wd 1e-6, x0.95 per epoch) ----
    epochs: int = 40  # the paper's RL warm-up alone is 20 epochs; the total is not stated
    max_steps: int | None = None  # stop after this many optimiser steps (None: run all epochs)
    lr: float = 1e-4
    weight_decay: float = 1e-6
    lr_decay: float = 0.95  # ExponentialLR factor applied after every epoch
    seed: int = 0  # seeds weights, data order, augmentation, mask sampling

    # ---- data ----
    points_cap: int | None = (
        DEFAULT_MAX_POINTS  # stage-0 points kept after voxelisation (random subset), as the runtime
    )
    augment: bool = True  # rotation / translation / noise of the cloud (GT pose updated)
    aug_rotation_rad: float = 0.1 * math.pi / math.sqrt(3)  # max |angle| per axis, about the centroid
    aug_translation_std: float = 0.1 / math.sqrt(3)  # N(0, std) metres per axis
    # max |angle| of a heading turn about the cloud frame's y axis (its camera's vertical), about the centroid,
    # before the small rotation: pi trains a matcher for clouds of unknown heading (0: none, nothing drawn)
    aug_yaw_rad: float = 0.0
    aug_noise: float = 0.0025  # uniform +-noise (m) per coordinate
    # Gaussian noise (m) on every raw point before voxelisation, its sigma drawn per cloud in [0, this]: real
    # fused fragments are thicker than synthetic ones (0: none, nothing drawn)
    aug_thickness_m: float = 0.0
    photometric: bool = False  # camera effects on the training images (m23d.train.photometric)
    # keep the whole image backbone (encoder and fine decoder) at its starting weights: no gradient, no backward
    # through it; what trains is the rest (image pyramid, point side, transformer, heads, MAEs, policy)
    freeze_image_backbone: bool = False
    calibration_pairs: int = 200  # training clouds used to calibrate the neighbour limits
    epoch_pairs: int | None = None  # pairs per epoch, drawn at random each epoch (None: the whole split)
    max_val_pairs: int | None = None  # cap the per-epoch validation, evenly spaced over the split (None: whole split)
    val_use_depth: bool = False  # validation masks image nodes by depth (False: RGB only, as m23d eval)

    # ---- ground truth (2D3D-MATR): a pixel and a point match when both hold ----
    # None: derived from the matcher config by ``resolve`` (see GT_RADII); for `small` that is
    # 0.0375 m / 8 px / 0.10 m / 12 px.
    gt_radius_3d: float | None = None  # m, back-projected pixel vs. transformed point
    gt_radius_2d: float | None = None  # px at the model resolution, pixel vs. projected point

    # ---- coarse circle loss over patch pairs ----
    coarse_positive_overlap: float = 0.3  # positive: min(img, pcd) overlap > this, weight sqrt(overlap)
    coarse_negative_overlap: float = 0.2  # negative: max(img, pcd) overlap < this
    coarse_positive_margin: float = 0.1
    coarse_negative_margin: float = 1.4
    coarse_positive_optimal: float = 0.1
    coarse_negative_optimal: float = 1.4
    coarse_log_scale: float = 40.0

    # ---- fine circle loss over sampled GT pixel-point pairs (positives: the gt radii above) ----
    fine_max_pairs: int = 256
    fine_negative_radius_3d: float | None = None  # negative: 3-D distance > this OR 2-D distance > the next
    fine_negative_radius_2d: float | None = None
    fine_positive_margin: float = 0.1
    fine_negative_margin: float = 1.4
    fine_positive_optimal: float = 0.1
    fine_negative_optimal: float = 1.4
    fine_log_scale: float = 24.0
    coarse_weight: float = 1.0  # L_d = coarse_weight * L_coarse + fine_weight * L_fine
    fine_weight: float = 1.0

    # ---- total loss  L = g1 L_imae + g2 L_pmae + g3 L_t + g4 L_d  (paper: all 1) ----
    gamma1: float = 1.0
    gamma2: float = 1.0
    gamma3: float = 1.0
    gamma4: float = 1.0

    # ---- ID-MAE (Table IV switches) ----
    mask_strategy: str = "srlm"  # one of MASK_STRATEGIES
    image_mae: bool = True  # Table IV "Image-MAE"
    point_mae: bool = True  # Table IV "Point-MAE"
    cross_modal: bool = True  # Table IV "Cross Modal": the image decoder's bilinear cross-attention to points
    imae_start_epoch: int = 1  # point MAE from epoch 0, image MAE from this epoch on (paper: point first)
    mae_encoder_blocks: int = 2  # local self-attention blocks of each MAE encoder
    point_decoder_blocks: int = 2  # (point cross-attention, local self-attention) pairs
    image_decoder_self_blocks: int = 3  # paper: one cross-attention then three self-attention blocks
    mae_local_k: int = 16  # local attention: each token attends to its k nearest tokens (3-D / token grid)

    # ---- SRLM ----
    sms_threshold: float = 0.5  # a token is a candidate when its best cosine match > this
    k1: int = 35  # image tokens masked (clipped to the token count)
    k2: int = 15  # point tokens masked (clipped to the token count)
    policy_hidden: int = 64  # width of the policy MLP
    policy_prior_logit: float = 2.0  # SMS prior: +this for SMS-selected tokens, -2x this for the others
    rl_warmup_epochs: int = 20  # paper: 20 epochs of MAE-only training before the policy acts
    rl_delta: float = 1e-3  # R = 1 / (L_i + delta)
    rl_objective: str = "corrected"  # "paper": L_t = -logprob * R literally (see srlm.policy_loss)
    rl_baseline_momentum: float = 0.9  # subtract an EMA of R (variance reduction; 0 = none, as the paper)

    # ---- bookkeeping ----
    checkpoint_every: int = 500  # steps between checkpoints (one is always written at the end)
    keep_checkpoints: int = 3  # step checkpoints kept besides last.pt (0: keep all)
    device: str = "auto"  # "auto" (CUDA when available), "cpu", "cuda", "cuda:1", ...
    num_threads: int | None = None  # torch CPU threads (None: torch's default); 1 is fastest on a busy CPU
    num_workers: int = 0  # processes preparing the next pairs while the step runs (0: in the training loop)
    progress: bool = True  # progress bar with live losses on stderr

    def __post_init__(self) -> None:
        if self.mask_strategy not in MASK_STRATEGIES:
            raise ConfigError(
                f"unknown mask strategy {self.mask_strategy!r}; choose one of {', '.join(MASK_STRATEGIES)}"
            )
        if self.rl_objective not in RL_OBJECTIVES:
            raise ConfigError(f"unknown rl_objective {self.rl_objective!r}; choose one of {', '.join(RL_OBJECTIVES)}")
        if self.epoch_pairs is not None and self.epoch_pairs < 1:
            raise ConfigError(f"epoch_pairs must be >= 1 or None, got {self.epoch_pairs}")
        if self.max_val_pairs is not None and self.max_val_pairs < 1:
            raise ConfigError(f"max_val_pairs must be >= 1 or None, got {self.max_val_pairs}")
        if self.epochs < 1:
            raise ConfigError(f"epochs must be >= 1, got {self.epochs}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.checkpoint_every < 1:
            raise ConfigError(f"checkpoint_every must be >= 1, got {self.checkpoint_every}")
        if self.points_cap is not None and self.points_cap < 16:
            raise ConfigError(f"points_cap must be >= 16 points, got {self.points_cap}")
        if self.k1 < 0 or self.k2 < 0 or self.mae_local_k < 1 or self.fine_max_pairs < 2:
            raise ConfigError("k1, k2 must be >= 0, mae_local_k >= 1 and fine_max_pairs >= 2")
        if self.num_workers < 0:
            raise ConfigError(f"num_workers must be >= 0, got {self.num_workers}")
        if self.num_threads is not None and self.num_threads < 1:
            raise ConfigError(f"num_threads must be >= 1, got {self.num_threads}")
        if not 0.0 <= self.rl_baseline_momentum < 1.0:
            raise ConfigError(f"rl_baseline_momentum must be in [0, 1), got {self.rl_baseline_momentum}")

    def resolve(self, matcher_cfg: MatcherConfig) -> "TrainConfig":
        """This config with the GT radii left at None filled in from ``matcher_cfg`` (see ``GT_RADII``).

        3-D radii scale with the stage-0 voxel size (m), 2-D radii with the fine-map stride (px at the
        model resolution), so a preset of another size gets the same ground truth in voxels / fine pixels.
        Idempotent; explicit values are kept.
        """
        unit = {"voxel": matcher_cfg.points.voxel_size, "stride": matcher_cfg.patches.pixel_stride}
        changes = {
            name: factor * unit[kind] for name, (factor, kind) in GT_RADII.items() if getattr(self, name) is None
        }
        return dataclasses.replace(self, **changes) if changes else self

    # ---- derived switches (one place decides what runs) ----
    @property
    def uses_mae(self) -> bool:
        """Whether any MAE branch exists (``none`` is the 2D3D-MATR baseline: no MAE)."""
        return self.mask_strategy != "none" and (self.image_mae or self.point_mae)

    @property
    def uses_policy(self) -> bool:
        """Whether the RL policy network exists."""
        return self.uses_mae and self.mask_strategy in ("rl", "srlm")

    def structure(self) -> dict[str, Any]:
        """The fields that decide which auxiliary modules exist and their shapes.

        A checkpoint can only be resumed with a config whose structure matches.
        """
        keys = (
            "mask_strategy",
            "image_mae",
            "point_mae",
            "cross_modal",
            "mae_encoder_blocks",
            "point_decoder_blocks",
            "image_decoder_self_blocks",
            "policy_hidden",
        )
        return {k: getattr(self, k) for k in keys}

    # ---- serialisation ----
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def of_checkpoint(cls, ckpt) -> "TrainConfig":
        """The config a checkpoint (``m23d.models.Checkpoint``) was trained with, else the defaults,
        resolved for its matcher config (the GT radii the training used)."""
        saved = (ckpt.train_state or {}).get("train_config")
        return (cls.from_dict(saved) if saved else cls()).resolve(ckpt.config)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        if not isinstance(d, dict):
            raise ConfigError(f"a train config must be a dict, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown train config keys {unknown}")
        return cls(**d)

    def replace(self, **changes: Any) -> "TrainConfig":
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise ConfigError(f"unknown train config keys {unknown}")
        return dataclasses.replace(self, **changes)
