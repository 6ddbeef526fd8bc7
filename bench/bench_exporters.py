"""Compare the TorchScript and dynamo ONNX exporters: export time, ORT latency vs PyTorch eager.

    python bench/bench_exporters.py --config small --points 20000 [--runs 5]

Random-initialised weights; one synthetic input (models.example_inputs) at the
config's native size; each run is one full forward pass; runs of the three
back ends are interleaved so machine drift hits them alike. Prints medians.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from m23d.export import VerifyCase, export_matcher, relative_error
from m23d.export.onnx_export import case_inputs, run_eager
from m23d.models import build_matcher
from m23d.models.example_inputs import default_neighbor_limits
from m23d_infer import graph_io
from m23d_infer.config import get_config
from m23d_infer.graph import MatcherGraph


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="small")
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--exporters", default="torchscript,dynamo")
    ap.add_argument("--threads", type=int, default=None, help="torch and ORT intra-op threads (default: theirs)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    torch.manual_seed(0)
    cfg = get_config(args.config)
    matcher = build_matcher(cfg).eval()
    limits = default_neighbor_limits(cfg.points)
    case = VerifyCase(cfg.image_height, cfg.image_width, args.points, seed=3)
    inputs = case_inputs(cfg, limits, case)
    print(f"{cfg.name}: {case.label()}, limits {limits}, torch threads {torch.get_num_threads()}")
    graphs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for exporter in args.exporters.split(","):
            report = export_matcher(
                matcher, cfg, limits, Path(tmp) / f"{exporter}.onnx", verify=False, exporter=exporter
            )
            graphs[exporter] = MatcherGraph(report.path, providers=["CPUExecutionProvider"], num_threads=args.threads)
            print(f"{exporter}: export {report.export_seconds:.1f} s, {report.file_bytes / 1e6:.1f} MB")
        ref = run_eager(matcher, inputs)  # warm-up
        for name, g in graphs.items():
            out = g.run(inputs)  # warm-up
            errs = {k: f"{relative_error(out[k], ref[k])[1]:.1e}" for k in graph_io.OUTPUT_NAMES}
            print(f"{name}: rel err {errs}")
        times: dict[str, list[float]] = {"eager": [], **{k: [] for k in graphs}}
        for _ in range(args.runs):
            t = time.perf_counter()
            run_eager(matcher, inputs)
            times["eager"].append(time.perf_counter() - t)
            for name, g in graphs.items():
                t = time.perf_counter()
                g.run(inputs)
                times[name].append(time.perf_counter() - t)
    for name, ts in times.items():
        print(f"{name:>12}: median {statistics.median(ts):.3f} s  (min {min(ts):.3f}, max {max(ts):.3f}, n={len(ts)})")


if __name__ == "__main__":
    main()
