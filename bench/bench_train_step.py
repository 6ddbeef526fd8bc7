"""Wall time of one training step (forward, backward, optimiser) on real training pairs.

    python bench/bench_train_step.py --data datasets/synth-v1w/metadata --checkpoint runs/lite-none-c/last.pt
    python bench/bench_train_step.py --data datasets/synth-v1w/metadata --config lite --mask-strategy srlm
    options: --steps 20 (timed)  --warmup 2  --threads 1 --threads 2 (one measurement each)  --epoch 0
             --json OUT

The pairs are loaded (augmented, as in training) before the clock starts, so the steps measure the
network and its losses only; the loading time per pair is printed separately (in training it runs in
a worker process, on the same cores). With --checkpoint the step starts from its weights, training
settings and neighbour limits (the losses and matches of a trained model); otherwise from a random
``--config`` model with limits calibrated on the first pairs. The same pairs and step seeds are used
for every --threads value. Needs torch (the training extra).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def build(args):
    from m23d.models import build_matcher, load_checkpoint
    from m23d.train.config import TrainConfig
    from m23d.train.dataset import PairDataset, require_split
    from m23d.train.wrapper import M23DTrainModel
    from m23d_infer.config import get_config
    from m23d_infer.preprocess.pyramid import calibrate_neighbor_limits

    train_pkl = require_split(args.data, "train")
    if args.checkpoint:
        ckpt = load_checkpoint(args.checkpoint)
        cfg, matcher, limits = ckpt.matcher.cfg, ckpt.matcher, ckpt.neighbor_limits
        tcfg = TrainConfig.of_checkpoint(ckpt)
    else:
        cfg, ckpt = get_config(args.config), None
        tcfg, matcher = TrainConfig(mask_strategy=args.mask_strategy), build_matcher(cfg)
    tcfg = tcfg.resolve(cfg)
    ds = PairDataset(train_pkl, cfg, tcfg, augment=True)
    if ckpt is None:
        limits = calibrate_neighbor_limits(ds.calibration_clouds(tcfg.calibration_pairs), cfg.points)
    ds.neighbor_limits = limits
    model = M23DTrainModel(matcher, cfg, tcfg)
    if ckpt is not None and ckpt.train_state:
        model.aux.load_state_dict(ckpt.train_state["aux_model"], strict=True)
    model.train()
    return ds, model, cfg, tcfg


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="metadata folder with train.pkl")
    ap.add_argument("--checkpoint", help="start from this checkpoint (weights, training settings, limits)")
    ap.add_argument("--config", default="lite", help="matcher preset without --checkpoint")
    ap.add_argument("--mask-strategy", default="srlm", help="without --checkpoint: srlm, random, similarity, none")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, action="append")
    ap.add_argument("--epoch", type=int, default=0, help="epoch of the schedule (MAE start, RL warm-up, augmentation)")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.warmup < 0:
        ap.error("--steps must be >= 1 and --warmup >= 0")

    from m23d.train.trainer import _step_generator, make_optimizer
    from m23d.train.wrapper import StepContext

    ds, model, cfg, tcfg = build(args)
    n = args.warmup + args.steps
    t0 = time.perf_counter()
    samples = [ds.load(i % len(ds), args.epoch) for i in range(n)]
    load_s = (time.perf_counter() - t0) / n
    initial = {k: v.clone() for k, v in model.state_dict().items()}
    rows = []
    for threads in args.threads or [torch.get_num_threads()]:
        torch.set_num_threads(threads)
        model.load_state_dict(initial)  # every measurement starts from the same weights
        opt = make_optimizer(model, tcfg)
        parts = {"forward": [], "backward": [], "optimizer": []}
        for k, sample in enumerate(samples):
            ctx = StepContext(args.epoch, k, _step_generator(tcfg.seed, k), None)
            a = time.perf_counter()
            loss = model(sample, ctx).loss
            b = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            c = time.perf_counter()
            opt.step()
            d = time.perf_counter()
            if k >= args.warmup:
                for name, dt in zip(parts, (b - a, c - b, d - c)):
                    parts[name].append(dt)
        total = [sum(x) for x in zip(*parts.values())]
        row = {
            "threads": threads,
            **{f"{k}_ms": 1e3 * statistics.mean(v) for k, v in parts.items()},
            "step_ms": 1e3 * statistics.mean(total),
            "step_median_ms": 1e3 * statistics.median(total),
        }
        rows.append(row)
        print(
            f"threads {threads}: step {row['step_ms']:.0f} ms (median {row['step_median_ms']:.0f}) = forward "
            f"{row['forward_ms']:.0f} + backward {row['backward_ms']:.0f} + optimiser {row['optimizer_ms']:.0f}"
        )
    print(f"loading a pair (not in the steps): {1e3 * load_s:.0f} ms; {args.steps} steps after {args.warmup} warm-up")
    if args.json:
        result = {
            "data": str(args.data),
            "checkpoint": args.checkpoint,
            "config": cfg.name,
            "mask_strategy": tcfg.mask_strategy,
            "steps": args.steps,
            "load_ms": 1e3 * load_s,
            "rows": rows,
        }
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
