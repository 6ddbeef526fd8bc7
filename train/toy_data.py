"""A tiny synthetic split in the 2D3D-MATR metadata format, for smoke tests and timing (numpy only).

Each scene is an axis-aligned room (floor, ceiling, four walls) with a few
boxes on the floor, ray-cast analytically. The image's grey level is a smooth
function of the 3-D surface point (so image and cloud share structure), the
depth PNG is exact (mm), and the cloud is the voxelised back-projection of
three nearby views in the room frame. This is a plumbing fixture, not a
benchmark: use ``m23d data`` for real synthetic data.

Layout written under ``root``::

    metadata/train.pkl, metadata/val.pkl
    scene-XXX/camera-intrinsics.txt
    scene-XXX/frame-YYY.color.png, frame-YYY.depth.png, cloud-YYY.npy
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from m23d_infer.dataset import INTRINSICS_FILE, atomic_save_npy, write_metadata
from m23d_infer.preprocess.pyramid import voxel_downsample

__all__ = ["write_box_room_split", "box_room_frame"]

_ROOM = np.array([[0.0, 0.0, 0.0], [4.0, 3.5, 2.6]])


def _boxes(rng: np.random.Generator, n: int = 4) -> np.ndarray:
    out = []
    for _ in range(n):
        size = rng.uniform([0.3, 0.3, 0.3], [1.0, 1.0, 1.2])
        lo = np.array([rng.uniform(0.2, 4.0 - size[0] - 0.2), rng.uniform(0.2, 3.5 - size[1] - 0.2), 0.0])
        out.append([lo, lo + size])
    return np.asarray(out)  # (n, 2, 3)


def _cast(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray parameter t (P,), hit normal (P, 3) and surface id (P,) of rays origin + t * dirs."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t_lo, t_hi = (_ROOM[0] - origin) * inv, (_ROOM[1] - origin) * inv
        t_far = np.maximum(t_lo, t_hi)
        t = t_far.min(axis=1)
        axis = t_far.argmin(axis=1)
        sign = np.sign(dirs[np.arange(len(dirs)), axis])
        normal = np.zeros_like(dirs)
        normal[np.arange(len(dirs)), axis] = -sign
        surface = axis * 2 + (sign > 0)
        for b, (lo, hi) in enumerate(boxes):
            t1, t2 = (lo - origin) * inv, (hi - origin) * inv
            tmin_axes = np.minimum(t1, t2)
            tmin, tmax = tmin_axes.max(axis=1), np.maximum(t1, t2).min(axis=1)
            hit = (tmax >= tmin) & (tmin > 1e-6) & (tmin < t)
            if hit.any():
                ax = tmin_axes[hit].argmax(axis=1)
                t[hit] = tmin[hit]
                n = np.zeros((hit.sum(), 3))
                n[np.arange(hit.sum()), ax] = -np.sign(dirs[hit][np.arange(hit.sum()), ax])
                normal[hit] = n
                surface[hit] = 6 + b
    return t, normal, surface


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_world_from_cam (OpenCV camera: x right, y down, z forward)."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def box_room_frame(boxes: np.ndarray, T_world_from_cam: np.ndarray, K: np.ndarray, height: int, width: int):
    """Render (rgb (H, W, 3) uint8, depth (H, W) float32 m) of a room view."""
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    R, o = T_world_from_cam[:3, :3], T_world_from_cam[:3, 3]
    t, normal, surface = _cast(o, rays @ R.T, boxes)  # world rays with unit camera z: t = depth
    p = o + (rays @ R.T) * t[:, None]
    phase = surface * 0.7
    albedo = (
        0.5
        + 0.2 * np.sin(2 * np.pi * p[:, 0] / 0.41 + phase) * np.cos(2 * np.pi * p[:, 1] / 0.53)
        + 0.15 * np.sin(2 * np.pi * p[:, 2] / 0.29 + 2 * phase)
        + 0.1 * np.sign(np.sin(2 * np.pi * (p[:, 0] + p[:, 1] + p[:, 2]) / 0.9))
    )
    light = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    shade = 0.6 + 0.4 * np.abs(normal @ light)
    grey = np.clip(albedo * shade, 0, 1)
    tint = np.stack([grey, grey * (0.9 + 0.1 * np.cos(phase)), grey * (0.9 + 0.1 * np.sin(phase))], -1)
    rgb = np.clip(tint * 255, 0, 255).astype(np.uint8).reshape(height, width, 3)
    return rgb, t.reshape(height, width).astype(np.float32)


def write_box_room_split(
    root: str | Path,
    num_train: int = 2,
    num_val: int = 1,
    height: int = 160,
    width: int = 160,
    num_points: int = 2000,
    seed: int = 0,
) -> Path:
    """Write a toy split (one scene per pair) and return the metadata folder (``root/metadata``).

    Args:
        num_points: the cloud is voxelised at 2.5 cm, then randomly subsampled to at most this many points.
    """
    import cv2

    root = Path(root)
    rng = np.random.default_rng(seed)
    K = np.array([[0.8 * width, 0, (width - 1) / 2], [0, 0.8 * width, (height - 1) / 2], [0, 0, 1.0]])
    splits: dict[str, list[dict]] = {"train": [], "val": []}
    for i in range(num_train + num_val):
        split = "train" if i < num_train else "val"
        scene = f"scene-{i:03d}"
        (root / scene).mkdir(parents=True, exist_ok=True)
        np.savetxt(root / scene / INTRINSICS_FILE, K)
        boxes = _boxes(rng)
        eye = np.array([rng.uniform(1.6, 2.4), rng.uniform(1.4, 2.1), rng.uniform(1.1, 1.5)])
        yaw = rng.uniform(0, 2 * np.pi)
        target = eye + [np.cos(yaw), np.sin(yaw), rng.uniform(-0.5, -0.2)]
        T_wc = _look_at(eye, target)
        rgb, depth = box_room_frame(boxes, T_wc, K, height, width)
        # the cloud: three nearby views, back-projected into the room frame
        pts = []
        for dy in (-0.35, 0.0, 0.35):
            tgt = eye + [np.cos(yaw + dy), np.sin(yaw + dy), target[2] - eye[2]]
            Tv = _look_at(eye + rng.normal(0, 0.05, 3), tgt)
            _, dv = box_room_frame(boxes, Tv, K, height, width)
            v, u = np.nonzero(dv > 0)
            z = dv[v, u]
            cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
            pts.append(cam @ Tv[:3, :3].T + Tv[:3, 3])
        cloud = voxel_downsample(np.concatenate(pts), 0.025)
        if len(cloud) > num_points:
            cloud = cloud[np.sort(rng.choice(len(cloud), num_points, replace=False))]
        stem = f"{scene}/frame-{i:03d}"
        cv2.imwrite(str(root / f"{stem}.color.png"), rgb[:, :, ::-1])
        cv2.imwrite(str(root / f"{stem}.depth.png"), np.clip(np.rint(depth * 1000), 0, 65535).astype(np.uint16))
        atomic_save_npy(root / f"{scene}/cloud-{i:03d}.npy", cloud.astype(np.float32))
        T_cw = np.linalg.inv(T_wc)
        splits[split].append(
            {
                "scene_name": scene,
                "image_file": f"{stem}.color.png",
                "depth_file": f"{stem}.depth.png",
                "cloud_file": f"{scene}/cloud-{i:03d}.npy",
                "overlap": 1.0,
                "cloud_to_image": T_cw,
            }
        )
    meta = root / "metadata"
    meta.mkdir(parents=True, exist_ok=True)
    for name, entries in splits.items():
        write_metadata(meta / f"{name}.pkl", entries)
    return meta
