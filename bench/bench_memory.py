"""Resident memory over many ``Registrar.register`` calls (the aim: no growth over 200 calls).

    python bench/bench_memory.py --config tiny                     # random tiny model, 160x160, ~3k points
    python bench/bench_memory.py --config small --points 20000     # random small model, 240x320, ~20k points
    python bench/bench_memory.py --model m.onnx --points 20000     # an exported model
    options: --calls 200  --threads 2  --sets 4 (input sets cycled; different point counts, so the
             graph's dynamic shapes change between calls)  --same (one input set)  --json OUT

Prints RSS (from /proc/self/statm) after call 1, 50, 100, 150, 200 (every --calls/4) and its
maximum over the calls since the previous mark (RSS after a call depends on which input set ran
last, so growth compares these window maxima): the growth from call 1 and from the window ending
at call 50 (after warm-up) to the last window, and the RSS after ``malloc_trim(0)``
at the end: growth that malloc_trim gives back is allocator caching, not a leak. Without
--model, a random-initialised model of --config is exported once into a temporary folder (needs
torch; the runtime itself never imports it). With random weights RANSAC runs to its iteration
limit, so each call is a worst case in time, not in memory.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mib() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM"):
            return int(line.split()[1]) / 1024
    return float("nan")


def malloc_trim() -> bool:
    try:
        return bool(ctypes.CDLL("libc.so.6").malloc_trim(0))
    except (OSError, AttributeError):
        return False


def export_random(config: str, folder: Path) -> Path:
    import torch

    from m23d.export.onnx_export import export_matcher
    from m23d.models import build_matcher
    from m23d.models.example_inputs import default_neighbor_limits
    from m23d_infer.config import get_config

    cfg = get_config(config)
    torch.manual_seed(0)
    path = folder / f"{config}_random.onnx"
    export_matcher(build_matcher(cfg).eval(), cfg, default_neighbor_limits(cfg.points), path, verify=False)
    return path


def input_sets(cfg, num_points: int, sets: int, seed: int = 0):
    """``sets`` (image, cloud, K) triples at the model's image size; clouds of 80..120 % of num_points."""
    import cv2

    from m23d.models.example_inputs import synthetic_cloud

    h, w = cfg.image_size()
    out = []
    for i in range(sets):
        rng = np.random.default_rng(seed + i)
        small = rng.integers(0, 256, (max(h // 8, 2), max(w // 8, 2), 3), dtype=np.uint8)
        image = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        n = int(num_points * (0.8 + 0.4 * i / max(sets - 1, 1))) if sets > 1 else num_points
        cloud = synthetic_cloud(n, cfg.points.voxel_size, seed + i) + np.array([-1.0, -1.0, 1.5], np.float32)
        K = np.array([[0.9 * w, 0, (w - 1) / 2], [0, 0.9 * w, (h - 1) / 2], [0, 0, 1.0]])
        out.append((image, cloud, K))
    return out


def run(model: Path, calls: int, threads: int | None, num_points: int | None, sets: int) -> dict:
    from m23d_infer import Registrar

    reg = Registrar(model, num_threads=threads)
    if num_points is None:
        num_points = 3000 if reg.config.name == "tiny" else 20000
    data = input_sets(reg.config, num_points, sets)
    marks = sorted({1, *[round(calls * k / 4) for k in range(1, 5)]})
    rows, times = [], []
    print(
        f"{model.name} ({reg.config.name}, {reg.config.image_width}x{reg.config.image_height}): {calls} register() "
        f"calls cycling {len(data)} input set(s) of {[len(d[1]) for d in data]} points, {threads} threads",
        flush=True,
    )
    base = rss_mib()
    window: list[float] = []
    for i in range(1, calls + 1):
        image, cloud, K = data[(i - 1) % len(data)]
        t = time.perf_counter()
        res = reg.register(image, cloud, K)
        times.append(time.perf_counter() - t)
        del res
        window.append(rss_mib())
        if i in marks:
            gc.collect()
            rows.append({"call": i, "rss_mib": rss_mib(), "window_max_mib": max(window)})
            window = []
            print(
                f"  call {i:4d}: RSS {rows[-1]['rss_mib']:8.1f} MiB (max since the last mark "
                f"{rows[-1]['window_max_mib']:8.1f} MiB)",
                flush=True,
            )
    trimmed = rss_mib() if malloc_trim() else float("nan")
    # RSS after a call depends on which input set ran last; compare the maxima over the windows between marks.
    first = rows[0]["window_max_mib"]
    warm = rows[1]["window_max_mib"] if len(rows) > 1 else first
    last = rows[-1]["window_max_mib"]
    return {
        "model": str(model),
        "config": reg.config.name,
        "image_hw": list(reg.config.image_size()),
        "points": [int(len(d[1])) for d in data],
        "calls": calls,
        "threads": threads,
        "rss_before_mib": base,
        "rows": rows,
        "growth_from_call1_mib": last - first,
        "growth_from_warm_mib": last - warm,
        "growth_per_call_after_warm_kib": 1024 * (last - warm) / max(calls - rows[1]["call"], 1)
        if len(rows) > 1
        else 0.0,
        "rss_after_malloc_trim_mib": trimmed,
        "peak_rss_mib": peak_rss_mib(),
        "median_call_s": float(np.median(times)),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, help="an exported m23d .onnx (default: export a random --config model)")
    ap.add_argument("--config", default="tiny", help="preset of the random model (tiny, small, paper)")
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--points", type=int, default=None, help="stage-0 points (default 3000 tiny, 20000 otherwise)")
    ap.add_argument("--sets", type=int, default=4, help="input sets cycled through (different point counts)")
    ap.add_argument("--same", action="store_true", help="one input set (same shapes every call)")
    ap.add_argument("--json", type=Path, help="also write the result here")
    args = ap.parse_args(argv)
    if args.calls < 4:
        ap.error("--calls must be >= 4")
    with tempfile.TemporaryDirectory() as tmp:
        model = args.model
        if model is None:
            t = time.perf_counter()
            model = export_random(args.config, Path(tmp))
            print(f"exported a random {args.config} model in {time.perf_counter() - t:.0f} s", flush=True)
        out = run(model, args.calls, args.threads, args.points, 1 if args.same else args.sets)
    print(
        f"growth of the window maxima: {out['growth_from_call1_mib']:+.1f} MiB from call 1, "
        f"{out['growth_from_warm_mib']:+.1f} MiB from call {out['rows'][1]['call']} "
        f"({out['growth_per_call_after_warm_kib']:+.1f} KiB/call); "
        f"after malloc_trim {out['rss_after_malloc_trim_mib']:.1f} MiB; peak {out['peak_rss_mib']:.1f} MiB; "
        f"median call {1000 * out['median_call_s']:.0f} ms"
    )
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
