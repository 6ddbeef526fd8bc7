"""Where the pose-guided refinement's time goes: the reference (``refine._refine_pose_reference``) against the
fast path (``refine.refine_pose``) on the inputs that one real registration hands it, interleaved call by call in
one process, each part timed by wall clock and by this thread's CPU time (``time.thread_time``: on a loaded
machine the CPU time is the steadier of the two).

    python -m m23d.bench.profile_refine                      # the real TUM frame if ../shared is there, else the sample
    python -m m23d.bench.profile_refine --frame DIR --runs 20 --threads 2 --json out.json

The input is chosen as by ``bench/runtime.py --mode real`` (same options). Parts: ``search`` (the window
search of each radius; of it ``visible`` = projection + z-buffer, and for the fast path ``score`` = the BLAS
window scores and ``pick`` = the maximum and its exact re-scoring), ``lm`` (the pose fits: cv2.solvePnPRefineLM
in the reference, ``pose_fit.fit_pose`` in the fast path without distortion), ``close`` (the fits' inlier test)
and the rest of the function. Both paths must give the same rounds and the same pose within
``runtime.REFERENCE_POSE_TOL``; the script checks it.
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def capture_refine_inputs(model, image, cloud, K, threads: int) -> dict:
    """The arguments Registrar._refine gives refine_pose in one registration (the pose PnP found)."""
    from m23d_infer import Registrar
    from m23d_infer import registrar as registrar_module
    from m23d_infer.postprocess import refine

    reg = Registrar(model, num_threads=threads)
    seen = {}

    def spy(*args):
        seen["args"] = args
        return refine.refine_pose(*args)

    registrar_module.refine_pose = spy
    try:
        res = reg.register(image, cloud, K)
    finally:
        registrar_module.refine_pose = refine.refine_pose
    if "args" not in seen:
        raise SystemExit(f"the registration did not reach the refinement: {res.reason}")
    return {"args": seen["args"], "registration": res}


class _Clock:
    """Wall and thread-CPU seconds per label, summed over the calls of the wrapped functions."""

    def __init__(self):
        self.wall, self.cpu = collections.defaultdict(float), collections.defaultdict(float)
        self.on = True

    def wrap(self, owner, name, label):
        f = getattr(owner, name)

        @functools.wraps(f)
        def timed(*a, **k):
            w0, c0 = time.perf_counter(), time.thread_time()
            try:
                return f(*a, **k)
            finally:
                if self.on:
                    self.wall[label] += time.perf_counter() - w0
                    self.cpu[label] += time.thread_time() - c0

        setattr(owner, name, timed)
        return f


def profile(args_refine: tuple, runs: int) -> dict:
    import cv2

    from m23d.bench.runtime import REFERENCE_POSE_TOL, same_pose_as_reference
    from m23d_infer.postprocess import refine

    clock = _Clock()
    saved = [
        (refine, "_visible_cells", clock.wrap(refine, "_visible_cells", "visible")),
        (refine, "_guided_reference", clock.wrap(refine, "_guided_reference", "search")),
        (refine._WindowSearch, "search", clock.wrap(refine._WindowSearch, "search", "search")),
        (refine._WindowSearch, "_score_windows", clock.wrap(refine._WindowSearch, "_score_windows", "score")),
        (refine._WindowSearch, "_pick", clock.wrap(refine._WindowSearch, "_pick", "pick")),
        (refine, "_close", clock.wrap(refine, "_close", "close")),
        (refine, "fit_pose", clock.wrap(refine, "fit_pose", "lm")),
    ]
    lm = cv2.solvePnPRefineLM

    class _Cv2:  # refine's cv2 with a timed solvePnPRefineLM
        def __getattr__(self, name):
            return getattr(cv2, name)

        @staticmethod
        def solvePnPRefineLM(*a, **k):
            w0, c0 = time.perf_counter(), time.thread_time()
            try:
                return lm(*a, **k)
            finally:
                clock.wall["lm"] += time.perf_counter() - w0
                clock.cpu["lm"] += time.thread_time() - c0

    refine.cv2 = _Cv2()
    variants = {"reference": refine._refine_pose_reference, "fast": refine.refine_pose}
    parts = {v: {"wall": collections.defaultdict(list), "cpu": collections.defaultdict(list)} for v in variants}
    poses = {}
    try:
        for i in range(runs + 1):  # the first round warms up
            for name, fn in variants.items():
                clock.wall.clear()
                clock.cpu.clear()
                w0, c0 = time.perf_counter(), time.thread_time()
                poses[name] = fn(*args_refine)
                wall, cpu = time.perf_counter() - w0, time.thread_time() - c0
                if i == 0:
                    continue
                for kind, total, acc in (("wall", wall, clock.wall), ("cpu", cpu, clock.cpu)):
                    rec = parts[name][kind]
                    rec["total"].append(total)
                    for label in ("search", "visible", "score", "pick", "lm", "close"):
                        rec[label].append(acc.get(label, 0.0))
                    rec["other"].append(total - acc.get("search", 0.0) - acc.get("lm", 0.0) - acc.get("close", 0.0))
    finally:
        refine.cv2 = cv2
        for owner, name, f in saved:
            setattr(owner, name, f)
    a, b = poses["reference"], poses["fast"]
    same = same_pose_as_reference(b.R, b.t, a.R, a.t) and a.radii == b.radii and a.num_matches == b.num_matches
    out = {"runs": runs, "same_pose": same, "pose_tol": REFERENCE_POSE_TOL, "radii": list(b.radii)}
    out["num_matches"] = b.num_matches
    for v, kinds in parts.items():
        out[v] = {kind: {label: float(np.median(x)) for label, x in rec.items()} for kind, rec in kinds.items()}
    out["ratio_reference_over_fast"] = {
        kind: out["reference"][kind]["total"] / out["fast"][kind]["total"] for kind in ("wall", "cpu")
    }
    return out


def format_profile(res: dict) -> str:
    from m23d_infer.tables import markdown_table

    labels = ["total", "search", "visible", "score", "pick", "lm", "close", "other"]
    rows = []
    for v in ("reference", "fast"):
        for kind in ("wall", "cpu"):
            rec = res[v][kind]
            rows.append(
                [
                    v,
                    kind,
                    *[f"{1000 * rec[k]:.1f}" for k in labels],
                    *[f"{100 * rec[k] / rec['total']:.0f}" for k in ("search", "lm")],
                ]
            )
    r = res["ratio_reference_over_fast"]
    return (
        markdown_table(["refine", "clock", *labels, "search%", "lm%"], rows, align=True)
        + f"\n\nms per refine_pose, median of {res['runs']} interleaved calls; reference/fast: wall "
        f"{r['wall']:.2f}x, CPU {r['cpu']:.2f}x; same pose (within {res['pose_tol']:g}): {res['same_pose']}; "
        f"radii {res['radii']}, {res['num_matches']} matches in the last round"
    )


def main(argv=None) -> None:
    from m23d.bench.runtime import make_real_inputs

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=None, help="m23d ONNX model (default: the bundled one)")
    p.add_argument("--image", default=None)
    p.add_argument("--cloud", default=None)
    p.add_argument("--intrinsics", default=None)
    p.add_argument("--frame", default=None)
    p.add_argument("--real-points", type=int, default=20000)
    p.add_argument("--threads", type=int, default=2, help="graph threads of the registration that feeds it")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        desc = make_real_inputs(
            Path(tmp) / "in.npz", args.image, args.cloud, args.intrinsics, args.frame, args.real_points
        )
        data = np.load(Path(tmp) / "in.npz")
        cap = capture_refine_inputs(args.model, data["image"], data["cloud"], data["K"], args.threads)
    n_points = len(cap["args"][5])
    print(
        f"{desc['name']} {desc['image_hw'][0]}x{desc['image_hw'][1]}, {desc['cloud_points']} cloud points, "
        f"{n_points} stage-0 points, fine map {tuple(cap['args'][3].shape)}",
        file=sys.stderr,
    )
    res = profile(cap["args"], args.runs)
    res["input"] = desc
    res["stage0_points"] = n_points
    print(format_profile(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
