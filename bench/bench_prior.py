"""How accurate must a pose prior be? Registration Recall against the prior's rotation and translation error.

    python bench/bench_prior.py --metadata datasets/real/metadata/val.pkl --every 20 \
        --rotations 0,5,15,30 --translations 0,0.25,0.5,1 --out bench/results/prior_real_val.json

For every (rotation error, translation error) of the grid, every pair of the subsample is registered with
``Registrar.register(..., T_init=prior)``, the prior being its ground truth turned by exactly that angle
(about a random axis) and with its camera centre moved by exactly that distance (in a random direction),
seeded per pair: the ``prior`` protocol of ``m23d eval`` (:mod:`m23d_infer.protocols`). The same pairs are
also registered without a prior (the ``near`` protocol) as the reference row. Prints RR (%) per cell and
writes every cell's summary (IR / FMR / RR / RRE / RTE, mean seconds per pair) as JSON.

The crop uses the model's ``MatchingConfig.prior_margin_deg`` / ``prior_max_range`` unless
``--margin-deg`` / ``--max-range`` are given.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from m23d_infer.evaluate import evaluate
from m23d_infer.io.json_values import json_safe
from m23d_infer.protocols import EvalProtocol
from m23d_infer.tables import text_table


def _floats(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one number")
    return values


def _cell(report) -> dict:
    mean = report.mean.to_dict()
    n = max(len(report.pairs), 1)
    return {
        **mean,
        "seconds_per_pair": sum(p.seconds for p in report.pairs) / n,
        "accepted": sum(bool(p.registrar_success) for p in report.pairs),
        "empty_frustum": sum("view frustum" in p.reason for p in report.pairs),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--metadata", default="datasets/real/metadata/val.pkl", help="metadata pickle of the split")
    p.add_argument("--model", default=None, help="m23d ONNX model (default: the bundled one)")
    p.add_argument("--every", type=int, default=20, help="every K-th pair of the split")
    p.add_argument("--limit", type=int, default=None, help="at most N pairs (after --every)")
    p.add_argument("--rotations", type=_floats, default=[0.0, 5.0, 15.0, 30.0], help="prior rotation errors, deg")
    p.add_argument("--translations", type=_floats, default=[0.0, 0.25, 0.5, 1.0], help="prior centre errors, m")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbations (per pair)")
    p.add_argument("--margin-deg", type=float, default=None, help="MatchingConfig.prior_margin_deg for the run")
    p.add_argument("--max-range", type=float, default=None, help="MatchingConfig.prior_max_range for the run")
    p.add_argument("--threads", type=int, default=None, help="ONNX Runtime intra-op threads")
    p.add_argument("--depth", action="store_true", help="give the registrar the image's depth")
    p.add_argument("--no-baseline", action="store_true", help="skip the no-prior (near) reference row")
    p.add_argument("--out", default=None, help="write the cells as JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)

    from m23d_infer.registrar import Registrar

    registrar = Registrar(model=args.model, num_threads=args.threads)
    changes = {
        k: v for k, v in (("prior_margin_deg", args.margin_deg), ("prior_max_range", args.max_range)) if v is not None
    }
    if changes:
        registrar.config = registrar.config.with_matching(**changes)
    m = registrar.config.matching
    common = dict(progress=not args.quiet, use_depth=args.depth, limit=args.limit, every=args.every)
    t0 = time.perf_counter()
    baseline = None if args.no_baseline else _cell(evaluate(args.metadata, registrar, **common))
    cells = []
    for rot in args.rotations:
        for trans in args.translations:
            proto = EvalProtocol("prior", seed=args.seed, prior_rotation_deg=rot, prior_translation_m=trans)
            rep = evaluate(args.metadata, registrar, protocol=proto, **common)
            cells.append(
                {"prior_rotation_deg": rot, "prior_translation_m": trans, "pairs": rep.mean.pairs, **_cell(rep)}
            )
            if not args.quiet:
                print(f"prior {rot:g} deg / {trans:g} m: RR {100 * rep.mean.rr:.1f} %", file=sys.stderr)

    def rr(c) -> str:
        return f"{100 * c['rr']:.1f}"

    rows = [[f"{rot:g} deg"] + [rr(c) for c in cells if c["prior_rotation_deg"] == rot] for rot in args.rotations]
    if baseline is not None:
        rows.append(["no prior"] + [rr(baseline)] + [""] * (len(args.translations) - 1))
    pairs = cells[0]["pairs"] if cells else (baseline or {}).get("pairs", 0)
    print(
        f"RR (%) with a prior off by (rows) degrees and (columns) metres; {args.metadata}, {pairs} pairs, "
        f"margin {m.prior_margin_deg:g} deg, range {m.prior_max_range:g} m"
    )
    print(text_table(["rotation \\ centre"] + [f"{t:g} m" for t in args.translations], rows, left_columns=1))
    result = {
        "metadata": str(args.metadata),
        "model": str(registrar.model_path),
        "every": args.every,
        "limit": args.limit,
        "seed": args.seed,
        "use_depth": args.depth,
        "prior_margin_deg": m.prior_margin_deg,
        "prior_max_range": m.prior_max_range,
        "seconds": time.perf_counter() - t0,
        "no_prior": baseline,
        "cells": cells,
    }
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(json_safe(result), indent=1, allow_nan=False) + "\n")
        print(f"cells in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
