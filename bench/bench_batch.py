"""Batch registration throughput: the sequential loop, Ray with 1 worker and Ray with 2 workers, same run.

    python bench/bench_batch.py                                   # 40 pairs, 1 ORT thread per worker
    python bench/bench_batch.py --pairs 60 --rounds 3 --json bench/results/batch_scaling.json
    options: --modes seq ray1 ray2 (any of seq, rayN)  --threads 1  --model M  --max-points P  --warmup 1

Every mode registers the same manifest (``--pairs`` copies of the bundled sample, examples/synth-sample:
a 240x320 image and a 25,000-point cloud, each pair read from disk by its worker) with ``--threads`` ONNX
Runtime threads per worker, into a fresh JSONL file. Before the timed rounds each mode starts its engine
(timed apart: for Ray, ``ray.init(num_cpus=N)`` and N actors loading the model) and registers ``--warmup``
pairs per worker. Pairs/s of a round = pairs / (first pair handed out .. last line written); the median of
``--rounds`` is reported. Memory per worker is the peak resident set of the worker's process (the
sequential loop's is this process, which is why seq runs first). The lines of every mode are compared
with seq's (bit for bit, timings aside). Targets (README): ray2 >= 1.7x ray1; ray1 within 10 % of seq.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SAMPLE = Path(__file__).resolve().parents[1] / "examples" / "synth-sample"


def write_manifest(path: Path, pairs: int, prefix: str = "p") -> Path:
    rows = ["id,image,cloud,intrinsics"]
    rows += [f"{prefix}{i:05d},{SAMPLE / 'image.png'},{SAMPLE / 'cloud.ply'},{SAMPLE / 'K.txt'}" for i in range(pairs)]
    path.write_text("\n".join(rows) + "\n")
    return path


def make_engine(mode: str, spec, threads: int):
    from m23d_infer.batch import SequentialEngine

    if mode == "seq":
        return SequentialEngine(spec.with_threads(threads))
    if not mode.startswith("ray") or not mode[3:].isdigit():
        raise SystemExit(f"unknown mode {mode!r}: use seq or rayN (ray1, ray2, ...)")
    from m23d.scale import RayEngine

    return RayEngine(spec, workers=int(mode[3:]), threads=threads)


def run_mode(mode: str, spec, threads: int, items, warm_items, rounds: int, warmup: int, folder: Path) -> dict:
    from m23d_infer.batch import register_batch

    engine = make_engine(mode, spec, threads)
    with engine:
        t = time.perf_counter()
        engine.start()
        startup = time.perf_counter() - t
        workers = engine.workers
        register_batch(warm_items[: max(0, warmup) * workers], folder / f"{mode}-warm.jsonl", engine, progress=False)
        rates, outs = [], []
        for r in range(rounds):
            out = folder / f"{mode}-{r}.jsonl"
            s = register_batch(items, out, engine, progress=True)
            rates.append(s.pairs_per_second)
            outs.append(out)
            print(f"{mode} round {r + 1}: {s.line()}", file=sys.stderr)
        stats = engine.worker_stats()
    return {
        "mode": mode,
        "workers": workers,
        "threads_per_worker": threads,
        "startup_s": startup,
        "pairs": len(items),
        "pairs_per_s_rounds": rates,
        "pairs_per_s": statistics.median(rates),
        "seconds_per_pair_per_worker": workers / statistics.median(rates),
        "worker_peak_rss_mib": [s["peak_rss_bytes"] / 2**20 for s in stats],
        "worker_cores": [s["cores"] for s in stats],
        "worker_rss_mib": [None if s["rss_bytes"] is None else s["rss_bytes"] / 2**20 for s in stats],
        "output": str(outs[-1]),
    }


def same_lines(a: Path, b: Path) -> bool:
    def load(p):
        recs = [json.loads(line) for line in p.read_text().splitlines()]
        return {r["id"]: {k: v for k, v in r.items() if k != "timings"} for r in recs}

    return load(a) == load(b)


def table(results: list[dict]) -> str:
    base = {r["mode"]: r for r in results}
    seq, ray1 = base.get("seq"), base.get("ray1")
    lines = [
        "| run | workers x ORT threads | pairs/s | vs seq | vs Ray 1 worker | peak memory / worker | start-up |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        vs_seq = f"{r['pairs_per_s'] / seq['pairs_per_s']:.2f}x" if seq else "-"
        vs_1 = f"{r['pairs_per_s'] / ray1['pairs_per_s']:.2f}x" if ray1 and r["mode"] != "seq" else "-"
        name = "sequential loop" if r["mode"] == "seq" else f"Ray, {r['workers']} worker{'s' * (r['workers'] > 1)}"
        mem = max(r["worker_peak_rss_mib"]) if r["worker_peak_rss_mib"] else float("nan")
        lines.append(
            f"| {name} | {r['workers']} x {r['threads_per_worker']} | {r['pairs_per_s']:.3f} | {vs_seq} | {vs_1} "
            f"| {mem:.0f} MiB | {r['startup_s']:.1f} s |"
        )
    return "\n".join(lines)


def on_paper(results: list[dict]) -> dict:
    """Throughput of a 64-core node and of 4 such nodes (1 ORT thread per worker, a worker per core), from the
    measured per-pair cost of one worker and the measured 2-worker efficiency (assumed to hold at 64)."""
    base = {r["mode"]: r for r in results}
    if "ray1" not in base or "ray2" not in base:
        return {}
    one, two = base["ray1"], base["ray2"]
    efficiency = min(1.0, two["pairs_per_s"] / (2 * one["pairs_per_s"]))  # above 1 is noise
    per_worker = one["pairs_per_s"]
    mem = max(two["worker_peak_rss_mib"])
    return {
        "seconds_per_pair_1_thread": 1 / per_worker,
        "two_worker_efficiency": efficiency,
        "node_64_cores_pairs_per_s": 64 * per_worker * efficiency,
        "cluster_4x64_cores_pairs_per_s": 4 * 64 * per_worker * efficiency,
        "node_64_workers_memory_gib": 64 * mem / 1024,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1, help="ORT threads per worker (all modes)")
    ap.add_argument("--modes", nargs="+", default=["seq", "ray1", "ray2"])
    ap.add_argument("--model", default=None)
    ap.add_argument("--max-points", type=int, default=None)
    ap.add_argument("--warmup", type=int, default=1, help="pairs per worker before the timed rounds")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    from m23d_infer.batch import RegistrarSpec, read_manifest

    spec = RegistrarSpec(model=args.model, num_threads=args.threads, max_points=args.max_points)
    with tempfile.TemporaryDirectory(prefix="bench_batch_") as tmp:
        folder = Path(tmp)
        items = read_manifest(write_manifest(folder / "pairs.csv", args.pairs))
        warm = read_manifest(write_manifest(folder / "warm.csv", 64, prefix="w"))
        results = [run_mode(m, spec, args.threads, items, warm, args.rounds, args.warmup, folder) for m in args.modes]
        ref = Path(results[0]["output"])
        for r in results:
            r["same_lines_as_" + results[0]["mode"]] = same_lines(ref, Path(r.pop("output")))
    report = {
        "machine": {
            "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "load_avg_1m_at_end": os.getloadavg()[0],
        },
        "pairs": args.pairs,
        "rounds": args.rounds,
        "results": results,
        "on_paper": on_paper(results),
    }
    base = {r["mode"]: r for r in results}
    if "seq" in base and "ray1" in base:
        report["ray1_overhead_vs_seq"] = 1 - base["ray1"]["pairs_per_s"] / base["seq"]["pairs_per_s"]
    if "ray1" in base and "ray2" in base:
        report["ray2_speedup_vs_ray1"] = base["ray2"]["pairs_per_s"] / base["ray1"]["pairs_per_s"]
    print(table(results))
    for k in ("ray1_overhead_vs_seq", "ray2_speedup_vs_ray1"):
        if k in report:
            print(f"{k}: {report[k]:.3f}")
    for k, v in report["on_paper"].items():
        print(f"{k}: {v:.3f}")
    print(
        "same lines as "
        + results[0]["mode"]
        + ": "
        + ", ".join(f"{r['mode']} {r['same_lines_as_' + results[0]['mode']]}" for r in results)
    )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1) + "\n")
        print(f"written {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
