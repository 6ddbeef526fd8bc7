"""Colours for the fragments of prepared real splits, for the colour pose (``register(..., color_pose=True)``).

    m23d data colors datasets/real --split val --split val_kitchen     # -> fragment-XXX.colors.npy beside each cloud

A fragment (:mod:`m23d.data.prepare`) is fused from the depth of its block's frames and stored in the frame of the
block's first camera. Each point is coloured by the mean colour of the block's frames that see it: projected into
the frame, inside the image, and within ``max_depth_difference_m`` of that frame's depth (so an occluded point takes
no colour from the surface in front of it). **No image that a split pairs with a fragment colours it**: the frames
within ``exclude_frames`` of any paired image (of the splits given) are left out, so a test image is never compared
with its own pixels. Points no remaining frame sees get alpha 0 and are not drawn.

The colours go beside the cloud as ``<cloud>.colors.npy`` ((N, 4) uint8 RGBA, alpha 255 = coloured), which
:func:`m23d_infer.dataset.load_pair` reads as ``Pair.cloud_colors``. The frames are read from the 7-Scenes layout the
pairs were prepared from (``RAW/<scene>/<sequence>/frame-*.{color,depth,pose}``, ``m23d data real`` keeps it as
``ROOT/raw``); the ground-truth pose of every pair is checked against the frames' poses first.
"""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import numpy as np

from m23d.data.own_depth import sequence_frames
from m23d_infer.dataset import (
    DEPTH_SCALE,
    INTRINSICS_FILE,
    atomic_save_npy,
    colors_path,
    read_color,
    read_metadata,
)
from m23d_infer.errors import DataError
from m23d_infer.io.readers import read_depth, read_intrinsics

#: Largest difference between a point's depth in a frame and that frame's depth for the frame to colour it (m).
MAX_DEPTH_DIFFERENCE_M = 0.03
#: Frames within this many frame numbers of a paired image do not colour any fragment.
EXCLUDE_FRAMES = 1
#: Largest disagreement (m, over the cloud's extent) between a pair's stored pose and its frames' poses.
POSE_CHECK_M = 1e-3


def color_points(
    points: np.ndarray,
    frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    K: np.ndarray,
    max_depth_difference_m: float = MAX_DEPTH_DIFFERENCE_M,
) -> np.ndarray:
    """Mean colour of every point over the frames that see it.

    Args:
        points: (N, 3) points in the cloud frame (m).
        frames: (colour (H, W, 3) uint8, depth (H, W) m, T_cam_from_cloud (4, 4)) per frame.
        K: (3, 3) intrinsics of the frames.

    Returns:
        (N, 4) uint8 RGBA; alpha 0 where no frame sees the point.
    """
    pts = np.asarray(points, np.float64)
    total = np.zeros((len(pts), 3))
    count = np.zeros(len(pts))
    for color, depth, T in frames:
        h, w = depth.shape
        cam = pts @ T[:3, :3].T + T[:3, 3]
        z = cam[:, 2]
        idx = np.flatnonzero(z > 1e-3)
        u = np.rint(K[0, 0] * cam[idx, 0] / z[idx] + K[0, 2]).astype(np.int64)
        v = np.rint(K[1, 1] * cam[idx, 1] / z[idx] + K[1, 2]).astype(np.int64)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx, u, v = idx[inside], u[inside], v[inside]
        d = depth[v, u]
        seen = (d > 0) & (np.abs(d - z[idx]) <= max_depth_difference_m)
        idx, u, v = idx[seen], u[seen], v[seen]
        total[idx] += color[v, u, :3]
        count[idx] += 1
    out = np.zeros((len(pts), 4), np.uint8)
    seen = count > 0
    out[seen, :3] = np.clip(np.rint(total[seen] / count[seen, None]), 0, 255).astype(np.uint8)
    out[seen, 3] = 255
    return out


def _check_pose(entry: dict, poses: dict[int, np.ndarray], points: np.ndarray) -> None:
    a, q = entry["fragment_frames"][0], entry["image_frame"]
    if a not in poses or q not in poses:
        raise DataError(f"{entry['cloud_file']}: frame {a} or {q} of {entry['sequence']} has no pose in the raw frames")
    T = np.linalg.inv(poses[q]) @ poses[a]
    gt = np.asarray(entry["cloud_to_image"], np.float64)
    ext = float(np.abs(points).max()) if len(points) else 1.0
    gap = float(np.abs(T[:3, :3] - gt[:3, :3]).max() * ext + np.abs(T[:3, 3] - gt[:3, 3]).max())
    if gap > POSE_CHECK_M:
        raise DataError(
            f"{entry['image_file']} / {entry['cloud_file']}: the stored pose differs from the raw frames' poses by "
            f"{gap:.3g} m: are these the frames the pairs were prepared from (--raw)?"
        )


def build_fragment_colors(
    root: str | os.PathLike,
    splits: list[str],
    raw: str | os.PathLike | None = None,
    exclude_frames: int = EXCLUDE_FRAMES,
    max_depth_difference_m: float = MAX_DEPTH_DIFFERENCE_M,
    progress: bool = True,
) -> dict:
    """Write the colours of every fragment the splits ``root/metadata/<split>.pkl`` pair with (module docstring).

    Returns:
        {"fragments": count, "coloured_fraction": mean share of points with a colour, "excluded_frames": count}.

    Raises:
        DataError: a split, a fragment's frames or their poses are missing, or a pair's pose disagrees with them.
    """
    from m23d_infer.progress import progress_bar

    root = Path(root)
    raw = root / "raw" if raw is None else Path(raw)
    entries = []
    for name in splits:
        src = root / "metadata" / f"{name}.pkl"
        if not src.is_file():
            raise DataError(f"{src} does not exist: prepare the data first (m23d data real or m23d data prepare)")
        entries += read_metadata(src)
    for e in entries:
        if "fragment_frames" not in e or "sequence" not in e or "image_frame" not in e:
            raise DataError(f"{e['cloud_file']}: the entry has no fragment_frames/sequence/image_frame (a real split?)")
    images = defaultdict(set)  # (scene, sequence) -> frame numbers shown as images
    for e in entries:
        images[e["scene_name"], e["sequence"]].add(int(e["image_frame"]))
    pairs_of: dict[str, list[dict]] = defaultdict(list)  # fragment -> the pairs that show it
    for e in entries:
        pairs_of[e["cloud_file"]].append(e)
    by_seq = defaultdict(list)
    for cloud_file, pairs in pairs_of.items():
        by_seq[pairs[0]["scene_name"], pairs[0]["sequence"]].append((cloud_file, pairs))
    shares, excluded = [], set()
    with progress_bar(total=len(pairs_of), desc="colour fragments", unit="fragment", enabled=progress) as bar:
        for (scene, seq), items in sorted(by_seq.items()):
            K = read_intrinsics(root / scene / INTRINSICS_FILE)
            frames = {n: (c, d, p) for n, c, d, p in sequence_frames(raw / scene / seq)}
            if not frames:
                raise DataError(f"no frames of {scene}/{seq} under {raw} (m23d data real keeps them unless --drop-raw)")
            poses = {n: np.loadtxt(p).reshape(4, 4) for n, (_, _, p) in frames.items()}
            banned = {f + k for f in images[scene, seq] for k in range(-exclude_frames, exclude_frames + 1)}
            for cloud_file, pairs in items:
                points = np.load(root / cloud_file).astype(np.float64)
                for pair in pairs:
                    _check_pose(pair, poses, points)
                a, b = (int(x) for x in pairs[0]["fragment_frames"])
                used = [n for n in range(a, b + 1) if n in frames and n not in banned]
                excluded.update((scene, seq, n) for n in range(a, b + 1) if n in banned)
                views = [
                    (
                        read_color(frames[n][0]),
                        read_depth(frames[n][1], DEPTH_SCALE),
                        np.linalg.inv(poses[n]) @ poses[a],
                    )
                    for n in used
                ]
                rgba = color_points(points, views, K, max_depth_difference_m)
                atomic_save_npy(colors_path(root / cloud_file), rgba)
                shares.append(float((rgba[:, 3] > 0).mean()))
                bar.update(1)
    return {
        "fragments": len(pairs_of),
        "coloured_fraction": round(float(np.mean(shares)), 4) if shares else 0.0,
        "excluded_frames": len(excluded),
    }
