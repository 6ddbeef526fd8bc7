"""Smooth hand-held camera paths inside a room, looking at the furniture.

The eye follows a Catmull-Rom spline through random waypoints in the room's free
space (away from the walls and the furniture footprints, at a hand-held height)
resampled at a walking speed of ``speed`` m/s and ``fps`` frames per second
(7-Scenes-like 30 fps spacing). The look-at point moves smoothly between targets
(furniture, objects, pictures, wall points). Hand shake adds low-frequency
jitter to position, view direction and roll.

Poses are ``T_world_from_cam`` (4x4, camera-to-world), OpenCV camera axes
(x right, y down, z forward), world z up.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from m23d.data.synth.layout import SceneLayout


@dataclass(frozen=True)
class TrajectoryConfig:
    fps: float = 30.0
    speed: tuple[float, float] = (0.15, 0.35)  # walking speed range (m/s)
    height: tuple[float, float] = (1.1, 1.8)  # eye height range (m)
    wall_margin: float = 0.45  # eye keeps this far from the walls (m)
    furniture_margin: float = 0.3  # ... and from furniture footprints (m)
    target_period: tuple[float, float] = (2.0, 4.0)  # seconds between look-at targets
    min_target_distance: float = 0.8  # look-at points at least this far (m)
    shake_position: float = 0.008  # m, std of the positional hand shake
    shake_angle: float = 0.6  # deg, std of the angular hand shake
    waypoint_spacing: tuple[float, float] = (0.6, 1.4)  # m between spline waypoints


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """T_world_from_cam (4x4) of a camera at ``eye`` looking at ``target``, world z up."""
    z = target - eye
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:  # looking straight up/down
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def _catmull_rom(p: np.ndarray, samples_per_segment: int) -> np.ndarray:
    """Dense points on the Catmull-Rom spline through p (K, D) (endpoints duplicated)."""
    q = np.concatenate([p[:1], p, p[-1:]])
    t = np.linspace(0, 1, samples_per_segment, endpoint=False)[:, None]
    out = []
    for i in range(1, len(q) - 2):
        p0, p1, p2, p3 = q[i - 1], q[i], q[i + 1], q[i + 2]
        out.append(0.5 * ((2 * p1) + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3))
    out.append(q[-2:-1])
    return np.concatenate(out)


def _smooth_noise(rng: np.random.Generator, n: int, dims: int, fps: float, freqs=(0.3, 0.7, 1.5, 3.0)) -> np.ndarray:
    """(n, dims) sum of random-phase sinusoids, unit std per dim (hand-shake-like)."""
    t = np.arange(n)[:, None] / fps
    out = np.zeros((n, dims))
    for f in freqs:
        phase = rng.uniform(0, 2 * np.pi, dims)
        out += np.sin(2 * np.pi * f * rng.uniform(0.8, 1.2, dims) * t + phase) / f
    return out / (np.std(out, axis=0, keepdims=True) + 1e-12)


def _free(layout: SceneLayout, xy: np.ndarray, cfg: TrajectoryConfig) -> np.ndarray:
    W, D, _ = layout.room
    m = cfg.wall_margin
    ok = (xy[:, 0] > m) & (xy[:, 0] < W - m) & (xy[:, 1] > m) & (xy[:, 1] < D - m)
    for f in layout.footprints:
        ok &= ~f.contains(xy, cfg.furniture_margin)
    return ok


def handheld_trajectory(layout: SceneLayout, n_frames: int, rng: np.random.Generator,
                        cfg: TrajectoryConfig = TrajectoryConfig(), tries: int = 50) -> np.ndarray:
    """(n_frames, 4, 4) T_world_from_cam along a smooth hand-held path in ``layout``."""
    W, D, _ = layout.room
    fps = cfg.fps
    speed = rng.uniform(*cfg.speed)
    length = max(speed * n_frames / fps, 0.05)
    eye = None
    for _ in range(tries):
        # waypoints by a random walk in free space
        pts = []
        for _ in range(200):
            c = rng.uniform([cfg.wall_margin] * 2, [W - cfg.wall_margin, D - cfg.wall_margin])
            if _free(layout, c[None], cfg)[0]:
                pts.append(c)
                break
        if not pts:
            continue
        total = 0.0
        heading = rng.uniform(0, 2 * np.pi)
        while total < length * 1.3 + 0.5:
            for _ in range(30):
                step = rng.uniform(*cfg.waypoint_spacing)
                h = heading + rng.normal(0, 0.9)
                c = pts[-1] + step * np.array([np.cos(h), np.sin(h)])
                if _free(layout, c[None], cfg)[0]:
                    heading = h
                    pts.append(c)
                    total += step
                    break
            else:
                break
        if len(pts) < 2 or total < min(length, 0.3):
            continue
        z = rng.uniform(*cfg.height, size=len(pts))
        wp = np.column_stack([pts, z])
        dense = _catmull_rom(wp, 200)
        if not _free(layout, dense[:, :2], cfg).all():
            continue
        seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
        s = np.concatenate([[0], np.cumsum(seg)])
        if s[-1] < length:
            continue
        # arc-length resampling with a gently varying speed
        start = rng.uniform(0, s[-1] - length)
        vary = 1 + 0.25 * _smooth_noise(rng, n_frames, 1, fps, freqs=(0.1, 0.25))[:, 0]
        steps = np.concatenate([[0], np.cumsum(np.maximum(vary[1:], 0.2))])
        steps = start + steps / max(steps[-1], 1e-9) * length
        eye = np.stack([np.interp(steps, s, dense[:, k]) for k in range(3)], axis=1)
        break
    if eye is None:  # tiny or crowded room: stand still near the centre and look around
        eye = np.tile([W / 2, D / 2, np.mean(cfg.height)], (n_frames, 1))
    eye = eye + cfg.shake_position * _smooth_noise(rng, n_frames, 3, fps)

    # look-at targets: switch every few seconds, smoothly interpolated
    n_keys = max(2, int(np.ceil(n_frames / fps / cfg.target_period[0])) + 2)
    key_t = np.cumsum(rng.uniform(*cfg.target_period, size=n_keys) * fps) - rng.uniform(0, cfg.target_period[0] * fps)
    key_t = np.concatenate([[min(key_t[0], 0.0) - fps], key_t])
    targets = layout.targets[rng.integers(0, len(layout.targets), size=len(key_t))]
    targets = targets + rng.normal(0, 0.1, targets.shape)
    dense_t = _catmull_rom(np.column_stack([key_t, targets]), 60)
    order = np.argsort(dense_t[:, 0])
    frames = np.arange(n_frames, dtype=np.float64)
    look = np.stack([np.interp(frames, dense_t[order, 0], dense_t[order, k]) for k in (1, 2, 3)], axis=1)
    # keep the look-at point far enough in front of the eye
    d = look - eye
    dist = np.linalg.norm(d, axis=1, keepdims=True)
    look = eye + d / np.maximum(dist, 1e-9) * np.maximum(dist, cfg.min_target_distance)

    ang = np.radians(cfg.shake_angle) * _smooth_noise(rng, n_frames, 3, fps)
    poses = np.empty((n_frames, 4, 4))
    for i in range(n_frames):
        T = look_at(eye[i], look[i], roll=ang[i, 2])
        # small yaw/pitch shake about the camera's own axes
        ax, ay = ang[i, 0], ang[i, 1]
        Rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
        Ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
        T[:3, :3] = T[:3, :3] @ Rx @ Ry
        poses[i] = T
    return poses
