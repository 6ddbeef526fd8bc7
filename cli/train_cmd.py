"""`m23d train`: train the matcher with the full M23D objective (registered by cli/app.py)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

from m23d.cli.choices import MaskStrategy, Preset, value
from m23d.cli.common import user_errors


def _parse_set(items: List[str]) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise typer.BadParameter(f"--set takes KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


@user_errors
def train(
    config: Preset = typer.Option(
        Preset("lite"),
        "--config",
        "-c",
        metavar="PRESET",
        help=f"Matcher preset, one of {', '.join(p.value for p in Preset)} (lite: the bundled model's).",
    ),
    data: Path = typer.Option(
        ..., "--data", "-d", help="Metadata folder with train.pkl (and val.pkl), 2D3D-MATR format."
    ),
    out: Path = typer.Option(..., "--out", "-o", help="Run folder: logs, checkpoints (last.pt)."),
    epochs: Optional[int] = typer.Option(None, "--epochs", help="Epochs (default 40)."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="Stop after this many optimiser steps."),
    mask_strategy: Optional[MaskStrategy] = typer.Option(
        None, "--mask-strategy", help="Table V: none is the 2D3D-MATR baseline (default: srlm).", show_default=False
    ),
    resume: Optional[Path] = typer.Option(
        None, "--resume", help="Continue from a checkpoint or run folder (its last.pt)."
    ),
    init_from: Optional[Path] = typer.Option(
        None,
        "--init-from",
        help="Start a new run from the weights of a checkpoint or run folder (fine-tuning: its settings are the "
        "defaults, any may change; fresh optimiser, schedule and step count).",
    ),
    init_partial: bool = typer.Option(
        False,
        "--init-partial",
        help="With --init-from: copy only the tensors this --config shares with it (e.g. all but a new image "
        "encoder); the rest is pretrained or fresh.",
    ),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of weights, data order, augmentation, masks."),
    image_mae: Optional[bool] = typer.Option(None, "--image-mae/--no-image-mae", help="Table IV: the image MAE."),
    point_mae: Optional[bool] = typer.Option(None, "--point-mae/--no-point-mae", help="Table IV: the point MAE."),
    cross_modal: Optional[bool] = typer.Option(
        None, "--cross-modal/--no-cross-modal", help="Table IV: point-guided image reconstruction."
    ),
    lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate (default 1e-4)."),
    rl_warmup_epochs: Optional[int] = typer.Option(
        None, "--rl-warmup-epochs", help="Epochs before the policy acts (20)."
    ),
    imae_start_epoch: Optional[int] = typer.Option(None, "--imae-start-epoch", help="Epoch the image MAE starts (1)."),
    points_cap: Optional[int] = typer.Option(None, "--points-cap", help="Stage-0 points per cloud (30000)."),
    checkpoint_every: Optional[int] = typer.Option(None, "--checkpoint-every", help="Steps between checkpoints (500)."),
    epoch_pairs: Optional[int] = typer.Option(
        None, "--epoch-pairs", help="Pairs per epoch, drawn at random (default: all)."
    ),
    max_val_pairs: Optional[int] = typer.Option(
        None, "--max-val-pairs", help="Validate on at most this many pairs, evenly spaced over the split (every scene)."
    ),
    device: Optional[str] = typer.Option(None, "--device", help="auto (CUDA when available) | cpu | cuda | cuda:N."),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch CPU threads (1 is fastest on a busy CPU)."),
    workers: Optional[int] = typer.Option(
        None, "--workers", help="Processes preparing the next pairs during each step (default 0: none)."
    ),
    set_: List[str] = typer.Option([], "--set", help="Any TrainConfig field as KEY=VALUE (JSON value); repeatable."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bar with live losses."),
) -> None:
    """Train the matcher (circle losses + ID-MAE + SRLM); checkpoints export with `m23d export`."""
    from m23d.train.config import TrainConfig
    from m23d.train.trainer import resumed_train_config
    from m23d.train.trainer import train as run

    changes = {
        k: v
        for k, v in {
            "epochs": epochs,
            "max_steps": max_steps,
            "mask_strategy": value(mask_strategy),
            "seed": seed,
            "image_mae": image_mae,
            "point_mae": point_mae,
            "cross_modal": cross_modal,
            "lr": lr,
            "rl_warmup_epochs": rl_warmup_epochs,
            "imae_start_epoch": imae_start_epoch,
            "points_cap": points_cap,
            "checkpoint_every": checkpoint_every,
            "max_val_pairs": max_val_pairs,
            "epoch_pairs": epoch_pairs,
            "device": device,
            "num_threads": threads,
            "num_workers": workers,
        }.items()
        if v is not None
    }
    changes.update(_parse_set(set_))
    changes["progress"] = progress
    start = resume if resume is not None else init_from
    base = resumed_train_config(start) if start is not None else TrainConfig()
    train_cfg = base.replace(**changes)
    result = run(
        data,
        out,
        config=value(config),
        train_cfg=train_cfg,
        resume=resume,
        init_from=init_from,
        init_partial=init_partial,
    )
    summary = {
        "checkpoint": str(result.checkpoint),
        "steps": result.step,
        "interrupted": result.interrupted,
        "epochs_completed": result.epoch,
        "seconds_per_step": result.seconds_per_step,
        "neighbor_limits": list(result.neighbor_limits),
        "last_losses": result.last_terms,
        "last_validation": result.validation[-1] if result.validation else None,
    }
    typer.echo(json.dumps(summary, indent=2))
