"""How much better a checkpoint does on the scenes it trained on than on held-out ones.

    python -m m23d.train.generalisation runs/lite-m23d/last.pt --data datasets/synth-v1w/metadata --pairs 60

Runs ``m23d.train.trainer.validate`` (eval mode, no augmentation, the runtime's matching, PnP and
published metrics, and the coarse loss) on ``pairs`` evenly spread pairs of the train split and of the
val split, and prints both, with their difference. A training loss that falls while the val loss does
not says little by itself (the training loss is measured with augmentation and masking); this compares
like with like.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from m23d.train.report_cli import run_report

__all__ = ["generalisation", "main"]

REPORTED = ("IR", "FMR", "RR", "RRE_deg", "RTE_m", "val_L_coarse", "correspondences")


def generalisation(checkpoint: str | Path, data: str | Path, pairs: int = 60, splits=("train", "val")) -> dict:
    """``validate`` on ``pairs`` spread pairs of each split of the metadata folder ``data``.

    Returns ``{"step": int | None, "pairs": pairs, "<split>": {metric: value}, ...}``; IR / FMR / RR are
    fractions, RRE in degrees, RTE in metres (camera from cloud).
    """
    from m23d.models import load_checkpoint
    from m23d.train.config import TrainConfig
    from m23d.train.dataset import PairDataset, require_split
    from m23d.train.trainer import validate
    from m23d.train.wrapper import M23DTrainModel

    ck = load_checkpoint(checkpoint)
    cfg = ck.config
    tcfg = TrainConfig.of_checkpoint(ck)
    model = M23DTrainModel(ck.matcher, cfg, tcfg)
    report: dict = {"step": (ck.train_state or {}).get("step"), "pairs": pairs}
    for split in splits:
        ds = PairDataset(
            require_split(data, split), cfg, tcfg, neighbor_limits=ck.neighbor_limits, augment=False, max_pairs=pairs
        )
        report[split] = validate(model, ds, torch.device("cpu"), tcfg.val_use_depth, tcfg.seed)
    return report


def format_report(report: dict, splits=("train", "val")) -> str:
    """A table of ``REPORTED`` for two splits of a :func:`generalisation` report, and their difference."""
    a, b = splits
    lines = [f"step {report['step']}, {report['pairs']} pairs per split", f"{'':16} {a:>9} {b:>9} {'diff':>9}"]
    for k in REPORTED:
        x, y = report[a][k], report[b][k]
        lines.append(f"{k:16} {x:9.4f} {y:9.4f} {x - y:+9.4f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--data", required=True, help="metadata folder holding train.pkl and val.pkl")
    p.add_argument("--pairs", type=int, default=60, help="pairs per split, evenly spread")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default=None, help="also write the JSON report here")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    return run_report(lambda: generalisation(args.checkpoint, args.data, args.pairs), format_report, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
