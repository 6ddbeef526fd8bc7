"""Runtime benchmark: per-stage timings of ``Registrar.register``, ORT vs PyTorch eager on the same
weights and inputs, the graph's FLOPs and achieved GFLOP/s, the machine's matmul ceiling and peak RSS.

    m23d bench                                                   # the full grid (slow: paper at 480x640)
    m23d bench --config small --size 240x320 --points 20000 --threads 2
    m23d bench --model m23d_infer/assets/m23d_lite.onnx           # a trained model

Each case runs in fresh subprocesses so that peak memory is that case's alone: one process runs
only the runtime (ORT, no torch) for the stage timings and peak RSS; a second runs the exported
graph and the PyTorch eager model on identical inputs for the ratio. Without --model, models are
random-initialised and exported once per (config, size); with random weights the matcher's
correspondences are garbage, so RANSAC runs to its iteration limit: the PnP stage is then a worst case.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from m23d.bench.report import check_writable, markdown_table, write_results
from m23d_infer.result import POSTPROCESS_STAGES, PREPROCESS_STAGES

HERE = Path(__file__).resolve().parent
STAGES = PREPROCESS_STAGES + ("graph",) + POSTPROCESS_STAGES + ("total",)


def _stats(values) -> dict:
    v = np.asarray(values, dtype=float)
    return {
        "median": float(np.median(v)),
        "p25": float(np.percentile(v, 25)),
        "p75": float(np.percentile(v, 75)),
        "min": float(v.min()),
        "max": float(v.max()),
        "n": int(len(v)),
    }


def _peak_rss_mib() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def make_inputs(voxel: float, size, num_points: int, path: Path, seed: int = 0) -> Path:
    """Write an RGB image of ``size``, a cloud of ``num_points`` (at the stage-0 voxel) and K to ``path``
    (.npz), so that every worker runs on identical inputs (and the runtime worker imports no torch)."""
    import cv2

    from m23d.models.example_inputs import synthetic_cloud

    h, w = size
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8)
    image = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    cloud = synthetic_cloud(num_points, voxel, seed)
    f = 0.9 * w
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    np.savez(path, image=image, cloud=cloud, K=K)
    return path


def _load_inputs(path: str):
    data = np.load(path)
    return data["image"], data["cloud"], data["K"]


# ---------------------------------------------------------------- workers (subprocesses)
def worker_runtime(model: str, inputs: str, threads: int, runs: int, warmup: int, spin: bool = True) -> dict:
    """Stage timings of Registrar.register (no torch in this process) and peak RSS."""
    from m23d_infer import Registrar, graph
    from m23d_infer.registrar import DEFAULT_MAX_POINTS

    graph.ALLOW_SPINNING = bool(spin)

    image, cloud, K = _load_inputs(inputs)
    # lift the default max_points cap so that the cloud is measured at the size asked for
    reg = Registrar(model, num_threads=threads, max_points=max(DEFAULT_MAX_POINTS, len(cloud)))
    for _ in range(warmup):
        reg.register(image, cloud, K)
    timings = {s: [] for s in STAGES}
    for _ in range(runs):
        r = reg.register(image, cloud, K)
        for s in STAGES:
            timings[s].append(r.timings[s])
    assert "torch" not in sys.modules
    return {"stages": {s: _stats(v) for s, v in timings.items()}, "peak_rss_mib": _peak_rss_mib()}


def worker_compare(model: str, weights: str, inputs: str, threads: int, runs: int, warmup: int,
                   spin: bool = True) -> dict:
    """The exported graph (ORT) and the same weights in PyTorch eager on identical inputs."""
    import torch

    from m23d.models import build_matcher
    from m23d_infer.graph import MatcherGraph
    from m23d_infer.graph_io import input_names
    from m23d_infer.preprocess.pyramid import build_point_pyramid, voxel_downsample
    from m23d_infer.preprocess.image import prepare_image

    torch.set_num_threads(threads)
    graph = MatcherGraph(model, num_threads=threads, allow_spinning=spin)
    cfg, limits = graph.info.config, graph.info.neighbor_limits
    image, cloud, K = _load_inputs(inputs)
    prepared = prepare_image(image, K, cfg.image_size())
    pyramid = build_point_pyramid(voxel_downsample(cloud, cfg.points.voxel_size), cfg.points, limits)
    feeds = {"image": prepared.tensor, **pyramid.graph_inputs()}
    matcher = build_matcher(cfg)
    matcher.load_state_dict(torch.load(weights, map_location="cpu"))
    matcher.eval()
    args = [torch.from_numpy(feeds[n]) for n in input_names(cfg.points.num_stages)]

    def ort_call():
        graph.run(feeds)

    def eager_call():
        with torch.inference_mode():
            matcher(*args)

    out = {}
    for name, fn in (("ort", ort_call), ("eager", eager_call)):
        for _ in range(warmup):
            fn()
        times = []
        for _ in range(runs):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        out[name] = _stats(times)
    out["eager_over_ort"] = out["eager"]["median"] / out["ort"]["median"]
    return out


def worker_ceiling(threads: int, n: int = 4096, runs: int = 5) -> dict:
    """GFLOP/s of an n x n fp32 matrix product in numpy (BLAS) with ``threads`` threads."""
    a = np.random.default_rng(0).random((n, n), dtype=np.float32)
    b = np.random.default_rng(1).random((n, n), dtype=np.float32)
    a @ b
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return {"gflops_per_s": 2 * n**3 / float(np.median(times)) / 1e9, "n": n}


def _run_worker(kind: str, threads: int, **kwargs) -> dict:
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = str(threads)
    cmd = [sys.executable, "-m", "m23d.bench.runtime", "--worker", kind, "--threads", str(threads),
           "--worker-args", json.dumps(kwargs)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {kind} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------- the grid
def _export_random(cfg_name: str, size, cache: Path) -> tuple[Path, Path]:
    """A random-initialised matcher of ``cfg_name`` at native ``size``: ONNX file + its weights."""
    import torch

    from m23d.export.onnx_export import export_matcher
    from m23d.models import build_matcher
    from m23d.models.example_inputs import default_neighbor_limits
    from m23d_infer.config import get_config

    cfg = get_config(cfg_name).replace(image_height=size[0], image_width=size[1])
    onnx_path = cache / f"{cfg_name}_{size[0]}x{size[1]}.onnx"
    weights = onnx_path.with_suffix(".pt")
    if not onnx_path.exists():
        torch.manual_seed(0)
        matcher = build_matcher(cfg).eval()
        export_matcher(matcher, cfg, default_neighbor_limits(cfg.points), onnx_path,
                       provenance={"note": "random weights, benchmark only"})
        torch.save(matcher.state_dict(), weights)
    return onnx_path, weights


def _flops(cfg, size, num_points) -> float:
    from m23d.models.complexity import model_complexity

    return model_complexity(cfg, num_points=num_points, height=size[0], width=size[1]).gflops


def run_grid(args) -> dict:
    from m23d_infer.config import get_config
    from m23d_infer.graph import read_model_info

    cache = Path(args.cache or tempfile.mkdtemp(prefix="m23d-bench-"))
    cache.mkdir(parents=True, exist_ok=True)
    results = {
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor()},
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "runs": args.runs,
        "ceiling": {},
        "cases": [],
    }
    for t in args.threads:
        results["ceiling"][str(t)] = _run_worker("ceiling", t)
    configs = args.configs if args.model is None else [read_model_info(args.model).config.name]
    for cfg_name in configs:
        for size in args.sizes:
            if args.model is not None:
                model, weights = Path(args.model), None
                cfg = read_model_info(model).config
                size = cfg.image_size()
            else:
                cfg = get_config(cfg_name).replace(image_height=size[0], image_width=size[1])
                model, weights = _export_random(cfg_name, size, cache)
            for n in args.points:
                gflops = _flops(cfg, size, n)
                inputs = make_inputs(cfg.points.voxel_size, size, n, cache / f"inputs_{size[0]}x{size[1]}_{n}.npz")
                for t, spin in [(t, spin == "on") for t in args.threads for spin in args.spin]:
                    case = {"config": cfg_name, "size": list(size), "points": n, "threads": t, "spin": spin,
                            "gflops": gflops}
                    print(f"[bench] {cfg_name} {size[0]}x{size[1]} {n} pts {t} thr spin {spin} ...", file=sys.stderr,
                          flush=True)
                    case["runtime"] = _run_worker("runtime", t, model=str(model), inputs=str(inputs),
                                                  runs=args.runs, warmup=args.warmup, spin=spin)
                    if weights is not None and not args.no_eager:
                        case["compare"] = _run_worker("compare", t, model=str(model), weights=str(weights),
                                                      inputs=str(inputs), runs=args.runs, warmup=args.warmup, spin=spin)
                    g = case["runtime"]["stages"]["graph"]["median"]
                    case["graph_gflops_per_s"] = gflops / g
                    case["ceiling_fraction"] = case["graph_gflops_per_s"] / results["ceiling"][str(t)]["gflops_per_s"]
                    results["cases"].append(case)
            if args.model is not None:
                break
    return results


def format_table(results: dict) -> str:
    ms = lambda s: f"{1000 * s['median']:.0f}"  # noqa: E731
    head = ["config", "size", "pts", "thr", "spin", *STAGES, "outside%", "GFLOP", "GFLOP/s", "%ceil", "eager/ort", "RSS MiB"]
    rows = []
    for c in results["cases"]:
        st = c["runtime"]["stages"]
        outside = 1 - st["graph"]["median"] / st["total"]["median"]
        rows.append([
            c["config"], f"{c['size'][0]}x{c['size'][1]}", str(c["points"]), str(c["threads"]),
            "on" if c.get("spin") else "off",
            *[ms(st[s]) for s in STAGES], f"{100 * outside:.0f}", f"{c['gflops']:.1f}",
            f"{c['graph_gflops_per_s']:.0f}", f"{100 * c['ceiling_fraction']:.0f}",
            f"{c['compare']['eager_over_ort']:.2f}" if "compare" in c else "-",
            f"{c['runtime']['peak_rss_mib']:.0f}",
        ])
    ceil = ", ".join(f"{t} thr: {v['gflops_per_s']:.0f} GFLOP/s" for t, v in results["ceiling"].items())
    return markdown_table(head, rows, align=True) + f"\n\nstage times in ms (median of {results['runs']} runs); matmul ceiling: {ceil}"


def _size(text: str) -> tuple[int, int]:
    h, w = text.lower().split("x")
    return int(h), int(w)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=["small", "paper"])
    p.add_argument("--sizes", nargs="+", type=_size, default=[(240, 320), (480, 640)])
    p.add_argument("--points", nargs="+", type=int, default=[20000, 50000])
    p.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    p.add_argument("--spin", nargs="+", choices=["off", "on"], default=["on"],
                   help="ONNX Runtime intra-op thread spinning (m23d_infer.graph.ALLOW_SPINNING); both to compare")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--model", default=None, help="benchmark this ONNX model instead of random-initialised presets")
    p.add_argument("--no-eager", action="store_true", help="skip the PyTorch eager comparison")
    p.add_argument("--cache", default=None, help="folder for the exported random models (reused)")
    p.add_argument("--out", default="bench_results.json")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--worker-args", default="{}", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        kw = json.loads(args.worker_args)
        fn = {"runtime": worker_runtime, "compare": worker_compare, "ceiling": worker_ceiling}[args.worker]
        print(json.dumps(fn(threads=args.threads[0], **kw)))
        return
    check_writable(args.out)
    results = run_grid(args)
    write_results(results, args.out, format_table(results))


if __name__ == "__main__":
    main()
