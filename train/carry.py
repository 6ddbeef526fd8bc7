"""The lean copy of a run's state that the repository carries between sessions (checkpoints/README.md).

It is ``last.pt`` without Adam's moment estimates (two tensors per parameter, ~2/3 of the file): weights,
MAE/RL weights, lr schedule, step, epoch, data position and RNG states stay. A run resumed from it is the
same run except that Adam's moments start again from zero (with their bias correction).

    python -m m23d.train.carry runs/lite-m23d/last.pt checkpoints/lite-m23d-last.pt
"""

from __future__ import annotations

import argparse
import os
import sys

from m23d.models.checkpoint import load_checkpoint, save_checkpoint
from m23d_infer.errors import M23DError, TrainingError


def write_lean_copy(src: str | os.PathLike, dst: str | os.PathLike) -> int:
    """Write ``src`` (a resumable checkpoint) to ``dst`` without the optimiser's per-parameter state
    (atomically); returns the step it holds.

    Raises:
        InputFileError, ModelFormatError: ``src`` is missing or no m23d checkpoint (``load_checkpoint``).
        TrainingError: ``src`` holds no training state (an export-only checkpoint).
    """
    ckpt = load_checkpoint(src)
    ts = ckpt.train_state
    if not isinstance(ts, dict) or "optimizer" not in ts:
        raise TrainingError(f"{src} holds no training state to carry; pass a run's last.pt")
    lean = {**ts, "optimizer": {**ts["optimizer"], "state": {}}}
    save_checkpoint(dst, ckpt.matcher, ckpt.neighbor_limits, ckpt.provenance, lean)
    return int(ts["step"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", help="a run's last.pt")
    p.add_argument("dst", help="where the lean copy goes")
    args = p.parse_args(argv)
    try:
        step = write_lean_copy(args.src, args.dst)
    except M23DError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"carried state at step {step} -> {args.dst}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
