"""Own-depth pairs: every converted frame of a split's scenes paired with its own depth frame, not a fused fragment.

    m23d data own-depth datasets/real --split train        # -> datasets/real/metadata/train_own.pkl

A fused fragment is as thick as its frames' sensor noise and pose errors (``bench/real_gap.py align``: real
fragments lie 1.5-3 cm from the image's own surface, synthetic ones 0.7 cm), and a prepared split uses only a few
images per fragment (RedKitchen's 815 training pairs show 75 images). An own-depth pair takes *every* frame of the
split's scenes in the 7-Scenes layout the pairs were prepared from (``RAW/<scene>/seq-*/frame-*.{color,depth,pose}``;
``m23d data real`` keeps it as ``ROOT/raw``): its image, its depth back-projected (0 < z <= ``max_depth``) and
voxel-downsampled at ``voxel_size``, expressed in the frame of its block's first camera, as the fragments are (block
= ``frames_per_fragment`` consecutive frames, :mod:`m23d.data.prepare`). The cloud is exactly the visible surface with
one depth frame's noise, and the relative poses are the fragments'. Clouds go next to the frames
(``own-frame-XXXXXX.npy``); ``ROOT/metadata/<split>_own.pkl`` holds the entries (paths relative to ROOT, ``overlap``
1, ``fragment_frames`` the block), linked as ``ROOT/metadata-own/<split>.pkl``: ``m23d train --data
ROOT/metadata-own`` trains on the own-depth pairs alone, ``m23d data mix ... --source own=ROOT/metadata-own:R`` mixes
them in.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from m23d.data.prepare import PrepareConfig, backproject_image
from m23d_infer.dataset import DEPTH_SCALE, INTRINSICS_FILE, atomic_save_npy, read_metadata, write_metadata
from m23d_infer.errors import DataError
from m23d_infer.io.readers import read_depth, read_intrinsics
from m23d_infer.preprocess.pyramid import voxel_downsample
from m23d_infer.prior import from_frame

#: The own-depth copy of split S is written as metadata/S + OWN_SUFFIX + .pkl ...
OWN_SUFFIX = "_own"
#: ... and linked as OWN_METADATA/S.pkl, a metadata folder of its own (for ``m23d train --data`` or a mix source).
OWN_METADATA = "metadata-own"
#: A frame whose back-projected depth keeps fewer points than this gives no pair.
MIN_OWN_POINTS = 50
#: Colour image suffixes looked for beside each frame's pose, in this order.
COLOR_SUFFIXES = (".color.png", ".color.jpg")


def own_depth_cloud(depth_m: np.ndarray, K: np.ndarray, T_cam_from_cloud: np.ndarray, cfg: PrepareConfig) -> np.ndarray:
    """(N, 3) float32 cloud-frame points (m) of a depth image (H, W, metres, 0 = none) with intrinsics K (3, 3):
    back-projected into the camera, voxelised at ``cfg.voxel_size``, moved by ``T_cam_from_cloud``'s inverse."""
    cam = voxel_downsample(backproject_image(np.nan_to_num(depth_m, nan=0.0), K, cfg.max_depth), cfg.voxel_size)
    return from_frame(np.asarray(T_cam_from_cloud, np.float64), cam).astype(np.float32)


def sequence_frames(seq: Path) -> list[tuple[int, Path, Path, Path]]:
    """(frame number, colour, depth, pose) of every frame of a sequence folder with all three files."""
    out = []
    for pose in sorted(seq.glob("frame-*.pose.txt")):
        stem = pose.name[: -len(".pose.txt")]
        color = next((seq / (stem + s) for s in COLOR_SUFFIXES if (seq / (stem + s)).is_file()), None)
        depth = seq / (stem + ".depth.png")
        if color is not None and depth.is_file():
            out.append((int(stem.split("-")[1]), color, depth, pose))
    return out


def build_own_depth(
    root: str | os.PathLike, split: str, raw: str | os.PathLike | None = None, cfg: PrepareConfig = PrepareConfig()
) -> Path:
    """Write the own-depth pairs of the scenes of ``root/metadata/<split>.pkl`` (module docstring) from the frames
    under ``raw`` (default ``root/raw``); returns the metadata path.

    Raises:
        DataError: the split or a scene's frames are missing, or no frame has ``MIN_OWN_POINTS`` depth points.
    """
    root = Path(root)
    raw = root / "raw" if raw is None else Path(raw)
    src = root / "metadata" / f"{split}.pkl"
    if not src.is_file():
        raise DataError(f"{src} does not exist: prepare the data first (m23d data real or m23d data prepare)")
    out = []
    for scene in sorted({e["scene_name"] for e in read_metadata(src)}):
        K = read_intrinsics(root / scene / INTRINSICS_FILE)
        seqs = sorted(p for p in (raw / scene).glob("seq-*") if p.is_dir())
        if not seqs:
            raise DataError(f"no frames of {scene} under {raw / scene} (m23d data real keeps them unless --drop-raw)")
        for seq in seqs:
            frames = sequence_frames(seq)
            poses = [np.loadtxt(f[3]).reshape(4, 4) for f in frames]
            for i, (number, color, depth_file, _) in enumerate(frames):
                ref = (i // cfg.frames_per_fragment) * cfg.frames_per_fragment
                T = np.linalg.inv(poses[i]) @ poses[ref]  # cloud frame = the block's first camera
                cloud = own_depth_cloud(read_depth(depth_file, DEPTH_SCALE), K, T, cfg)
                if len(cloud) < MIN_OWN_POINTS:
                    continue
                cloud_file = seq / f"own-frame-{number:06d}.npy"
                atomic_save_npy(cloud_file, cloud)
                last = frames[min(ref + cfg.frames_per_fragment, len(frames)) - 1][0]
                out.append(
                    {
                        "scene_name": scene,
                        "image_file": os.path.relpath(color, root),
                        "depth_file": os.path.relpath(depth_file, root),
                        "cloud_file": os.path.relpath(cloud_file, root),
                        "overlap": 1.0,
                        "cloud_to_image": T,
                        "sequence": seq.name,
                        "image_frame": number,
                        "fragment_frames": [frames[ref][0], last],
                    }
                )
    if not out:
        raise DataError(f"no frame of the scenes of {src} has {MIN_OWN_POINTS} depth points within {cfg.max_depth} m")
    dst = root / "metadata" / f"{split}{OWN_SUFFIX}.pkl"
    write_metadata(dst, out)
    link = root / OWN_METADATA / f"{split}.pkl"
    link.parent.mkdir(exist_ok=True)
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(Path("..") / "metadata" / dst.name)  # resolves into metadata/: the paths' root stays ROOT
    return dst
