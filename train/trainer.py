"""The training loop: ``train(data, out, config, train_cfg, resume)``.

    from m23d.train import TrainConfig, train
    result = train("data/synth-v1/metadata", "runs/small", config="small",
                   train_cfg=TrainConfig(epochs=40, mask_strategy="srlm"))

What it does (docs/DESIGN.md §4):

* reads ``<data>/train.pkl`` (or ``<data>/metadata/train.pkl``) and, when present,
  ``val.pkl``; refuses an empty split, an unknown config name, or a resume from
  a checkpoint of another config / another set of training-only modules, before
  anything is trained;
* calibrates the neighbour limits on the training clouds (stored in every checkpoint);
* Adam (lr, weight decay) with an exponential decay per epoch; batch size 1;
* logs every loss term of every step to ``<out>/train_log.jsonl`` and shows a
  progress bar with live losses; validates after every epoch (IR / FMR / RR of
  the eager model's outputs through the runtime's numpy matching and PnP,
  ``m23d_infer.metrics``) into ``<out>/val_log.jsonl``;
* checkpoints (atomic) every ``checkpoint_every`` steps, after every epoch and
  at the end: ``<out>/checkpoints/step-NNNNNNNN.pt`` and ``<out>/last.pt``;
* resumes exactly: model, aux modules, optimiser, scheduler, step, epoch,
  position in the epoch, reward baseline and RNG states; the data order and
  augmentation are functions of (seed, epoch, index) and the per-step sampling
  of (seed, step), so an interrupted and resumed run equals an uninterrupted one;
* stops with ``TrainingError`` naming the step and the loss term when a loss
  goes NaN/Inf, after writing the last good state to ``<out>/last.pt``.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from m23d.models import build_matcher, load_checkpoint, save_checkpoint
from m23d.train.config import TrainConfig
from m23d.train.dataset import PairDataset, find_split, require_split
from m23d.train.losses import coarse_matching_loss
from m23d.train.wrapper import LOSS_TERMS, M23DTrainModel, StepContext, finite_terms
from m23d_infer.config import MatcherConfig, get_config
from m23d_infer.errors import ConfigError, TrainingError
from m23d_infer.metrics import aggregate, pair_metrics
from m23d_infer.postprocess.matching import coarse_match, fine_match
from m23d_infer.postprocess.pnp import solve_pnp
from m23d_infer.preprocess.pyramid import calibrate_neighbor_limits
from m23d_infer.progress import progress_bar

__all__ = [
    "train",
    "TrainResult",
    "validate",
    "freeze_image_backbone",
    "make_optimizer",
    "resolve_device",
    "resumed_train_config",
    "TRAIN_STATE_VERSION",
]

#: Version of the train_state layout inside checkpoints.
TRAIN_STATE_VERSION = 1
LAST = "last.pt"


@dataclass
class TrainResult:
    """What a run produced.

    Attributes:
        checkpoint: the final checkpoint (``<out>/last.pt``).
        step, epoch: optimiser steps done, epochs completed.
        last_terms: the last step's loss terms (floats).
        validation: one dict per validation pass (epoch, step, IR, FMR, RR, ...).
        neighbor_limits: the calibrated limits.
        seconds_per_step: mean wall time of the steps of this call (data loading included).
        interrupted: the run was stopped by Ctrl-C / SIGTERM; ``checkpoint`` holds the state
            after the last completed step (continue with ``resume``).
    """

    checkpoint: Path
    step: int
    epoch: int
    last_terms: dict[str, float] = field(default_factory=dict)
    validation: list[dict] = field(default_factory=list)
    neighbor_limits: tuple[int, ...] = ()
    seconds_per_step: float = float("nan")
    interrupted: bool = False


def resolve_device(name: str) -> torch.device:
    """ "auto" -> CUDA when available else CPU; anything else as given (ConfigError when unavailable)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError as exc:
        raise ConfigError(f"unknown device {name!r}: {exc}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} requested but CUDA is not available; use --device cpu")
    return dev


def _step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed((int(seed) * 1_000_003 + int(step) * 7_919 + 12_345) % (2**63 - 1))


def _epoch_order(seed: int, epoch: int, n: int) -> np.ndarray:
    return np.random.default_rng([int(seed), int(epoch), 7]).permutation(n)


class _OrderedPairs(torch.utils.data.Dataset):
    """The pairs ``indices`` of one epoch, in order (what the workers of ``_epoch_samples`` load)."""

    def __init__(self, ds: PairDataset, indices: np.ndarray, epoch: int):
        self.ds, self.indices, self.epoch = ds, indices, int(epoch)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int):
        return self.ds.load(int(self.indices[i]), self.epoch)


def _as_is(sample):
    return sample


def _one_thread_worker(_: int) -> None:
    torch.set_num_threads(1)


def _epoch_samples(ds: PairDataset, indices: np.ndarray, epoch: int, num_workers: int):
    """Iterator over the samples of ``indices`` (in order). With workers, the next pairs are prepared in
    other processes while a step runs; a sample depends only on (seed, epoch, index), so the result
    is the same either way."""
    if num_workers <= 0:
        return (ds.load(int(i), epoch) for i in indices)
    loader = torch.utils.data.DataLoader(
        _OrderedPairs(ds, indices, epoch),
        batch_size=None,
        shuffle=False,
        num_workers=num_workers,
        collate_fn=_as_is,
        worker_init_fn=_one_thread_worker,
        prefetch_factor=2,
    )
    return iter(loader)


def freeze_image_backbone(matcher: torch.nn.Module) -> int:
    """Stop the gradient of every parameter of ``matcher.image_backbone`` (``TrainConfig.freeze_image_backbone``);
    returns how many parameters that is. Adam skips parameters without a gradient, so they keep their values."""
    params = list(matcher.image_backbone.parameters())
    for p in params:
        p.requires_grad_(False)
    return sum(p.numel() for p in params)


def make_optimizer(model: torch.nn.Module, tcfg: TrainConfig) -> torch.optim.Adam:
    """Adam over all parameters (lr, weight decay of ``tcfg``), fused: one kernel over all ~530 parameter
    tensors of ``lite`` instead of a loop (which cost ~30 ms of a ~0.4 s step on the CPU); the same update up
    to float rounding."""
    return torch.optim.Adam(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay, fused=True)


def make_scheduler(opt: torch.optim.Optimizer, tcfg: TrainConfig) -> torch.optim.lr_scheduler.ExponentialLR:
    """The lr schedule: ``tcfg.lr`` times ``tcfg.lr_decay`` per completed epoch."""
    return torch.optim.lr_scheduler.ExponentialLR(opt, gamma=tcfg.lr_decay)


def _gradients_finite(model: torch.nn.Module) -> bool:
    """False when any gradient holds a NaN/Inf: their total 2-norm (one foreach kernel, not ~530 checks) is not
    finite (it would also be for a finite gradient beyond ~1e19 per element, a diverged run all the same)."""
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    return not grads or bool(torch.isfinite(torch.nn.utils.get_total_norm(grads)))


def _to_float_dict(d: dict[str, Any]) -> dict[str, float]:
    return {k: float(v.detach()) if torch.is_tensor(v) else float(v) for k, v in d.items()}


# ---------------------------------------------------------------------- validation
@torch.no_grad()
def validate(
    model: M23DTrainModel,
    dataset: PairDataset,
    device: torch.device,
    use_depth: bool = False,
    seed: int = 0,
) -> dict[str, float]:
    """IR / FMR / RR (and RRE / RTE, validation coarse loss) of the eager matcher on a split.

    The matcher's outputs go through the runtime's numpy coarse/fine matching and
    PnP (``m23d_infer.postprocess``) and the published metrics (``m23d_infer.metrics``,
    per scene then across scenes). Without ``use_depth`` every image node is a
    candidate, as at inference on an RGB image; the depth is always used by IR.
    """
    cfg = model.cfg
    was_training = model.training
    model.eval()
    metrics, scenes, losses = [], [], []
    try:
        for i in range(len(dataset)):
            s = dataset.load(i, 0).to(device)
            img_coarse, img_fine, pcd_coarse, pcd_fine = model.matcher(*s.graph_inputs())
            losses.append(float(coarse_matching_loss(img_coarse, pcd_coarse, s.coarse_gt, model.tcfg)))
            img_valid = s.img_node_valid if use_depth else None
            coarse = coarse_match(
                img_coarse.cpu().numpy(), pcd_coarse.cpu().numpy(), img_valid, s.point_patches.node_valid, cfg.matching
            )
            fine = fine_match(
                img_fine[0].cpu().numpy(),
                pcd_fine.cpu().numpy(),
                coarse,
                s.image_patches,
                s.point_patches,
                cfg.matching,
            )
            points0 = s.pyramid.points[0]
            matched = points0[fine.point_indices]
            pnp = solve_pnp(fine.pixels, matched, s.K, None, cfg.matching, seed)
            T_est = pnp.T_cam_from_cloud if pnp.success else None
            metrics.append(pair_metrics(fine.pixels, matched, T_est, s.T_cam_from_cloud, points0, s.depth, s.K))
            scenes.append(s.scene_name)
    finally:
        model.train(was_training)
    _, mean = aggregate(scenes, metrics)
    return {
        "pairs": float(mean.pairs),
        "IR": mean.ir,
        "FMR": mean.fmr,
        "RR": mean.rr,
        "RRE_deg": mean.rre_deg,
        "RTE_m": mean.rte_m,
        "val_L_coarse": float(np.mean(losses)),
        "correspondences": float(np.mean([m.num_correspondences for m in metrics])),
    }


# ---------------------------------------------------------------------- checkpoints
def _rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "python": list(random.getstate()[1])}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    if "torch" in state:
        torch.set_rng_state(state["torch"])
    if "python" in state:
        random.setstate((3, tuple(int(v) for v in state["python"]), None))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


@dataclass
class _Progress:
    step: int = 0  # optimiser steps done
    epoch: int = 0  # current epoch
    position: int = 0  # pairs of the current epoch done
    reward_baseline: float | None = None


@contextmanager
def _stop_requests():
    """While active, Ctrl-C / SIGTERM only set a flag, checked between steps, so that an
    interrupted run saves a consistent checkpoint (main thread only; elsewhere a no-op)."""
    flag = {"stop": False}
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum, frame):
        if flag["stop"]:  # a second Ctrl-C stops at once
            raise KeyboardInterrupt
        flag["stop"] = True

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


def _save(
    out: Path,
    model: M23DTrainModel,
    limits,
    tcfg: TrainConfig,
    opt,
    sched,
    prog: _Progress,
    provenance: dict,
    keep_step_file: bool = True,
) -> Path:
    train_state = {
        "version": TRAIN_STATE_VERSION,
        "train_config": tcfg.to_dict(),
        "aux_model": {k: v.detach().cpu() for k, v in model.aux.state_dict().items()},
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "step": prog.step,
        "epoch": prog.epoch,
        "position": prog.position,
        "reward_baseline": prog.reward_baseline,
        "rng": _rng_state(),
    }
    prov = dict(provenance)
    prov.update(
        {
            "steps": prog.step,
            "epochs_completed": prog.epoch,
            "mask_strategy": tcfg.mask_strategy,
            "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
    )
    prov["total_steps"] = prog.step + init_steps(provenance)
    last = out / LAST
    save_checkpoint(last, model.matcher, limits, provenance=prov, train_state=train_state)  # atomic
    if keep_step_file:
        ckdir = out / "checkpoints"
        ckdir.mkdir(parents=True, exist_ok=True)
        step_file = ckdir / f"step-{prog.step:08d}.pt"
        tmp = step_file.with_name(step_file.name + ".tmp")
        shutil.copyfile(last, tmp)
        os.replace(tmp, step_file)
        if tcfg.keep_checkpoints > 0:
            old = sorted(ckdir.glob("step-*.pt"))[: -tcfg.keep_checkpoints]
            for f in old:
                f.unlink(missing_ok=True)
    return last


def init_steps(provenance: dict) -> int:
    """Training steps behind a run's initial weights: 0 for a run from scratch, else those of its
    ``--init-from`` checkpoint (``total_steps``, or ``step`` in records written before it existed)."""
    init = provenance.get("init_from") or {}
    return int(init.get("total_steps") or init.get("step") or 0)


def _resume_path(resume: str | os.PathLike) -> Path:
    p = Path(resume)
    if p.is_dir():
        p = p / LAST
    if not p.is_file():
        raise TrainingError(f"cannot resume: checkpoint {p} does not exist")
    return p


#: TrainConfig fields a resume may change (the rest must equal the checkpoint's).
RESUME_OVERRIDABLE = (
    "epochs",
    "max_steps",
    "checkpoint_every",
    "keep_checkpoints",
    "device",
    "num_threads",
    "num_workers",
    "progress",
    "max_val_pairs",
)


def _merge_resumed(saved: TrainConfig, requested: TrainConfig | None) -> TrainConfig:
    """The saved config with the requested ``RESUME_OVERRIDABLE`` fields; any other difference is an error."""
    if requested is None:
        return saved
    a, b = saved.to_dict(), requested.to_dict()
    fixed = {k: (a[k], b[k]) for k in a if k not in RESUME_OVERRIDABLE and a[k] != b[k]}
    if fixed:
        raise ConfigError(
            "cannot resume: a resumed run continues exactly, but these settings differ from the checkpoint's: "
            + ", ".join(f"{k}={x!r} (requested {y!r})" for k, (x, y) in sorted(fixed.items()))
        )
    return saved.replace(**{k: b[k] for k in RESUME_OVERRIDABLE})


def _check_same_network(ckpt, cfg: MatcherConfig, verb: str) -> None:
    """ConfigError unless the checkpoint's network config equals ``cfg`` (inference-time matching settings aside)."""
    saved, wanted = ckpt.config.to_dict(), cfg.to_dict()
    differ = sorted(k for k in saved if k != "matching" and saved[k] != wanted[k])
    if differ:
        raise ConfigError(
            f"cannot {verb}: the checkpoint was trained with config {ckpt.config.name!r}, which differs from the "
            f"requested {cfg.name!r} in {', '.join(differ)} (pass the same --config)"
        )


def _load_training_heads(model: "M23DTrainModel", init, init_from) -> str:
    """Load the init checkpoint's MAE/RL weights into ``model.aux`` when they fit; returns what happened."""
    state = (init.train_state or {}).get("aux_model")
    if not state:
        return f"started from the matcher of {init_from}; its checkpoint has no MAE/RL weights (fresh ones)"
    try:
        model.aux.load_state_dict(state, strict=True)
    except RuntimeError:
        return f"started from the matcher of {init_from}; its MAE/RL parts differ from this run's (fresh ones)"
    return f"started from the matcher and MAE/RL weights of {init_from} (new optimiser, schedule and step count)"


def copy_matching_weights(
    src: torch.nn.Module, dst: torch.nn.Module, skip: tuple[str, ...] = ()
) -> tuple[int, list[str]]:
    """Copy every ``src`` tensor whose name and shape ``dst`` shares, except names starting with a ``skip``
    prefix; returns (number copied, dst names not copied)."""
    source = {k: v for k, v in src.state_dict().items() if not k.startswith(skip)} if skip else src.state_dict()
    target = dst.state_dict()
    same = {k: v for k, v in source.items() if k in target and target[k].shape == v.shape}
    dst.load_state_dict({**target, **same})
    return len(same), sorted(set(target) - set(same))


def _prefixes(names: list[str], depth: int = 2) -> str:
    return ", ".join(sorted({".".join(n.split(".")[:depth]) for n in names})) or "none"


def restore_training_state(ckpt, model: "M23DTrainModel", opt, sched) -> _Progress:
    """Load a resumable checkpoint's MAE/RL weights, Adam state and lr schedule into a freshly built
    ``model`` (whose matcher is the checkpoint's), ``opt`` (:func:`make_optimizer`) and ``sched``; returns
    where the run stopped (step, epoch, position in the epoch, RL reward baseline). ConfigError when the
    state does not fit."""
    ts = ckpt.train_state
    try:
        model.aux.load_state_dict(ts["aux_model"], strict=True)
        opt.load_state_dict(ts["optimizer"])
        for group in opt.param_groups:  # a saved group brings its own flag (None in runs saved before fused)
            group["fused"] = True
        sched.load_state_dict(ts["scheduler"])
    except (RuntimeError, ValueError, KeyError) as exc:
        raise ConfigError(f"cannot resume: the checkpoint's training state does not fit this model: {exc}") from None
    return _Progress(int(ts["step"]), int(ts["epoch"]), int(ts["position"]), ts.get("reward_baseline"))


def resumed_train_config(resume: str | os.PathLike) -> TrainConfig:
    """The TrainConfig stored in a checkpoint (file or run folder), to build a resume request from."""
    ckpt = load_checkpoint(_resume_path(resume))
    ts = ckpt.train_state
    if not isinstance(ts, dict) or "train_config" not in ts:
        raise ConfigError(f"cannot resume from {resume}: it holds no training state; it can only be exported")
    return TrainConfig.from_dict(ts["train_config"])


def _truncate_log(path: Path, step: int) -> None:
    """Drop log lines of steps after ``step`` (written by a run that was interrupted after its last checkpoint)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if int(json.loads(line).get("step", 0)) <= step:
                keep.append(line)
        except (ValueError, AttributeError):
            continue
    path.write_text("".join(k + "\n" for k in keep))


# ---------------------------------------------------------------------- the loop
def train(
    data: str | os.PathLike,
    out: str | os.PathLike,
    config: str | MatcherConfig = "small",
    train_cfg: TrainConfig | None = None,
    resume: str | os.PathLike | None = None,
    log: Callable[[str], None] | None = None,
    init_from: str | os.PathLike | None = None,
    init_partial: bool = False,
) -> TrainResult:
    """Train (or continue training) the matcher with the full M23D objective.

    Args:
        data: metadata folder holding ``train.pkl`` (and optionally ``val.pkl``), or a
            ``.../metadata`` parent (2D3D-MATR layout).
        out: run folder (logs, checkpoints).
        config: matcher preset name or config.
        train_cfg: training settings (default ``TrainConfig()``).
        resume: a checkpoint file or run folder (its ``last.pt``) to continue from. With
            ``train_cfg`` None the checkpoint's settings are used; otherwise ``train_cfg`` may
            differ from them only in ``RESUME_OVERRIDABLE`` (epochs, max_steps, ...); see
            ``resumed_train_config``.
        log: called with one-line messages (default: print to stderr when progress is on).
        init_from: a checkpoint file or run folder whose weights start a *new* run (fine-tuning,
            e.g. on more data or with another schedule): the matcher, its neighbour limits and,
            when this run trains the same MAE/RL parts, their weights; a fresh optimiser,
            schedule and step count, and any ``train_cfg``. The run's provenance records it.
        init_partial: with ``init_from``, the requested network may differ from the checkpoint's (e.g. another
            image encoder): every tensor whose name and shape match is copied, the rest starts fresh
            (a pretrained encoder from its wheel). The point side must be the same (its neighbour limits carry).

    Returns:
        TrainResult.

    Raises:
        ConfigError: unknown config name, incompatible resume / init_from, both given.
        DataError: no training split / an empty split.
        TrainingError: a loss became NaN/Inf (after saving the last good state).
    """
    import sys

    cfg = get_config(config) if isinstance(config, str) else config
    # GT radii in this config's units, before a resume compares them (written into train_config.json and checkpoints)
    if train_cfg is not None:
        train_cfg = train_cfg.resolve(cfg)
    tcfg = train_cfg or TrainConfig().resolve(cfg)
    out = Path(out)
    train_pkl = require_split(data, "train")
    val_pkl = find_split(data, "val")

    if resume is not None and init_from is not None:
        raise ConfigError(
            "pass either resume (continue a run) or init_from (start a new run from its weights), not both"
        )
    ckpt = init = None
    if init_from is not None:
        init_path = _resume_path(init_from)
        init = load_checkpoint(init_path)
        if not init_partial:
            _check_same_network(init, cfg, "start from")
        elif init.config.points != cfg.points:
            raise ConfigError(f"cannot start partly from {init_path}: its point backbone differs from {cfg.name!r}'s")
    if resume is not None:
        ckpt = load_checkpoint(_resume_path(resume))
        _check_same_network(ckpt, cfg, "resume")
        ts = ckpt.train_state
        if not isinstance(ts, dict) or "train_config" not in ts or ts.get("version") != TRAIN_STATE_VERSION:
            raise ConfigError(
                "cannot resume: the checkpoint holds no (compatible) training state; it can only be exported"
            )
        tcfg = _merge_resumed(TrainConfig.from_dict(ts["train_config"]), train_cfg)
    say = log or ((lambda m: print(m, file=sys.stderr)) if tcfg.progress else (lambda m: None))

    train_ds = PairDataset(train_pkl, cfg, tcfg, augment=True)
    val_ds = PairDataset(val_pkl, cfg, tcfg, augment=False, max_pairs=tcfg.max_val_pairs) if val_pkl else None
    if ckpt is not None or init is not None:
        limits = (ckpt or init).neighbor_limits
    else:
        limits = calibrate_neighbor_limits(train_ds.calibration_clouds(tcfg.calibration_pairs), cfg.points)
        say(f"neighbour limits calibrated on {min(len(train_ds), tcfg.calibration_pairs)} training clouds: {limits}")
    train_ds.neighbor_limits = limits
    if val_ds is not None:
        val_ds.neighbor_limits = limits

    device = resolve_device(tcfg.device)
    if tcfg.num_threads is not None:
        torch.set_num_threads(int(tcfg.num_threads))
    torch.manual_seed(tcfg.seed)
    random.seed(tcfg.seed)
    if ckpt is not None:
        matcher = ckpt.matcher
    elif init is not None and not init_partial:
        matcher = init.matcher
    else:
        matcher = build_matcher(cfg, pretrained=True)
        if init is not None:
            # another image encoder: none of its tensors carry over, unless it extends the checkpoint's
            same_family = cfg.image.encoder.startswith(init.config.image.encoder)
            skip = () if init.config.image == cfg.image or same_family else ("image_backbone.",)
            copied, fresh = copy_matching_weights(init.matcher, matcher, skip=skip)
            say(
                f"copied {copied} tensors from {init_from}; {len(fresh)} are this network's own "
                f"(pretrained or fresh: {_prefixes(fresh)})"
            )
    # the network is the checkpoint's; the inference-time matching settings (acceptance rule, PnP, ...) are the
    # requested config's, so that they travel with the new checkpoints and the models exported from them
    matcher.cfg = matcher.cfg.replace(matching=cfg.matching)
    model = M23DTrainModel(matcher, cfg, tcfg).to(device)
    if init is not None:
        say(_load_training_heads(model, init, init_from))
    if tcfg.freeze_image_backbone:
        say(f"image backbone frozen ({freeze_image_backbone(model.matcher):,} parameters)")
    model.train()
    opt = make_optimizer(model, tcfg)
    sched = make_scheduler(opt, tcfg)
    prog = _Progress()
    out.mkdir(parents=True, exist_ok=True)
    train_log, val_log = out / "train_log.jsonl", out / "val_log.jsonl"
    if ckpt is not None:
        prog = restore_training_state(ckpt, model, opt, sched)
        _set_rng_state(ckpt.train_state.get("rng", {}))
        _truncate_log(train_log, prog.step)
        say(f"resumed from {resume} at step {prog.step} (epoch {prog.epoch}, pair {prog.position})")
    provenance = {
        "trained_by": "m23d train",
        "train_data": str(train_pkl),
        "train_pairs": len(train_ds),
        "seed": tcfg.seed,
        "train_config": tcfg.to_dict(),
    }
    if init is not None:
        provenance["init_from"] = {
            "checkpoint": str(init_path),
            "step": (init.train_state or {}).get("step"),
            # steps behind those weights, counting the runs the init run itself started from
            "total_steps": init.provenance.get("total_steps", (init.train_state or {}).get("step")),
            "train_data": init.provenance.get("train_data"),
            **({"init_from": init.provenance["init_from"]} if "init_from" in init.provenance else {}),
        }
    if ckpt is not None and "init_from" in ckpt.provenance:
        provenance["init_from"] = ckpt.provenance["init_from"]
    record = {"matcher": cfg.to_dict(), "train": tcfg.to_dict()}
    if "init_from" in provenance:  # a fine-tuned run: where its weights came from (its steps count from 0)
        record["init_from"] = provenance["init_from"]
    (out / "train_config.json").write_text(json.dumps(record, indent=2))

    # An epoch is a fresh random draw of `epoch_pairs` pairs (the whole split by default), so that the
    # per-epoch schedule (lr decay, MAE start, RL warm-up, validation) also works on CPU budgets.
    n = len(train_ds) if tcfg.epoch_pairs is None else min(tcfg.epoch_pairs, len(train_ds))
    total_steps = tcfg.epochs * n if tcfg.max_steps is None else min(tcfg.epochs * n, tcfg.max_steps)
    validation: list[dict] = []
    last_terms: dict[str, float] = {}
    step_times: list[float] = []

    def save(keep_step_file: bool = True) -> Path:
        return _save(out, model, limits, tcfg, opt, sched, prog, provenance, keep_step_file)

    interrupted = False
    with (
        _stop_requests() as stop,
        progress_bar(total=total_steps, desc=f"train {cfg.name}", unit="step", enabled=tcfg.progress) as bar,
    ):
        bar.update(min(prog.step, total_steps))
        while prog.epoch < tcfg.epochs and prog.step < total_steps and not interrupted:
            order = _epoch_order(tcfg.seed, prog.epoch, len(train_ds))[:n]
            samples = _epoch_samples(train_ds, order[prog.position : n], prog.epoch, tcfg.num_workers)
            while prog.position < n and prog.step < total_steps:
                if stop["stop"]:
                    interrupted = True
                    say(f"interrupted after step {prog.step}: saving; continue with --resume {out}")
                    break
                t0 = time.perf_counter()
                index = int(order[prog.position])
                sample = next(samples).to(device)
                if sample.index != index:  # the loaders must follow the epoch order exactly
                    raise RuntimeError(f"data order broken: expected pair {index}, got {sample.index}")
                ctx = StepContext(prog.epoch, prog.step, _step_generator(tcfg.seed, prog.step), prog.reward_baseline)
                result = model(sample, ctx)
                bad = finite_terms(result.terms)
                if bad is None:
                    opt.zero_grad(set_to_none=True)
                    result.loss.backward()
                    if not _gradients_finite(model):
                        bad = "gradient"
                if bad is not None:
                    path = save(keep_step_file=False)
                    what = (
                        "a gradient became NaN/Inf"
                        if bad == "gradient"
                        else (f"loss term {bad!r} became {float(result.terms[bad].detach())}")
                    )
                    raise TrainingError(
                        f"{what} at step {prog.step} (epoch {prog.epoch}, pair {index} {sample.scene_name}); the last "
                        f"good state (after step {prog.step}) is saved in {path}"
                    )
                opt.step()
                if result.reward is not None:
                    m = tcfg.rl_baseline_momentum
                    b = prog.reward_baseline
                    prog.reward_baseline = result.reward if b is None else m * b + (1 - m) * result.reward
                prog.step += 1
                prog.position += 1
                dt = time.perf_counter() - t0
                step_times.append(dt)
                last_terms = _to_float_dict(result.terms)
                row = {
                    "step": prog.step,
                    "epoch": prog.epoch,
                    "pair": index,
                    "lr": opt.param_groups[0]["lr"],
                    "seconds": dt,
                    **last_terms,
                    **result.stats,
                }
                with open(train_log, "a") as f:
                    f.write(json.dumps(row) + "\n")
                bar.update(1)
                bar.set_postfix_str(" ".join(f"{k}={last_terms[k]:.3f}" for k in LOSS_TERMS if k in last_terms))
                if prog.position >= n:  # end of epoch
                    sched.step()
                    prog.epoch += 1
                    prog.position = 0
                    if val_ds is not None:
                        v = validate(model, val_ds, device, tcfg.val_use_depth, tcfg.seed)
                        v = {"epoch": prog.epoch, "step": prog.step, **v}
                        validation.append(v)
                        provenance["validation"] = v  # the latest validation travels with the checkpoint
                        with open(val_log, "a") as f:
                            f.write(json.dumps(v) + "\n")
                        say(f"epoch {prog.epoch}: IR {v['IR']:.3f}  FMR {v['FMR']:.3f}  RR {v['RR']:.3f}")
                    save()
                    break  # the next epoch draws its own pairs (outer loop)
                elif prog.step % tcfg.checkpoint_every == 0:
                    save()
    final = save()
    return TrainResult(
        checkpoint=final,
        step=prog.step,
        epoch=prog.epoch,
        last_terms=last_terms,
        validation=validation,
        neighbor_limits=tuple(limits),
        seconds_per_step=float(np.mean(step_times)) if step_times else float("nan"),
        interrupted=interrupted,
    )
