"""Precision modes: does int8 (ONNX Runtime dynamic quantisation) pay for an m23d model?

    python -m m23d.bench.bench_precision --model srlm.onnx --val datasets/synth-v1/metadata/val.pkl --every 10 \\
        --threads 1 2 --out bench/results/precision_lite.json

For the fp32 model and each int8 variant (``m23d.export.quantize.OP_SETS``): the graph's and
``register()``'s median time at the model's native size with 20 k points (fresh subprocess per
case, as ``m23d bench``), the file size, and IR / FMR / RR / RRE / RTE on the val subsample with
the change against fp32. A mode pays when its graph is >= 1.1x faster (at the first
``--threads`` value) and keeps RR within 1 point; the table says so per variant.
Without a GPU, fp16 is not measured (ONNX Runtime's CPU provider runs fp16 graphs no faster).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from m23d.bench.report import check_writable, text_table, write_results
from m23d.bench.runtime import _run_worker, make_inputs

#: A precision mode pays when its graph is at least this much faster (beyond run-to-run noise) ...
MIN_SPEEDUP = 1.1
#: ... and keeps RR within this many points of fp32.
MAX_RR_LOSS_POINTS = 1.0


def _accuracy(model: Path, val: str, every: int, limit: int | None, threads: int) -> dict:
    from m23d_infer import Registrar
    from m23d_infer.evaluate import evaluate

    report = evaluate(val, Registrar(model, num_threads=threads), every=every, limit=limit, progress=True)
    return report.mean.to_dict()


def run(args) -> dict:
    from m23d.export.quantize import quantize_model
    from m23d_infer.graph import read_model_info

    fp32 = Path(args.model)
    cfg = read_model_info(fp32).config
    cache = Path(args.cache or tempfile.mkdtemp(prefix="m23d-precision-"))
    cache.mkdir(parents=True, exist_ok=True)
    variants = {"fp32": fp32}
    for ops in args.ops:
        variants[f"int8-{ops}"] = quantize_model(fp32, cache / f"{fp32.stem}-int8-{ops}.onnx", ops=ops).output
    inputs = make_inputs(cfg.points.voxel_size, cfg.image_size(), args.points, cache / "inputs.npz")
    results = {
        "model": str(fp32),
        "config": cfg.name,
        "size": list(cfg.image_size()),
        "points": args.points,
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "runs": args.runs,
        "val": args.val,
        "every": args.every,
        "variants": {},
    }
    for name, path in variants.items():
        row = {"file": str(path), "mib": path.stat().st_size / 2**20, "timing": {}}
        for t in args.threads:
            print(f"[precision] {name}: timing, {t} thread(s) ...", file=sys.stderr, flush=True)
            stages = _run_worker("runtime", t, model=str(path), inputs=str(inputs), runs=args.runs, warmup=args.warmup)[
                "stages"
            ]
            row["timing"][str(t)] = {"graph_s": stages["graph"]["median"], "total_s": stages["total"]["median"]}
        if args.val:
            print(f"[precision] {name}: accuracy on {args.val} ...", file=sys.stderr, flush=True)
            row["accuracy"] = _accuracy(path, args.val, args.every, args.limit, max(args.threads))
        results["variants"][name] = row
    base = results["variants"]["fp32"]
    for name, row in results["variants"].items():
        t = str(args.threads[0])
        row["graph_speedup"] = {k: base["timing"][k]["graph_s"] / v["graph_s"] for k, v in row["timing"].items()}
        if "accuracy" in row:
            row["rr_change_points"] = 100 * (row["accuracy"]["rr"] - base["accuracy"]["rr"])
            row["ir_change_points"] = 100 * (row["accuracy"]["ir"] - base["accuracy"]["ir"])
            row["pays"] = bool(
                row["graph_speedup"][t] >= MIN_SPEEDUP and row["rr_change_points"] >= -MAX_RR_LOSS_POINTS
            )
    return results


def format_table(results: dict) -> str:
    threads = list(next(iter(results["variants"].values()))["timing"])
    head = ["variant", "MiB"] + [f"graph {t}thr ms" for t in threads] + [f"speed-up {t}thr" for t in threads]
    head += ["IR %", "FMR %", "RR %", "dIR", "dRR", "pays"]
    rows = []
    for name, r in results["variants"].items():
        acc = r.get("accuracy")
        cells = [name, f"{r['mib']:.1f}"]
        cells += [f"{1000 * r['timing'][t]['graph_s']:.0f}" for t in threads]
        cells += [f"{r['graph_speedup'][t]:.2f}x" for t in threads]
        if acc:
            cells += [
                f"{100 * acc['ir']:.1f}",
                f"{100 * acc['fmr']:.1f}",
                f"{100 * acc['rr']:.1f}",
                f"{r['ir_change_points']:+.1f}",
                f"{r['rr_change_points']:+.1f}",
                "-" if name == "fp32" else ("yes" if r["pays"] else "no"),
            ]
        else:
            cells += ["-"] * 6
        rows.append(cells)
    title = (
        f"{results['config']} {results['size'][0]}x{results['size'][1]}, {results['points']} points, "
        f"median of {results['runs']} runs; accuracy on {results['val'] or '(not measured)'} every {results['every']}"
    )
    return title + "\n" + text_table(head, rows)


def main(argv=None) -> None:
    from m23d.export.quantize import OP_SETS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="fp32 m23d ONNX model")
    p.add_argument("--val", default=None, help="metadata pickle for the accuracy change (omit: timing only)")
    p.add_argument("--every", type=int, default=1, help="evaluate every n-th pair")
    p.add_argument("--limit", type=int, default=None, help="at most this many pairs")
    p.add_argument("--ops", nargs="+", choices=sorted(OP_SETS), default=sorted(OP_SETS), help="int8 variants")
    p.add_argument("--points", type=int, default=20000)
    p.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--cache", default=None, help="folder for the quantised models")
    p.add_argument("--out", default="precision_results.json")
    args = p.parse_args(argv)
    check_writable(args.out)
    results = run(args)
    write_results(results, args.out, format_table(results))


if __name__ == "__main__":
    main()
