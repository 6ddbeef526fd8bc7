"""ONNX Runtime session options for the matcher graph: optimisation levels, the CPU memory arena, intra-op
threads, spinning and a few session config entries, against the options ``MatcherGraph`` uses.

    python -m m23d.bench.bench_ort_options                         # bundled model, the real input of bench/runtime.py
    python -m m23d.bench.bench_ort_options --model M.onnx --threads 2 --runs 20 --rss

All sessions live in one process and their runs are interleaved call by call (each round starting one variant
later), so that a change in the machine's load hits every variant alike; the table gives each variant's median
and its median ratio to the baseline over the same rounds. ``--rss`` also runs each variant alone in a fresh
process (``--rss-calls`` calls) for its peak RSS (VmHWM). The graph inputs are those ``Registrar.register``
builds for the real input (``bench/runtime.py --mode real`` options: the TUM frame if ../shared is there, else
the bundled sample).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: name -> overrides of the baseline (MatcherGraph's options: ORT_ENABLE_ALL, arena on, spinning on,
#: ``--threads`` intra-op threads, 1 inter-op thread, sequential execution).
VARIANTS = {
    "baseline": {},
    "level disable": {"level": "disable"},
    "level basic": {"level": "basic"},
    "level extended": {"level": "extended"},
    "arena off": {"arena": False},
    "spin off": {"spin": False},
    "1 intra-op thread": {"threads": 1},
    "denormal as zero": {"config": {"session.set_denormal_as_zero": "1"}},
    "dynamic block base 4": {"config": {"session.dynamic_block_base": "4"}},
    "parallel execution, 2 inter-op": {"parallel": True},
}


def session_options(
    threads: int,
    level: str = "all",
    arena: bool | None = None,
    spin: bool | None = None,
    config=None,
    parallel: bool = False,
):
    """MatcherGraph's options (``m23d_infer.graph.session_options``; None: its defaults) with another optimisation
    level, extra session config entries or parallel execution (2 inter-op threads)."""
    import onnxruntime as ort

    from m23d_infer import graph

    o = graph.session_options(threads, allow_spinning=spin, memory_arena=arena)
    o.graph_optimization_level = {
        "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }[level]
    if parallel:
        o.execution_mode = ort.ExecutionMode.ORT_PARALLEL
        o.inter_op_num_threads = 2
    for k, v in (config or {}).items():
        o.add_session_config_entry(k, v)
    return o


def graph_feeds(model: str | None, inputs: Path) -> dict:
    """The graph inputs of one registration of the real input (as Registrar.register builds them)."""
    from m23d_infer import Registrar
    from m23d_infer import registrar as registrar_module

    reg = Registrar(model, num_threads=1)
    seen = {}
    run = reg.graph.run

    def spy(feeds):
        seen["feeds"] = dict(feeds)
        return run(feeds)

    reg.graph.run = spy
    data = np.load(inputs)
    reg.register(data["image"], data["cloud"], data["K"])
    del registrar_module
    return {"model": str(reg.model_path), "feeds": seen["feeds"]}


def _session(model: str, threads: int, variant: dict):
    import onnxruntime as ort

    kw = dict(variant)
    t = kw.pop("threads", threads)
    return ort.InferenceSession(model, sess_options=session_options(t, **kw), providers=["CPUExecutionProvider"])


def time_variants(model: str, feeds: dict, threads: int, runs: int, warmup: int, names) -> dict:
    sessions = {n: _session(model, threads, VARIANTS[n]) for n in names}
    outs = {}
    for n, s in sessions.items():
        for _ in range(warmup):
            outs[n] = s.run(None, feeds)
    base = outs[names[0]]
    max_diff = {
        n: max(
            float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max()) if np.size(a) else 0.0
            for a, b in zip(o, base)
        )
        for n, o in outs.items()
    }
    times = {n: [] for n in names}
    for i in range(runs):
        for n in names[i % len(names) :] + names[: i % len(names)]:  # each round starts one variant later
            t0 = time.perf_counter()
            sessions[n].run(None, feeds)
            times[n].append(time.perf_counter() - t0)
    b = np.asarray(times[names[0]])
    return {
        n: {
            "median_s": float(np.median(v)),
            "min_s": float(np.min(v)),
            "ratio_to_baseline": float(np.median(np.asarray(v) / b)),
            "max_abs_diff": max_diff[n],
        }
        for n, v in times.items()
    }


def worker_rss(model: str, feeds_path: str, threads: int, variant: str, calls: int) -> dict:
    from m23d.bench.runtime import _peak_rss_mib

    feeds = dict(np.load(feeds_path))
    s = _session(model, threads, VARIANTS[variant])
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        s.run(None, feeds)
        times.append(time.perf_counter() - t0)
    return {"peak_rss_mib": _peak_rss_mib(), "median_s": float(np.median(times))}


def main(argv=None) -> None:
    from m23d.bench.runtime import make_real_inputs
    from m23d_infer.tables import markdown_table

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=None, help="m23d ONNX model (default: the bundled one)")
    p.add_argument("--frame", default=None)
    p.add_argument("--real-points", type=int, default=20000)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS), metavar="NAME")
    p.add_argument("--rss", action="store_true", help="also the peak RSS of each variant alone, in a fresh process")
    p.add_argument("--rss-calls", type=int, default=5)
    p.add_argument("--json", default=None)
    p.add_argument("--worker-rss", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker_rss:
        kw = json.loads(args.worker_rss)
        print(json.dumps(worker_rss(**kw)))
        return
    names = ["baseline"] + [n for n in args.variants if n != "baseline"]
    with tempfile.TemporaryDirectory() as tmp:
        desc = make_real_inputs(Path(tmp) / "in.npz", frame=args.frame, num_points=args.real_points)
        g = graph_feeds(args.model, Path(tmp) / "in.npz")
        res = {
            "input": desc,
            "model": g["model"],
            "threads": args.threads,
            "runs": args.runs,
            "variants": time_variants(g["model"], g["feeds"], args.threads, args.runs, args.warmup, names),
        }
        if args.rss:
            np.savez(Path(tmp) / "feeds.npz", **g["feeds"])
            for n in names:
                kw = {
                    "model": g["model"],
                    "feeds_path": str(Path(tmp) / "feeds.npz"),
                    "threads": args.threads,
                    "variant": n,
                    "calls": args.rss_calls,
                }
                out = subprocess.run(
                    [sys.executable, "-m", "m23d.bench.bench_ort_options", "--worker-rss", json.dumps(kw)],
                    capture_output=True,
                    text=True,
                    check=True,
                )
                res["variants"][n]["alone"] = json.loads(out.stdout.strip().splitlines()[-1])
    rows = []
    for n, v in res["variants"].items():
        alone = v.get("alone", {})
        rows.append(
            [
                n,
                f"{1000 * v['median_s']:.1f}",
                f"{1000 * v['min_s']:.1f}",
                f"{v['ratio_to_baseline']:.3f}",
                f"{v['max_abs_diff']:.1e}",
                f"{alone['peak_rss_mib']:.0f}" if alone else "-",
            ]
        )
    print(
        markdown_table(
            ["variant", "median ms", "min ms", "time / baseline", "max |diff|", "peak RSS MiB alone"], rows, align=True
        )
    )
    print(
        f"\n{Path(res['model']).name}, {args.threads} intra-op threads, {args.runs} interleaved rounds, input "
        f"{desc['name']} ({desc['cloud_points']} cloud points)"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
