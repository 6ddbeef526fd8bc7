"""Compare checkpoints (e.g. one per image encoder, trained for the same steps) on the same val pairs.

    python bench/compare_encoders.py runs/cmp-lite/last.pt runs/cmp-xfeat/last.pt runs/cmp-effnet/last.pt \
        --split synth=datasets/synth-v1w/metadata/val.pkl --split real=datasets/real/metadata/val.pkl \
        --max-pairs 60 --json docs/training/encoders.json

Every checkpoint is validated with the trainer's own ``validate`` (eager matcher, the runtime's matching
and PnP, the published metrics; no depth at inference) on every split, on the same pairs (``--max-pairs``
evenly spaced over a split). Prints one Markdown table: encoder, steps, trainable / frozen parameters,
and IR / FMR / RR / coarse loss per split.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def evaluate(checkpoint: str, splits: dict[str, str], max_pairs: int | None) -> dict:
    from m23d.models import load_checkpoint
    from m23d.train.config import TrainConfig
    from m23d.train.dataset import PairDataset
    from m23d.train.trainer import validate
    from m23d.train.wrapper import M23DTrainModel

    ckpt = load_checkpoint(checkpoint)
    cfg = ckpt.matcher.cfg
    tcfg = TrainConfig.of_checkpoint(ckpt).resolve(cfg)
    model = M23DTrainModel(ckpt.matcher, cfg, tcfg.replace(mask_strategy="none"))
    params = list(ckpt.matcher.parameters())
    row = {
        "checkpoint": checkpoint,
        "config": cfg.name,
        "encoder": cfg.image.encoder,
        "steps": (ckpt.train_state or {}).get("step"),
        "total_steps": ckpt.provenance.get("total_steps"),
        "trainable_params": sum(p.numel() for p in params if p.requires_grad),
        "frozen_params": sum(p.numel() for p in params if not p.requires_grad),
    }
    for name, pkl in splits.items():
        ds = PairDataset(pkl, cfg, tcfg, ckpt.neighbor_limits, augment=False, max_pairs=max_pairs)
        t0 = time.perf_counter()
        with torch.no_grad():
            row[name] = validate(model, ds, torch.device("cpu"))
        row[name]["seconds"] = round(time.perf_counter() - t0, 1)
    return row


def table(rows: list[dict], splits: list[str]) -> str:
    head = (
        "| config (encoder) | steps | trainable / frozen params | "
        + " | ".join(f"{s} IR / FMR / RR (%) | {s} L_coarse" for s in splits)
        + " |"
    )
    lines = [head, "|" + " --- |" * (3 + 2 * len(splits))]
    for r in rows:
        cells = [
            f"{r['config']} ({r['encoder']})",
            str(r["steps"]),
            f"{r['trainable_params'] / 1e6:.2f} M / {r['frozen_params'] / 1e6:.2f} M",
        ]
        for s in splits:
            m = r[s]
            cells += [f"{100 * m['IR']:.1f} / {100 * m['FMR']:.1f} / {100 * m['RR']:.1f}", f"{m['val_L_coarse']:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--split", action="append", required=True, help="NAME=PATH/TO/split.pkl (repeatable)")
    ap.add_argument("--max-pairs", type=int, default=60, help="pairs per split, evenly spaced (every scene)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args(argv)
    splits = {}
    for item in args.split:
        name, sep, path = item.partition("=")
        if not sep or not name or not Path(path).is_file():
            ap.error(f"--split takes NAME=PATH to an existing split pickle, got {item!r}")
        splits[name] = path
    torch.set_num_threads(args.threads)
    rows = [evaluate(c, splits, args.max_pairs) for c in args.checkpoints]
    print(table(rows, list(splits)))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
