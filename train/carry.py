"""The lean copy of a run's state that the repository carries between sessions (checkpoints/README.md).

It is ``last.pt`` without Adam's moment estimates (two tensors per parameter, ~2/3 of the file): weights,
MAE/RL weights, lr schedule, step, epoch, data position and RNG states stay. A run resumed from it is the
same run except that Adam's moments start again from zero (with their bias correction).

    python -m m23d.train.carry runs/lite-m23d/last.pt checkpoints/lite-m23d-last.pt
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch


def write_lean_copy(src: str | os.PathLike, dst: str | os.PathLike) -> int:
    """Write ``src`` (a resumable checkpoint) to ``dst`` without the optimiser's per-parameter state
    (atomically); returns the step it holds."""
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    ts = ckpt.get("train_state")
    if not isinstance(ts, dict) or "optimizer" not in ts:
        raise SystemExit(f"error: {src} holds no training state to carry")
    ts["optimizer"]["state"] = {}
    dst = Path(dst)
    tmp = dst.with_name(dst.name + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, dst)
    return int(ts["step"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", help="a run's last.pt")
    p.add_argument("dst", help="where the lean copy goes")
    args = p.parse_args(argv)
    print(f"carried state at step {write_lean_copy(args.src, args.dst)} -> {args.dst}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
