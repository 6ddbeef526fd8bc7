"""Smooth hand-held camera paths inside a room, looking at the furniture.

Every few seconds a key frame places the eye 0.9-2.2 m from a target (furniture,
an object, a picture, a wall point) at a hand-held height, in the room's free
space (away from the walls and furniture footprints); eye and look-at point
follow Catmull-Rom splines through the keys, sampled at ``fps`` frames per second
(7-Scenes-like 30 fps spacing, walking speed below ``max_speed``). Hand shake adds
low-frequency jitter to position, view direction and roll.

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
    target_period: tuple[float, float] = (2.0, 4.0)  # seconds between look-at key targets
    view_distance: tuple[float, float] = (0.9, 2.2)  # m, eye-to-target distance at the key frames
    max_speed: float = 0.45  # m/s, key eyes closer than max_speed * period to the previous one
    max_turn_deg: float = 70.0  # deg, change of viewing azimuth between key frames
    height: tuple[float, float] = (1.0, 1.8)  # eye height range (m)
    wall_margin: float = 0.35  # eye keeps this far from the walls (m)
    furniture_margin: float = 0.25  # ... and from furniture footprints (m)
    min_target_distance: float = 0.7  # the interpolated look-at point stays at least this far (m)
    neighbour_radius: float = (
        2.5  # m, the next key target is, with probability stay_near, this close to the current one
    )
    stay_near: float = 0.65
    min_clearance: float = 0.3  # m, the eye keeps at least this distance from every surface
    min_view_depth: float = 0.6  # m, at key frames the median depth of a coarse ray grid is at least this
    shake_position: float = 0.006  # m, std of the positional hand shake
    shake_angle: float = 0.5  # deg, std of the angular hand shake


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
        out.append(
            0.5
            * ((2 * p1) + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3)
        )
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


class _Geometry:
    """Ray casts and distances against the scene mesh (to keep the camera off surfaces and targets visible)."""

    def __init__(self, layout: SceneLayout) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(layout.mesh.vertices), o3d.core.Tensor(layout.mesh.triangles))

    def clear(self, points: np.ndarray, clearance: float) -> bool:
        d = self.scene.compute_distance(self._o3d.core.Tensor(np.asarray(points, np.float32))).numpy()
        return bool(np.all(d > clearance))

    def view_ok(self, eye: np.ndarray, target: np.ndarray, cfg: TrajectoryConfig) -> bool:
        """The target is not hidden (the centre ray reaches it) and the view is not blocked up close."""
        if not self.clear(eye[None], cfg.min_clearance):
            return False
        T = look_at(eye, target)
        g = np.linspace(-0.45, 0.45, 5)
        dirs = np.stack(np.meshgrid(g, g * 0.75), -1).reshape(-1, 2)
        d_cam = np.column_stack([dirs, np.ones(len(dirs))])
        d = d_cam @ T[:3, :3].T
        rays = np.column_stack([np.tile(eye, (len(d), 1)), d]).astype(np.float32)
        z = self.scene.cast_rays(self._o3d.core.Tensor(rays))["t_hit"].numpy()
        r = np.linalg.norm(target - eye)
        centre = z[len(z) // 2]
        return bool(centre > 0.8 * r - 0.1 and np.median(np.where(np.isfinite(z), z, 10.0)) > cfg.min_view_depth)


def _key_frames(
    layout: SceneLayout,
    scene: "_Geometry",
    n_keys: int,
    periods: np.ndarray,
    rng: np.random.Generator,
    cfg: TrajectoryConfig,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Key eyes (n_keys, 3) and key targets (n_keys, 3), or None if no valid chain was found."""
    targets = layout.targets
    eyes, looks = [], []
    ti = int(rng.integers(len(targets)))
    azimuth = rng.uniform(0, 2 * np.pi)
    for k in range(n_keys):
        for attempt in range(60):
            if k > 0:  # next target: near the current one (mostly)
                d = np.linalg.norm(targets[:, :2] - targets[ti, :2], axis=1)
                near = np.nonzero(d < cfg.neighbour_radius)[0]
                cand = near if len(near) and rng.random() < cfg.stay_near else np.arange(len(targets))
                tj = int(rng.choice(cand))
            else:
                tj = ti
            tgt = targets[tj] + rng.normal(0, 0.08, 3)
            az = (
                azimuth + np.radians(rng.uniform(-cfg.max_turn_deg, cfg.max_turn_deg))
                if k > 0
                else rng.uniform(0, 2 * np.pi)
            )
            r = rng.uniform(*cfg.view_distance)
            h = rng.uniform(*cfg.height)
            # the eye is r metres from the target (3-D), looking back along azimuth az
            horiz = np.sqrt(max(r**2 - (h - tgt[2]) ** 2, 0.09))
            eye = np.array([tgt[0] - horiz * np.cos(az), tgt[1] - horiz * np.sin(az), h])
            if not _free(layout, eye[None, :2], cfg)[0] or not scene.view_ok(eye, tgt, cfg):
                continue
            if k > 0 and np.linalg.norm(eye - eyes[-1]) > cfg.max_speed * periods[k - 1]:
                continue
            eyes.append(eye)
            looks.append(tgt)
            ti, azimuth = tj, az
            break
        else:
            return None
    return np.array(eyes), np.array(looks)


def handheld_trajectory(
    layout: SceneLayout,
    n_frames: int,
    rng: np.random.Generator,
    cfg: TrajectoryConfig = TrajectoryConfig(),
    tries: int = 40,
) -> np.ndarray:
    """(n_frames, 4, 4) T_world_from_cam along a smooth hand-held path in ``layout``.

    Key frames every ``target_period`` seconds place the eye ``view_distance`` metres
    from a target (furniture, object, picture, wall point), the next target being
    mostly a neighbour of the current one; eye and look-at point follow Catmull-Rom
    splines through the keys (time-parameterised), the eye stays in free space.
    """
    W, D, _ = layout.room
    fps = cfg.fps
    scene = _Geometry(layout)
    n_keys = max(2, int(np.ceil(n_frames / fps / cfg.target_period[0])) + 2)
    eye = look = None
    for _ in range(tries):
        periods = rng.uniform(*cfg.target_period, size=n_keys)
        keys = _key_frames(layout, scene, n_keys, periods, rng, cfg)
        if keys is None:
            continue
        key_t = np.concatenate([[0.0], np.cumsum(periods[:-1])]) * fps - rng.uniform(0, periods[0] * fps)
        samples = 40
        dense_eye = _catmull_rom(np.column_stack([key_t, keys[0]]), samples)
        dense_look = _catmull_rom(np.column_stack([key_t, keys[1]]), samples)
        if not _free(layout, dense_eye[:, 1:3], cfg).all() or not scene.clear(dense_eye[:, 1:], cfg.min_clearance):
            continue
        frames = np.arange(n_frames, dtype=np.float64)
        eye = np.stack([np.interp(frames, dense_eye[:, 0], dense_eye[:, k]) for k in (1, 2, 3)], axis=1)
        look = np.stack([np.interp(frames, dense_look[:, 0], dense_look[:, k]) for k in (1, 2, 3)], axis=1)
        break
    if eye is None:  # tiny or crowded room: stand near the centre and pan over the targets
        eye = np.tile([W / 2, D / 2, np.mean(cfg.height)], (n_frames, 1))
        idx = rng.integers(0, len(layout.targets), size=n_keys)
        key_t = np.arange(n_keys) * np.mean(cfg.target_period) * fps
        dense = _catmull_rom(np.column_stack([key_t, layout.targets[idx]]), 40)
        frames = np.arange(n_frames, dtype=np.float64)
        look = np.stack([np.interp(frames, dense[:, 0], dense[:, k]) for k in (1, 2, 3)], axis=1)
    eye = eye + cfg.shake_position * _smooth_noise(rng, n_frames, 3, fps)
    # keep the look-at point far enough in front of the eye
    d = look - eye
    dist = np.linalg.norm(d, axis=1, keepdims=True)
    look = eye + d / np.maximum(dist, 1e-9) * np.maximum(dist, cfg.min_target_distance)

    ang = np.radians(cfg.shake_angle) * _smooth_noise(rng, n_frames, 3, fps)
    poses = np.empty((n_frames, 4, 4))
    for i in range(n_frames):
        T = look_at(eye[i], look[i], roll=ang[i, 2])
        ax, ay = ang[i, 0], ang[i, 1]  # small pitch/yaw shake about the camera's own axes
        Rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
        Ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
        T[:3, :3] = T[:3, :3] @ Rx @ Ry
        poses[i] = T
    return poses
