"""Fine matching on the inputs one real registration hands it: the reference similarity products (one OpenBLAS
product per coarse pair, threaded by OpenBLAS when large) against row blocks small enough to run on one thread
(``matching._FINE_GEMM_MAX_MNK``), interleaved in one process; wall clock and process CPU time (all threads), and
whether both give the same matches.

    python -m m23d.bench.profile_fine [--frame DIR] [--runs 10] [--threads 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> None:
    from m23d.bench.runtime import make_real_inputs
    from m23d_infer import Registrar
    from m23d_infer import registrar as registrar_module
    from m23d_infer.postprocess import matching

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=None)
    p.add_argument("--frame", default=None)
    p.add_argument("--real-points", type=int, default=20000)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=10)
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        desc = make_real_inputs(Path(tmp) / "in.npz", frame=args.frame, num_points=args.real_points)
        data = np.load(Path(tmp) / "in.npz")
        reg = Registrar(args.model, num_threads=args.threads)
        seen = {}

        def spy(*a):
            seen["args"] = a
            return matching.fine_match(*a)

        registrar_module.fine_match = spy
        try:
            reg.register(data["image"], data["cloud"], data["K"])
        finally:
            registrar_module.fine_match = matching.fine_match
    blocked = matching._FINE_GEMM_MAX_MNK
    variants = {"reference": 0, "blocked": blocked}
    times = {v: ([], []) for v in variants}
    out = {}
    try:
        for i in range(args.runs + 1):
            for name, mnk in variants.items():
                matching._FINE_GEMM_MAX_MNK = mnk
                w0, c0 = time.perf_counter(), time.process_time()
                out[name] = matching.fine_match(*seen["args"])
                if i:
                    times[name][0].append(time.perf_counter() - w0)
                    times[name][1].append(time.process_time() - c0)
    finally:
        matching._FINE_GEMM_MAX_MNK = blocked
    a, b = out["reference"], out["blocked"]
    same = np.array_equal(a.pixel_indices, b.pixel_indices) and np.array_equal(a.point_indices, b.point_indices)
    print(f"{desc['name']}: {len(seen['args'][2])} coarse pairs, {len(a)} fine matches")
    for name, (w, c) in times.items():
        print(f"  {name:9s}: wall {1000 * np.median(w):7.1f} ms, process CPU {1000 * np.median(c):7.1f} ms")
    rw = np.median(times["reference"][0]) / np.median(times["blocked"][0])
    rc = np.median(times["reference"][1]) / np.median(times["blocked"][1])
    diff = float(np.abs(a.scores - b.scores).max()) if same and len(a) else float("nan")
    print(
        f"  reference/blocked: wall {rw:.2f}x, CPU {rc:.2f}x; same matches in the same order: {same}; "
        f"max score difference {diff:.1e}"
    )


if __name__ == "__main__":
    main()
