"""Where the ONNX graph's time goes: ONNX Runtime's own per-node profile of the matcher on the inputs one real
registration gives it, summed by operator type and by the module that exported the node.

    python -m m23d.bench.profile_graph                        # bundled model, the real TUM frame (else the sample)
    python -m m23d.bench.profile_graph --model M.onnx --threads 2 --runs 20 --json out.json
    python -m m23d.bench.profile_graph --no-arena                    # ORT's memory arena off (MatcherGraph: on)

The input is chosen as by ``bench/runtime.py --mode real`` (same options). Times are ORT's kernel times
(``enable_profiling``), the median over the runs of each group's sum, in ms; ``share`` is of the summed kernel
time, which is below the wall time of ``session.run`` by ORT's own overhead (also reported).
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from m23d_infer.tables import markdown_table


def module_of(node_name: str, depth: int) -> str:
    """The exporting module of a node, ``/a/b/c/Op_3`` -> ``a/b`` at depth 2 (``(root)`` for unscoped nodes)."""
    parts = [p for p in node_name.split("/") if p][:-1]
    return "/".join(parts[:depth]) if parts else "(root)"


def profile(
    model_path: str, inputs: dict, threads: int, runs: int, warmup: int, depth: int, arena: bool | None = None
) -> dict:
    """ORT per-node kernel times over ``runs`` calls (after ``warmup``); medians of the per-run group sums.
    ``arena``: ORT's CPU memory arena (default: MatcherGraph's, ``m23d_infer.graph.MEMORY_ARENA``)."""
    import onnxruntime as ort

    from m23d_infer import graph_io
    from m23d_infer.graph import session_options

    options = session_options(threads, memory_arena=arena)  # MatcherGraph's options
    with tempfile.TemporaryDirectory() as tmp:
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(tmp) / "ort")
        session = ort.InferenceSession(model_path, sess_options=options, providers=["CPUExecutionProvider"])
        outputs = list(graph_io.OUTPUT_NAMES)
        walls = []
        for i in range(warmup + runs):
            t0 = time.perf_counter()
            session.run(outputs, inputs)
            if i >= warmup:
                walls.append(time.perf_counter() - t0)
        events = json.loads(Path(session.end_profiling()).read_text())
    run_starts = sorted(e["ts"] for e in events if e.get("cat") == "Session" and e["name"] == "model_run")
    run_starts = run_starts[warmup:]
    per_run: list = [collections.defaultdict(float) for _ in run_starts]
    node_type = {}
    for e in events:
        if e.get("cat") != "Node" or not e["name"].endswith("_kernel_time"):
            continue
        run = int(np.searchsorted(run_starts, e["ts"], side="right")) - 1
        if run < 0:
            continue
        name = e["name"][: -len("_kernel_time")]
        node_type[name] = e["args"].get("op_name", "?")
        per_run[run][name] += e["dur"] / 1000.0

    total = float(np.median([sum(r.values()) for r in per_run]))

    def grouped(key) -> list:
        sums = collections.defaultdict(list)
        for r in per_run:
            acc = collections.defaultdict(float)
            for name, ms in r.items():
                acc[key(name)] += ms
            for k, v in acc.items():
                sums[k].append(v)
        rows = [{"name": k, "ms": float(np.median(v)), "share": float(np.median(v)) / total} for k, v in sums.items()]
        return sorted(rows, key=lambda row: -row["ms"])

    by_node = grouped(lambda n: n)
    for row in by_node:
        row["op"] = node_type[row["name"]]
    return {
        "threads": threads,
        "arena": bool(options.enable_cpu_mem_arena),
        "runs": runs,
        "wall_ms": float(np.median(walls)) * 1000.0,
        "kernel_ms": total,
        "nodes": len(node_type),
        "by_op": grouped(lambda n: node_type[n]),
        "by_module": grouped(lambda n: module_of(n, depth)),
        "by_node": by_node,
    }


def format_tables(result: dict, top: int) -> str:
    arena = "on" if result["arena"] else "off"
    lines = [
        f"threads {result['threads']}, arena {arena}: session.run {result['wall_ms']:.1f} ms,"
        f" kernels {result['kernel_ms']:.1f} ms, {result['nodes']} nodes, median of {result['runs']} runs"
    ]
    for key, title in (("by_op", "operator"), ("by_module", "module"), ("by_node", "node")):
        head = [title, "ms", "share"] + (["op"] if key == "by_node" else [])
        rows = [
            [row["name"], f"{row['ms']:.2f}", f"{100 * row['share']:.1f} %"] + ([row["op"]] if "op" in row else [])
            for row in result[key][:top]
        ]
        lines += ["", markdown_table(head, rows)]
    return "\n".join(lines)


def main(argv=None) -> None:
    from m23d.bench.bench_ort_options import graph_feeds
    from m23d.bench.runtime import make_real_inputs

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=None, help="ONNX model (default: the bundled one)")
    ap.add_argument("--image"), ap.add_argument("--cloud"), ap.add_argument("--intrinsics")
    ap.add_argument("--frame", help="a folder with color.png + depth.png, or image.png + cloud.ply + K.txt")
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--threads", type=int, action="append", help="ORT threads (repeatable; default 1)")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--depth", type=int, default=2, help="module path depth of the by-module table")
    ap.add_argument("--no-arena", action="store_true", help="ORT's CPU memory arena off (MatcherGraph has it on)")
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--json", help="write every row here")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "inputs.npz"
        desc = make_real_inputs(path, args.image, args.cloud, args.intrinsics, args.frame, args.points)
        captured = graph_feeds(args.model, path)
    results = []
    for threads in args.threads or [1]:
        arena = False if args.no_arena else None
        res = profile(captured["model"], captured["feeds"], threads, args.runs, args.warmup, args.depth, arena)
        print(format_tables(res, args.top))
        results.append(res)
    if args.json:
        out = {"input": desc, "model": captured["model"], "results": results}
        Path(args.json).write_text(json.dumps(out, indent=1))
        print(f"wrote {args.json}", file=sys.stderr)


if __name__ == "__main__":
    main()
