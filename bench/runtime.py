"""Runtime benchmark: per-stage timings of ``Registrar.register``, ORT vs PyTorch eager on the same
weights and inputs, the graph's FLOPs and achieved GFLOP/s, the machine's matmul ceiling and peak RSS.

Two modes (``--mode``; ``both``, the default, runs the real input first):

* ``real``: one real input (image + cloud + K) through ``Registrar.register`` with a trained model (the bundled
  one unless ``--model``), so that every stage sees the model's real correspondences at the image's own size.
  The input: ``--image/--cloud/--intrinsics`` files; else ``--frame`` (an RGB-D folder: color.png + depth.png,
  TUM depth 5000 / m and K fx = fy = 525, cx = 319.5, cy = 239.5), whose cloud is ``--real-points`` (20,000)
  of its own depth pixels moved by a small known rigid transform (``REAL_SHIFT``); by default the real TUM
  frame in ../shared/realdata/tum-frame when it is there, else the bundled sample (examples/synth-sample).
  ``--compare-reference`` also times the reference postprocess (refinement ``refine._refine_pose_reference``, with
  OpenCV's pose fits; fine matching with one similarity product per pair) in the same process, interleaved call by
  call, and checks that it gives the same inliers and the same pose within ``REFERENCE_POSE_TOL``.
  ``--same-cloud on`` keeps the cloud between calls (the Registrar's cloud cache: more images against one cloud);
  the default ``off`` times every call with its cloud prepared afresh (``Registrar(cloud_cache=0)``).
* ``sweep``: random-weight presets (``--configs``) at ``--sizes`` x ``--points``, with the eager/ORT ratio.

    python -m m23d.bench.runtime --mode real --threads 2 --runs 10 --compare-reference
    python -m m23d.bench.runtime --mode sweep --configs lite small paper --sizes native --points 20000 --threads 2
    m23d bench                                                   # both (the sweep is slow: paper at 480x640)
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
import resource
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
#: The bundled sample (image.png, cloud.ply, K.txt, gt_pose.txt) and the real TUM frame (../shared, absent from a
#: user's checkout).
SAMPLE = HERE.parent / "examples" / "synth-sample"
TUM_FRAME = HERE.parent.parent / "shared" / "realdata" / "tum-frame"
K_TUM = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
TUM_DEPTH_SCALE = 5000.0
#: The known rigid transform that moves a frame's back-projected depth into the cloud frame (cloud = R p_cam + t):
#: 5 degrees about (1, 2, 3) / |(1, 2, 3)|, then (0.05, -0.03, 0.10) m. The true T_cam_from_cloud is its inverse.
REAL_SHIFT = {"angle_deg": 5.0, "axis": (1.0, 2.0, 3.0), "t": (0.05, -0.03, 0.10)}
#: ``--compare-reference``: the fast registration's pose must lie within this (rad, m) of the reference's (the
#: reference refines with OpenCV's Levenberg-Marquardt, the fast path with its own, to the same minimum).
REFERENCE_POSE_TOL = 1e-6


def same_pose_as_reference(R, t, R_ref, t_ref) -> bool:
    """(R, t) lies within ``REFERENCE_POSE_TOL`` of the reference's: the rotation angle between them (rad) and the
    translation's distance (m)."""
    from m23d_infer.metrics import rotation_error_deg, translation_error

    angle = np.radians(rotation_error_deg(np.asarray(R), np.asarray(R_ref)))
    return bool(angle < REFERENCE_POSE_TOL and translation_error(np.asarray(t), np.asarray(t_ref)) < REFERENCE_POSE_TOL)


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
    """This process's peak resident memory (MiB): /proc's VmHWM where there is one. Not ``ru_maxrss``: on Linux a
    child process starts with its parent's high-water mark (kept across fork + exec), so a worker spawned by a
    parent that had imported torch and exported models reported the parent's peak, not its own."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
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


def _shift_transform() -> np.ndarray:
    """REAL_SHIFT as a 4x4 (cloud from camera)."""
    import cv2

    axis = np.asarray(REAL_SHIFT["axis"], np.float64)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(REAL_SHIFT["angle_deg"]))[0]
    T[:3, 3] = REAL_SHIFT["t"]
    return T


def make_real_inputs(
    path: Path,
    image: str | None = None,
    cloud: str | None = None,
    intrinsics: str | None = None,
    frame: str | None = None,
    num_points: int = 20000,
    seed: int = 0,
    depth_path: str | None = None,
) -> dict:
    """Write one real input (image, cloud, K and, where known, the true T_cam_from_cloud and the image's depth in
    metres) to ``path`` (.npz) for the real-mode worker; returns its description. See the module docstring for the
    choice of input."""
    from m23d_infer.io.readers import read_cloud, read_depth, read_image, read_intrinsics, read_pose
    from m23d_infer.metrics import backproject_pixels

    T_gt = np.full((4, 4), np.nan)
    depth_m = np.zeros((0, 0), np.float32)  # none
    if image or cloud or intrinsics:
        if not (image and cloud and intrinsics):
            raise SystemExit("--image, --cloud and --intrinsics go together")
        img, pts, K = read_image(image), read_cloud(cloud), read_intrinsics(intrinsics)
        if depth_path:
            depth_m = read_depth(depth_path)
        desc = {"name": Path(image).name, "image": str(image), "cloud": str(cloud)}
    else:
        folder = Path(frame) if frame else (TUM_FRAME if (TUM_FRAME / "depth.png").is_file() else SAMPLE)
        if (folder / "depth.png").is_file() and (folder / "color.png").is_file():
            img = read_image(folder / "color.png")
            depth = depth_m = read_depth(folder / "depth.png", TUM_DEPTH_SCALE)
            v, u = np.nonzero(depth > 0)
            if len(v) > num_points:
                keep = np.sort(np.random.default_rng(seed).choice(len(v), num_points, replace=False))
                v, u = v[keep], u[keep]
            K = K_TUM
            cam = backproject_pixels(np.stack([u, v], 1).astype(np.float64), depth[v, u], K)
            shift = _shift_transform()
            pts = cam @ shift[:3, :3].T + shift[:3, 3]
            T_gt = np.linalg.inv(shift)
            desc = {"name": folder.name, "frame": str(folder), "shift": REAL_SHIFT, "depth_pixels_used": int(len(v))}
        elif (folder / "image.png").is_file():
            img, pts, K = (
                read_image(folder / "image.png"),
                read_cloud(folder / "cloud.ply"),
                read_intrinsics(folder / "K.txt"),
            )
            T_gt = read_pose(folder / "gt_pose.txt")
            if (folder / "depth.png").is_file():
                depth_m = read_depth(folder / "depth.png")
            desc = {"name": folder.name, "frame": str(folder)}
        else:
            raise SystemExit(f"{folder}: neither color.png + depth.png nor image.png + cloud.ply + K.txt")
    pts = np.asarray(pts, np.float32)
    desc.update({"image_hw": [int(img.shape[0]), int(img.shape[1])], "cloud_points": int(len(pts))})
    np.savez(path, image=img, cloud=pts, K=np.asarray(K, np.float64), T_gt=T_gt, depth=depth_m)
    return desc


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


def worker_real(
    model: str | None,
    inputs: str,
    threads: int,
    runs: int,
    warmup: int,
    spin: bool = True,
    compare_reference: bool = False,
    arena: bool = True,
    depth_pose: bool = False,
    malloc: bool = True,
    same_cloud: bool = False,
) -> dict:
    """Stage timings of Registrar.register on one real input (no torch in this process), its outcome and peak
    RSS (``depth_pose``: the RGB-D pose, with the input's depth; ``same_cloud``: the Registrar keeps the cloud
    between calls, its cloud cache, else ``cloud_cache=0`` and every call prepares it); with
    ``compare_reference`` the reference postprocess too (refinement: ``refine._refine_pose_reference``; fine
    matching: one similarity product per pair, ``matching._FINE_GEMM_MAX_MNK = 0``), call by call after the fast
    one."""
    from m23d_infer import Registrar, graph, memory
    from m23d_infer import registrar as registrar_module
    from m23d_infer.cloud_cache import CLOUD_CACHE_SIZE
    from m23d_infer.metrics import rotation_error_deg, translation_error
    from m23d_infer.postprocess import matching, refine

    graph.ALLOW_SPINNING = bool(spin)
    graph.MEMORY_ARENA = bool(arena)
    memory.TUNE_MALLOC = bool(malloc)
    data = np.load(inputs)
    image, cloud, K, T_gt = data["image"], data["cloud"], data["K"], data["T_gt"]
    rgbd = {}
    if depth_pose:
        if "depth" not in data or data["depth"].size == 0:
            raise SystemExit("--depth-pose needs the image's depth: a --frame with depth.png, or --depth")
        rgbd = {"depth": data["depth"], "depth_pose": True}
    reg = Registrar(model, num_threads=threads, cloud_cache=CLOUD_CACHE_SIZE if same_cloud else 0)
    fine_mnk = matching._FINE_GEMM_MAX_MNK
    variants = {"fast": (refine.refine_pose, fine_mnk)}
    if compare_reference:
        variants["reference"] = (refine._refine_pose_reference, 0)
    timings = {v: {s: [] for s in STAGES} for v in variants}
    faults = {v: [] for v in variants}
    poses: dict = {}
    for i in range(warmup + runs):
        order = list(variants.items())
        for name, (fn, mnk) in order[::-1] if i % 2 else order:  # ABBA: a variant's place in a round evens out
            registrar_module.refine_pose = fn  # what Registrar._refine calls
            matching._FINE_GEMM_MAX_MNK = mnk
            faults_before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            try:
                r = reg.register(image, cloud, K, **rgbd)
            finally:
                registrar_module.refine_pose = refine.refine_pose
                matching._FINE_GEMM_MAX_MNK = fine_mnk
            poses[name] = r
            if i >= warmup:
                faults[name].append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults_before)
                for s in STAGES:
                    timings[name][s].append(r.timings[s])
    assert "torch" not in sys.modules
    r = poses["fast"]
    T = r.T_cam_from_cloud
    out = {
        "model": str(reg.model_path),
        "config": reg.config.name,
        "model_input_hw": list(reg.config.image_size()),
        "stage0_points": _stage0_points(reg, cloud),
        "variants": {v: {s: _stats(t) for s, t in st.items()} for v, st in timings.items()},
        "success": bool(r.success),
        "reason": r.reason,
        "num_correspondences": int(r.num_correspondences),
        "num_inliers": int(r.num_inliers),
        "peak_rss_mib": _peak_rss_mib(),
        "cloud_reused": bool(r.cloud_reused),
        "page_faults_per_call": int(np.median(faults["fast"])),  # minor faults: fresh pages touched in a call
    }
    if np.isfinite(T_gt).all() and r.pose_found:
        out["rre_deg"] = rotation_error_deg(T[:3, :3], T_gt[:3, :3])
        out["rte_m"] = translation_error(T[:3, 3], T_gt[:3, 3])
    if compare_reference:
        ref = poses["reference"]
        T_ref = ref.T_cam_from_cloud
        difference = {
            "rotation_deg": rotation_error_deg(T[:3, :3], T_ref[:3, :3]),
            "translation_m": translation_error(T[:3, 3], T_ref[:3, 3]),
        }
        out["reference_pose_difference"] = difference
        # the fits differ (numpy vs OpenCV's, both at the same minimum): the poses agree within REFERENCE_POSE_TOL
        out["same_as_reference"] = np.array_equal(ref.inliers, r.inliers) and same_pose_as_reference(
            T[:3, :3], T[:3, 3], T_ref[:3, :3], T_ref[:3, 3]
        )
    return out


def _stage0_points(reg, cloud) -> int:
    from m23d_infer.preprocess.pyramid import voxel_downsample

    return min(len(voxel_downsample(np.asarray(cloud, np.float64), reg.config.points.voxel_size)), reg.max_points)


def worker_compare(
    model: str, weights: str, inputs: str, threads: int, runs: int, warmup: int, spin: bool = True
) -> dict:
    """The exported graph (ORT) and the same weights in PyTorch eager on identical inputs."""
    import torch

    from m23d.models import build_matcher
    from m23d_infer.graph import MatcherGraph
    from m23d_infer.graph_io import input_names
    from m23d_infer.preprocess.image import prepare_image
    from m23d_infer.preprocess.pyramid import build_point_pyramid, voxel_downsample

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

    calls = {"ort": ort_call, "eager": eager_call}
    for fn in calls.values():
        for _ in range(warmup):
            fn()
    times = {name: [] for name in calls}
    for _ in range(runs):  # interleaved, so that a change in the machine's load hits both alike
        for name, fn in calls.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    out = {name: _stats(v) for name, v in times.items()}
    out["eager_over_ort"] = out["eager"]["median"] / out["ort"]["median"]
    out["eager_over_ort_per_run"] = _stats(np.asarray(times["eager"]) / np.asarray(times["ort"]))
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
    cmd = [
        sys.executable,
        "-m",
        "m23d.bench.runtime",
        "--worker",
        kind,
        "--threads",
        str(threads),
        "--worker-args",
        json.dumps(kwargs),
    ]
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
        export_matcher(
            matcher,
            cfg,
            default_neighbor_limits(cfg.points),
            onnx_path,
            provenance={"note": "random weights, benchmark only"},
        )
        torch.save(matcher.state_dict(), weights)
    return onnx_path, weights


def _machine() -> dict:
    return {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor(),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }


def _flops(cfg, size, num_points) -> float:
    from m23d.models.complexity import model_complexity

    return model_complexity(cfg, num_points=num_points, height=size[0], width=size[1]).gflops


def run_grid(args) -> dict:
    from m23d_infer.config import get_config
    from m23d_infer.graph import read_model_info

    cache = Path(args.cache or tempfile.mkdtemp(prefix="m23d-bench-"))
    cache.mkdir(parents=True, exist_ok=True)
    results = {
        "machine": _machine(),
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
                size = size or get_config(cfg_name).image_size()  # None: the preset's own size
                cfg = get_config(cfg_name).replace(image_height=size[0], image_width=size[1])
                model, weights = _export_random(cfg_name, size, cache)
            for n in args.points:
                gflops = _flops(cfg, size, n)
                inputs = make_inputs(cfg.points.voxel_size, size, n, cache / f"inputs_{size[0]}x{size[1]}_{n}.npz")
                for t, spin in [(t, spin == "on") for t in args.threads for spin in args.spin]:
                    case = {
                        "config": cfg_name,
                        "size": list(size),
                        "points": n,
                        "threads": t,
                        "spin": spin,
                        "gflops": gflops,
                    }
                    print(
                        f"[bench] {cfg_name} {size[0]}x{size[1]} {n} pts {t} thr spin {spin} ...",
                        file=sys.stderr,
                        flush=True,
                    )
                    case["runtime"] = _run_worker(
                        "runtime",
                        t,
                        model=str(model),
                        inputs=str(inputs),
                        runs=args.runs,
                        warmup=args.warmup,
                        spin=spin,
                    )
                    if weights is not None and not args.no_eager:
                        case["compare"] = _run_worker(
                            "compare",
                            t,
                            model=str(model),
                            weights=str(weights),
                            inputs=str(inputs),
                            runs=args.runs,
                            warmup=args.warmup,
                            spin=spin,
                        )
                    g = case["runtime"]["stages"]["graph"]["median"]
                    case["graph_gflops_per_s"] = gflops / g
                    case["ceiling_fraction"] = case["graph_gflops_per_s"] / results["ceiling"][str(t)]["gflops_per_s"]
                    results["cases"].append(case)
            if args.model is not None:
                break
    return results


def format_table(results: dict) -> str:
    ms = lambda s: f"{1000 * s['median']:.0f}"  # noqa: E731
    head = [
        "config",
        "size",
        "pts",
        "thr",
        "spin",
        *STAGES,
        "outside%",
        "GFLOP",
        "GFLOP/s",
        "%ceil",
        "eager/ort",
        "RSS MiB",
    ]
    rows = []
    for c in results["cases"]:
        st = c["runtime"]["stages"]
        outside = 1 - st["graph"]["median"] / st["total"]["median"]
        rows.append(
            [
                c["config"],
                f"{c['size'][0]}x{c['size'][1]}",
                str(c["points"]),
                str(c["threads"]),
                "on" if c.get("spin") else "off",
                *[ms(st[s]) for s in STAGES],
                f"{100 * outside:.0f}",
                f"{c['gflops']:.1f}",
                f"{c['graph_gflops_per_s']:.0f}",
                f"{100 * c['ceiling_fraction']:.0f}",
                f"{c['compare']['eager_over_ort']:.2f}" if "compare" in c else "-",
                f"{c['runtime']['peak_rss_mib']:.0f}",
            ]
        )
    ceil = ", ".join(f"{t} thr: {v['gflops_per_s']:.0f} GFLOP/s" for t, v in results["ceiling"].items())
    return (
        markdown_table(head, rows, align=True)
        + f"\n\nstage times in ms (median of {results['runs']} runs); matmul ceiling: {ceil}"
    )


def run_real(args) -> dict:
    """The real-input cases (one per thread count): see the module docstring."""
    cache = Path(args.cache or tempfile.mkdtemp(prefix="m23d-bench-"))
    cache.mkdir(parents=True, exist_ok=True)
    inputs = cache / "real_inputs.npz"
    desc = make_real_inputs(
        inputs, args.image, args.cloud, args.intrinsics, args.frame, args.real_points, depth_path=args.depth
    )
    desc["depth_pose"] = bool(args.depth_pose)
    cases = []
    grid = [
        (t, s == "on", a == "on", m == "on", c == "on")
        for t in args.threads
        for s in args.spin
        for a in args.arena
        for m in args.malloc
        for c in args.same_cloud
    ]
    for t, spin, arena, malloc, same_cloud in grid:
        print(
            f"[bench] real {desc['name']} {desc['image_hw'][0]}x{desc['image_hw'][1]} {desc['cloud_points']} pts "
            f"{t} thr spin {spin} arena {arena} malloc {malloc} same cloud {same_cloud} ...",
            file=sys.stderr,
            flush=True,
        )
        case = {
            "threads": t,
            "spin": spin,
            "arena": arena,
            "malloc": malloc,
            "same_cloud": same_cloud,
            "runtime": _run_worker(
                "real",
                t,
                model=args.model,
                inputs=str(inputs),
                runs=args.runs,
                warmup=args.warmup,
                spin=spin,
                compare_reference=args.compare_reference,
                arena=arena,
                depth_pose=args.depth_pose,
                malloc=malloc,
                same_cloud=same_cloud,
            ),
        }
        cases.append(case)
    return {"input": desc, "cases": cases}


def format_real_table(results: dict) -> str:
    real = results["real"]
    ms = lambda s: f"{1000 * s['median']:.0f}"  # noqa: E731
    head = [
        "refine",
        "thr",
        "arena",
        "malloc",
        "same cloud",
        *STAGES,
        "outside%",
        "ok",
        "inliers",
        "RRE deg",
        "RTE m",
        "RSS MiB",
    ]
    rows = []
    for c in real["cases"]:
        rt = c["runtime"]
        for variant, st in rt["variants"].items():
            outside = 1 - st["graph"]["median"] / st["total"]["median"]
            rows.append(
                [
                    variant,
                    str(c["threads"]),
                    "on" if c.get("arena", True) else "off",
                    "on" if c.get("malloc", True) else "off",
                    "on" if c.get("same_cloud", False) else "off",
                    *[ms(st[s]) for s in STAGES],
                    f"{100 * outside:.0f}",
                    "yes" if rt["success"] else "no",
                    str(rt["num_inliers"]),
                    f"{rt['rre_deg']:.2f}" if "rre_deg" in rt else "-",
                    f"{rt['rte_m']:.3f}" if "rte_m" in rt else "-",
                    f"{rt['peak_rss_mib']:.0f}",
                ]
            )
    c0 = real["cases"][0]["runtime"] if real["cases"] else {}
    inp = real["input"]
    note = (
        f"{inp['name']}, {inp['image_hw'][0]}x{inp['image_hw'][1]} image, {inp['cloud_points']} cloud points "
        f"({c0.get('stage0_points', '?')} after voxelisation), model {Path(c0.get('model', '?')).name} "
        f"({c0.get('config', '?')}, input {c0.get('model_input_hw', '?')}); stage times in ms, median of "
        f"{results['runs']} runs"
    )
    same = [c["runtime"].get("same_as_reference") for c in real["cases"] if "same_as_reference" in c["runtime"]]
    if same:
        note += (
            f"; fast postprocess gives the reference's inliers and pose (within {REFERENCE_POSE_TOL:g}): {all(same)}"
        )
    return markdown_table(head, rows, align=True) + "\n\n" + note


def _size(text: str) -> tuple[int, int] | None:
    if text.lower() == "native":
        return None
    h, w = text.lower().split("x")
    return int(h), int(w)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--mode",
        choices=["both", "real", "sweep"],
        default="both",
        help="real: one real input through the trained model; sweep: random-weight presets; both",
    )
    p.add_argument("--image", default=None, help="real mode: the image (with --cloud and --intrinsics)")
    p.add_argument("--cloud", default=None, help="real mode: the cloud (m)")
    p.add_argument("--intrinsics", default=None, help="real mode: K of the image (3x3 text or camera JSON)")
    p.add_argument(
        "--frame",
        default=None,
        help="real mode: an RGB-D folder (color.png + depth.png, TUM conventions) or the sample's layout "
        "(default: ../shared/realdata/tum-frame when present, else examples/synth-sample)",
    )
    p.add_argument("--real-points", type=int, default=20000, help="real mode: depth pixels in a frame's cloud")
    p.add_argument("--depth", default=None, help="real mode: the image's depth (mm PNG) with --image")
    p.add_argument(
        "--depth-pose", action="store_true", help="real mode: time the RGB-D pose (register(..., depth_pose=True))"
    )
    p.add_argument(
        "--compare-reference",
        action="store_true",
        help="real mode: also time the reference postprocess in the same process, call by call",
    )
    p.add_argument("--configs", nargs="+", default=["small", "paper"])
    p.add_argument(
        "--sizes",
        nargs="+",
        type=_size,
        default=[(240, 320), (480, 640)],
        help="HxW, or native (each preset's own size)",
    )
    p.add_argument("--points", nargs="+", type=int, default=[20000, 50000])
    p.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    switches = {
        "--spin": "ONNX Runtime intra-op thread spinning (m23d_infer.graph.ALLOW_SPINNING)",
        "--arena": "real mode: ONNX Runtime's CPU memory arena (m23d_infer.graph.MEMORY_ARENA)",
        "--malloc": "real mode: the Registrar's glibc malloc thresholds (m23d_infer.memory.TUNE_MALLOC)",
        "--same-cloud": "real mode: on = the Registrar keeps the cloud between calls (its cloud cache), off = every "
        "call prepares it (cloud_cache=0)",
    }
    for flag, text in switches.items():
        default = ["off"] if flag == "--same-cloud" else ["on"]
        p.add_argument(flag, nargs="+", choices=["off", "on"], default=default, help=f"{text}; both to compare")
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
        fn = {"runtime": worker_runtime, "compare": worker_compare, "ceiling": worker_ceiling, "real": worker_real}[
            args.worker
        ]
        print(json.dumps(fn(threads=args.threads[0], **kw)))
        return
    check_writable(args.out)
    results, tables = {}, []
    if args.mode in ("both", "real"):
        real = run_real(args)
        results.update(
            {"machine": _machine(), "date": time.strftime("%Y-%m-%d %H:%M"), "runs": args.runs, "real": real}
        )
        tables.append(format_real_table(results))
    if args.mode in ("both", "sweep"):
        results.update(run_grid(args))
        tables.append(format_table(results))
    write_results(results, args.out, "\n\n".join(tables))


if __name__ == "__main__":
    main()
