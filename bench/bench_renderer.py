"""Renderer throughput: frames/s of the synthetic RGB-D renderer.

    python bench/bench_renderer.py                     # 480x640, colour + shadows + sensor noise
    python bench/bench_renderer.py --size 240x320 --frames 40 --depth-only

Renders the frames of one hand-held sequence of a synth-v1-like scene (layout
and texture generation excluded, PNG encoding reported separately). Target:
>= 5 frames/s at 480x640 on 2 cores. Wall time and process CPU time are both
printed; on a shared machine the CPU time per frame is the steadier number.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import cv2

from m23d.data.synth.camera import intrinsics_for_size
from m23d.data.synth.render import Renderer
from m23d.data.synth.writer import SynthConfig, build_scene, frame_rng, sequence_poses


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="480x640", help="HEIGHTxWIDTH")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--depth-only", action="store_true", help="skip colour (what most synth-v1 frames need)")
    ap.add_argument("--no-shadows", action="store_true")
    ap.add_argument("--threads", type=int, default=0, help="Open3D ray-casting threads (0 = all cores)")
    a = ap.parse_args()
    h, w = (int(v) for v in a.size.split("x"))
    cfg = SynthConfig(height=h, width=w, frames_per_sequence=a.frames)
    t = time.perf_counter()
    layout = build_scene(a.seed)
    t_layout = time.perf_counter() - t
    r = Renderer(layout, shadows=not a.no_shadows, nthreads=a.threads)
    K = intrinsics_for_size(h, w)
    poses = sequence_poses(layout, a.seed, 0, cfg)
    r.render(poses[0], K, h, w, frame_rng(a.seed, 0, 0), cfg.depth, cfg.colour, color=not a.depth_only)  # warm-up
    wall0, cpu0 = time.perf_counter(), time.process_time()
    frames = [
        r.render(T, K, h, w, frame_rng(a.seed, 0, i), cfg.depth, cfg.colour, color=not a.depth_only)
        for i, T in enumerate(poses)
    ]
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    t = time.perf_counter()
    for f in frames:
        cv2.imencode(".png", f.depth_mm)
        if f.color is not None:
            cv2.imencode(".png", f.color)
    t_png = (time.perf_counter() - t) / len(frames)
    print(
        json.dumps(
            {
                "size": f"{h}x{w}",
                "frames": len(frames),
                "colour": not a.depth_only,
                "shadows": not a.no_shadows,
                "triangles": layout.mesh.num_triangles,
                "cpu_count": os.cpu_count(),
                "fps_wall": round(len(frames) / wall, 2),
                "ms_per_frame_wall": round(1000 * wall / len(frames), 1),
                "ms_per_frame_cpu": round(1000 * cpu / len(frames), 1),
                "png_encode_ms_per_frame": round(1000 * t_png, 1),
                "layout_s": round(t_layout, 2),
                "load_average": [round(x, 2) for x in os.getloadavg()],
            }
        )
    )


if __name__ == "__main__":
    main()
