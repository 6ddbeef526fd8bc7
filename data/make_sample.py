"""Render the bundled sample pair ``examples/synth-sample`` (and the README preview).

    python -m m23d.data.make_sample examples/synth-sample --preview docs/synth-preview.png
    m23d data sample examples/synth-sample --preview docs/synth-preview.png

The scene comes from a held-out seed (``SYNTH_V1.sample_seed()``, used by no
benchmark scene), rendered at the small config's 240x320 with the benchmark's
sensor settings. The pair is a fused fragment (25 frames, 2.5 cm voxels) and an
image from a *different* block of the same sequence with overlap in
[0.5, 0.85]: among the images showing >= 6 materials (furniture rather than a
bare wall), the one with the largest camera rotation relative to the fragment frame.

Files: ``image.png`` (RGB), ``depth.png`` (mm, uint16; optional input),
``cloud.ply`` (binary little-endian float32 x y z, the fragment frame, metres),
``K.txt`` (3x3), ``gt_pose.txt`` (4x4 T_cam_from_cloud: x_cam = R p + t),
``sample.json`` (seed, frames, overlap, how it was made).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np

from m23d.data.benchmark import SYNTH_V1, BenchmarkRecipe
from m23d.data.prepare import FragmentIndex, backproject_image, compute_overlap, fuse_fragment
from m23d.data.synth.camera import intrinsics_for_size
from m23d.data.synth.render import Renderer
from m23d.data.synth.writer import GENERATOR_VERSION, build_scene, frame_rng, sequence_poses
from m23d_infer.dataset import DEPTH_SCALE, atomic_write_bytes
from m23d_infer.errors import DataError
from m23d_infer.metrics import rotation_error_deg

SAMPLE_FRAMES = 300  # 12 blocks of 25, as in synth-v1
MIN_RICHNESS = 6  # prefer images showing at least this many materials (furniture, not a bare wall)
OVERLAP_RANGE = (0.5, 0.85)


def _richness(frame, layout) -> int:
    """Number of materials covering >= 1 % of the frame (a view of furniture, not of a bare wall)."""
    tri = frame.hits.triangle
    mats = layout.mesh.material[tri[tri >= 0]]
    counts = np.bincount(mats, minlength=len(layout.materials))
    return int(np.count_nonzero(counts >= 0.01 * tri.size))


def ply_bytes(points: np.ndarray, comment: str = "") -> bytes:
    """A binary little-endian PLY with float32 x y z vertices."""
    pts = np.ascontiguousarray(points, dtype="<f4").reshape(-1, 3)
    head = "ply\nformat binary_little_endian 1.0\n"
    if comment:
        head += f"comment {comment}\n"
    head += f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    return head.encode("ascii") + pts.tobytes()


def _matrix_text(M: np.ndarray) -> bytes:
    return "".join(" ".join(f"{v:.9f}" for v in row) + "\n" for row in M).encode()


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:  # pragma: no cover
        raise DataError("PNG encoding failed")
    return buf.tobytes()


def depth_colormap(depth_mm: np.ndarray, max_m: float = 4.0) -> np.ndarray:
    """(H, W, 3) uint8 BGR turbo colour map of a depth image (black = no depth)."""
    d = depth_mm.astype(np.float32) / DEPTH_SCALE
    v = np.clip(d / max_m, 0, 1)
    img = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[depth_mm == 0] = 0
    return img


def make_sample(out: str | Path, preview: str | Path | None = None, recipe: BenchmarkRecipe = SYNTH_V1) -> dict:
    """Render the sample into ``out`` (and the preview picture if asked); returns sample.json's dict."""
    out = Path(out)
    seed = recipe.sample_seed()
    cfg = recipe.synth_config()
    pcfg = recipe.prepare
    H, W = recipe.height, recipe.width
    K = intrinsics_for_size(H, W)
    layout = build_scene(seed, cfg.photo_textures)
    renderer = Renderer(layout, shadows=cfg.shadows)
    cfg = dataclasses.replace(cfg, frames_per_sequence=SAMPLE_FRAMES)
    poses = sequence_poses(layout, seed, 0, cfg)
    F = pcfg.frames_per_fragment
    frames = [
        renderer.render(T, K, H, W, frame_rng(seed, 0, i), cfg.depth, cfg.colour, color=(i % F == pcfg.offset()))
        for i, T in enumerate(poses)
    ]
    depth_m = [f.depth_mm.astype(np.float64) / DEPTH_SCALE for f in frames]
    best = None
    for b in range(SAMPLE_FRAMES // F):
        pts = fuse_fragment(
            depth_m[b * F : (b + 1) * F], list(poses[b * F : (b + 1) * F]), K, pcfg.voxel_size, pcfg.max_depth
        )
        index = FragmentIndex(pts, pcfg.overlap_radius)
        for ib in range(SAMPLE_FRAMES // F):
            if ib == b:
                continue
            fr = ib * F + pcfg.offset()
            T_frag_from_img = np.linalg.inv(poses[b * F]) @ poses[fr]
            ov = compute_overlap(
                backproject_image(depth_m[fr], K, pcfg.max_depth, pcfg.overlap_pixel_stride), T_frag_from_img, index
            )
            if not OVERLAP_RANGE[0] <= ov <= OVERLAP_RANGE[1]:
                continue
            rot = rotation_error_deg(T_frag_from_img[:3, :3], np.eye(3))
            key = (min(_richness(frames[fr], layout), MIN_RICHNESS), rot)
            if best is None or key > best[0]:
                best = (key, b, fr, ov, pts, np.linalg.inv(T_frag_from_img))
    if best is None:
        raise DataError("no pair with overlap in the sample range; change the sample seed")
    (_, rot), b, fr, ov, pts, T_cam_from_cloud = best
    atomic_write_bytes(out / "image.png", _png(frames[fr].color[..., ::-1]))
    atomic_write_bytes(out / "depth.png", _png(frames[fr].depth_mm))
    atomic_write_bytes(out / "cloud.ply", ply_bytes(pts, "m23d synth-sample fragment, fragment frame, metres"))
    atomic_write_bytes(out / "K.txt", _matrix_text(K))
    atomic_write_bytes(out / "gt_pose.txt", _matrix_text(T_cam_from_cloud))
    info = {
        "made_by": "python -m m23d.data.make_sample",
        "benchmark_recipe": recipe.name,
        "generator_version": GENERATOR_VERSION,
        "scene_seed": seed,
        "image_size": [H, W],
        "fragment_frames": [b * F, b * F + F - 1],
        "image_frame": fr,
        "overlap": round(ov, 4),
        "rotation_deg": round(rot, 2),
        "translation_m": round(float(np.linalg.norm(T_cam_from_cloud[:3, 3])), 4),
        "cloud_points": int(len(pts)),
        "files": {
            "image.png": "RGB",
            "depth.png": "depth, mm, uint16, 0 = none",
            "cloud.ply": "fragment, metres",
            "K.txt": "3x3 intrinsics",
            "gt_pose.txt": "4x4 T_cam_from_cloud (x_cam = R p + t)",
        },
    }
    atomic_write_bytes(out / "sample.json", (json.dumps(info, indent=1) + "\n").encode())
    if preview is not None:
        pic = np.concatenate([frames[fr].color[..., ::-1], depth_colormap(frames[fr].depth_mm)], axis=1)
        atomic_write_bytes(Path(preview), _png(pic))
    return info


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Render the bundled synth sample pair.")
    ap.add_argument("out", nargs="?", default="examples/synth-sample")
    ap.add_argument("--preview", default=None, help="also write the README preview picture (colour | depth) here")
    a = ap.parse_args()
    print(json.dumps(make_sample(a.out, a.preview), indent=1))
