"""Real RGB-D frames (``../shared/realdata``) -> the 7-Scenes raw layout -> 2D3D-MATR pairs.

One command builds the project's real training data and real validation splits::

    m23d data real datasets/real --shared ../shared/realdata     # or: python -m m23d.data.realdata OUT

Input (see ``../shared/realdata/README.md`` and each folder's README)::

    SHARED/7scenes-redkitchen/camera-intrinsics.txt             3x3 K (fx = fy = 585, cx = 320, cy = 240)
    SHARED/7scenes-redkitchen/seq-01/frame-XXXXXX.{color.jpg,depth.png,pose.txt}
                                        every 2nd frame 0..998; depth mm; pose camera-to-world
    SHARED/tum-fr1-rpy/{rgb,depth,groundtruth}.txt, rgb/T.jpg, depth/T.png
                                        depth 5000 units/m, registered to the colour camera;
                                        groundtruth = colour camera-to-world, 100 Hz motion capture

Output::

    OUT/raw/<scene>/seq-01/frame-NNNNNN.{color.jpg,depth.png,pose.txt}   the converted frames
    OUT/raw/<scene>/camera-intrinsics.txt, OUT/raw/<scene>/sources.txt   K; converted frame <- source files
    OUT/metadata/{train,val,val_kitchen}.pkl                               2D3D-MATR metadata
    OUT/metadata/prepare-report.json, realdata.json                        prepare's report; recipe, counts
    OUT/<scene>/...                    fragments and the paired images (``m23d.data.prepare``'s output)

**Scenes and splits** (by scene, so no validation frame is ever trained on):

- ``7scenes-redkitchen`` -> ``train``: the first ~75 % of the RedKitchen frames.
- ``7scenes-redkitchen-tail`` -> ``val_kitchen``: the last ``tail_fraction`` (20 %) of RedKitchen, a whole
  number of fragments, after a gap of at least one fragment (``gap_frames``) of frames used nowhere, so no
  fragment or image of this split shares a frame with training and the nearest training view is >= 1.7 s away.
  Same room as training: a "new viewpoints" check, not a new scene.
- ``tum-fr1-rpy`` -> ``val``: the held-out real scene (another camera, another room), never trained on.

**Conversion.** Frames are renumbered 0, 1, 2, ... in time order, so prepare's blocks of
``frames_per_fragment`` consecutive frame numbers are blocks of consecutive *available* frames
(RedKitchen ships every 2nd frame: 25 converted frames = 50 recorded frames = 1.7 s, the 3DMatch /
2D3D-MATR fragment length). Colour JPEGs are copied byte for byte (prepare reads ``.color.jpg``); all depth
PNGs are millimetres (uint16, 0 = none), the depth scale of the metadata format.

- RedKitchen: colour and pose copied as they are. 7-Scenes ships one K (its ``camera-intrinsics.txt``: fx = fy =
  585), the depth camera's; its colour and depth cameras are not calibrated to each other. The photos were taken
  by another camera, ``RealDataConfig.kitchen_color_camera`` = (525, 525, 320, 240): measured on the training
  frames by photo-consistency (``bench/kitchen_color_camera.py``: one frame's depth points looked up in two
  frames' photos agree best at f = 525-530, against 585). Each depth frame (mm; 65535 = invalid is read as 0 by
  ``read_depth``) is warped into that camera (:func:`warp_depth`, same pose) and its K written, so colour, depth
  and pose of a frame agree; the cameras' offset of a few cm is not modelled. ``kitchen_color_camera=None``
  copies the depth as it is under 7-Scenes' K (the layout before 2026-12-18).
- TUM fr1/rpy: colour and depth are associated by nearest timestamp, one to one, within
  ``max_time_difference`` (0.02 s), greedily by time difference as the benchmark's ``associate.py`` does
  (:func:`associate`), with its ``--offset`` set to the depth delay below; unmatched frames are dropped.
  The trajectory is interpolated at each time (linear position, quaternion slerp between the bracketing
  motion-capture samples, at most ``max_gt_gap`` apart; :func:`interpolate_trajectory`). A frame's pose is
  the pose at its **colour** timestamp. Its depth map, captured up to 0.02 s earlier or later while the
  camera turns at ~50 deg/s (several pixels at 640x480), is warped into the camera at the colour time with
  the relative ground-truth motion (:func:`warp_depth`, a z-buffered forward warp) and rescaled from 5000
  units/m to millimetres, so colour, depth and pose of a frame agree.

  **Depth delay** (``tum_depth_delay`` = 0.02 s, measured on this copy): the depth frames were captured
  about 20 ms before their listed timestamps. Warping depth frame pairs (every 2nd frame, 4-13 frames apart,
  89 pairs) into each other with the ground truth looked up at ``t_depth - delay``, the share of pixels that
  agree within 3 cm is 0.64 at delay 0, 0.70 at 0.01, **0.74 at 0.02**, 0.72 at 0.03. A photometric check of
  colour frames under the same poses is lowest at a colour delay of about 0, so colour timestamps are kept.
  With the delay, 360 of the 362 colour frames find a depth frame within 0.02 s (capture-time gap median
  6 ms), against 273 (median 13 ms) without.

  **Intrinsics: the ROS default fx = fy = 525, cx = 319.5, cy = 239.5**, which the benchmark documents for
  the registered depth, used without undistortion (the benchmark's calibrated colour model, fx 517.3 with
  k1 = 0.26, is not applied: the registered depth is in the ROS default camera).

**Pairs.** ``m23d.data.prepare`` with ``PrepareConfig(frames_per_fragment=25, min_overlap=0.3)`` (overlap
as synth-v1, the default 2.5 cm fragment voxel) and ``images_per_fragment`` (5) images per block at evenly
spaced offsets (2, 7, 12, 17, 22), each paired with every fragment of its sequence whose overlap is >= 0.3.
Images stay at their native 640x480; training resizes them to the config's input size. ``fusion="tsdf"``
(``m23d data real --fusion tsdf``) fuses the fragments through a TSDF volume instead of voxel centroids
(``m23d.data.prepare``): thinner real fragments, made the way 3DMatch-style 7-Scenes fragments are.

Bad input raises :class:`DataError` naming the missing or malformed file, before any frame of that set is
written (and before the metadata, which prepare writes last).
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from m23d.data.prepare import PrepareConfig, prepare
from m23d_infer.dataset import (
    INTRINSICS_FILE,
    atomic_write_bytes,
    read_depth,
    read_intrinsics,
    read_metadata,
    read_pose,
)
from m23d_infer.errors import DataError, InputFileError
from m23d_infer.metrics import backproject_pixels
from m23d_infer.progress import progress_bar

__all__ = [
    "RealDataConfig",
    "build_real",
    "associate",
    "interpolate_trajectory",
    "warp_depth",
    "read_tum_list",
    "read_tum_trajectory",
    "convert_kitchen",
    "convert_tum",
    "KITCHEN",
    "KITCHEN_TAIL",
    "TUM",
    "TUM_K",
    "SPLITS",
]

KITCHEN_DIR = "7scenes-redkitchen"  # folders under SHARED
TUM_DIR = "tum-fr1-rpy"
KITCHEN = "7scenes-redkitchen"  # scene names in the metadata
KITCHEN_TAIL = "7scenes-redkitchen-tail"
TUM = "tum-fr1-rpy"
#: scene -> split.
SPLITS = {KITCHEN: "train", KITCHEN_TAIL: "val_kitchen", TUM: "val"}
#: TUM's ROS default intrinsics for the registered depth (no distortion), used for TUM fr1/rpy.
TUM_K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
TUM_DEPTH_SCALE = 5000.0  # raw units per metre
MM = 1000.0
SEQ = "seq-01"


@dataclass(frozen=True)
class RealDataConfig:
    """Settings of ``m23d data real`` (defaults: the datasets/real build)."""

    frames_per_fragment: int = 25  # converted frames per fragment (RedKitchen: 50 recorded frames, 1.7 s)
    images_per_fragment: int = 5  # images per block, at evenly spaced offsets
    min_overlap: float = 0.3  # as synth-v1
    tail_fraction: float = 0.2  # RedKitchen's held-out tail (val_kitchen), rounded to whole fragments
    gap_frames: int | None = None  # unused frames between train and the tail; None = frames_per_fragment
    val_kitchen: bool = True  # build the val_kitchen split (else all of RedKitchen is train)
    max_frames: int | None = None  # convert only the first N frames of each set (tests, quick looks)
    max_time_difference: float = 0.02  # s, TUM colour-depth association
    max_gt_gap: float = 0.05  # s, the bracketing motion-capture samples of an interpolated pose
    tum_depth_delay: float = 0.02  # s, TUM fr1 depth timestamps lag the depth's capture (measured; docstring)
    warp_depth: bool = True  # warp TUM depth to the colour timestamp
    # RedKitchen's colour camera (fx, fy, cx, cy; measured by bench/kitchen_color_camera.py, module docstring): the
    # depth is warped into it. None: the depth kept as it is, the photos taken as shot by the depth camera (one K)
    kitchen_color_camera: tuple[float, float, float, float] | None = (525.0, 525.0, 320.0, 240.0)
    fusion: str = "voxel"  # how fragments are fused (PrepareConfig.fusion: "voxel" or "tsdf")

    def offsets(self) -> list[int]:
        F, n = self.frames_per_fragment, self.images_per_fragment
        return sorted({min(F - 1, int((k + 0.5) * F / n)) for k in range(n)})

    def prepare_config(self) -> PrepareConfig:
        return PrepareConfig(
            frames_per_fragment=self.frames_per_fragment, min_overlap=self.min_overlap, fusion=self.fusion
        )

    def check(self) -> None:
        if self.frames_per_fragment < 1:
            raise DataError(f"frames_per_fragment must be >= 1, got {self.frames_per_fragment}")
        if not 1 <= self.images_per_fragment <= self.frames_per_fragment:
            raise DataError(
                f"images_per_fragment must be in [1, {self.frames_per_fragment}], got {self.images_per_fragment}"
            )
        if not 0.0 < self.tail_fraction < 1.0:
            raise DataError(f"tail_fraction must be in (0, 1), got {self.tail_fraction}")
        if self.gap_frames is not None and self.gap_frames < 0:
            raise DataError(f"gap_frames must be >= 0, got {self.gap_frames}")
        cam = self.kitchen_color_camera
        if cam is not None and (len(cam) != 4 or not all(np.isfinite(c) and c > 0 for c in cam)):
            raise DataError(f"kitchen_color_camera must be four positive numbers (fx, fy, cx, cy) or None, got {cam}")
        if self.max_frames is not None and self.max_frames < 1:
            raise DataError(f"max_frames must be >= 1, got {self.max_frames}")
        if not self.max_time_difference > 0 or not self.max_gt_gap > 0 or not abs(self.tum_depth_delay) < 1.0:
            raise DataError("max_time_difference and max_gt_gap must be > 0")
        self.prepare_config().check()


# --------------------------------------------------------------------------- TUM: timestamps and trajectory
def _read_rows(path: Path, what: str) -> list[tuple[int, list[str]]]:
    if not path.is_file():
        raise DataError(f"expected {path} ({what})")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read {path}: {exc}") from None
    return [
        (i + 1, line.split())
        for i, line in enumerate(text.splitlines())
        if line.strip() and not line.lstrip().startswith("#")
    ]


def read_tum_list(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """A TUM ``rgb.txt`` / ``depth.txt``: (N,) float64 timestamps and the N file names, in file order.

    Raises:
        DataError: the file is missing, or a line is not ``timestamp filename``.
    """
    path = Path(path)
    stamps, names = [], []
    for lineno, parts in _read_rows(path, "TUM 'timestamp filename' lines"):
        try:
            if len(parts) != 2:
                raise ValueError
            stamps.append(float(parts[0]))
        except ValueError:
            raise DataError(f"{path}:{lineno}: expected 'timestamp filename', got {' '.join(parts)!r:.80}") from None
        names.append(parts[1])
    if not names:
        raise DataError(f"{path} lists no frames")
    return np.array(stamps), names


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A TUM ``groundtruth.txt``: timestamps (N,), positions (N, 3), unit quaternions (N, 4) as (qx, qy, qz, qw),
    sorted by time.

    Raises:
        DataError: the file is missing, or a line is not ``timestamp tx ty tz qx qy qz qw``.
    """
    path = Path(path)
    rows = []
    for lineno, parts in _read_rows(path, "TUM 'timestamp tx ty tz qx qy qz qw' lines"):
        try:
            if len(parts) != 8:
                raise ValueError
            vals = [float(v) for v in parts]
            if not np.all(np.isfinite(vals)) or np.linalg.norm(vals[4:]) < 1e-6:
                raise ValueError
        except ValueError:
            raise DataError(
                f"{path}:{lineno}: expected 'timestamp tx ty tz qx qy qz qw', got {' '.join(parts)!r:.80}"
            ) from None
        rows.append(vals)
    if len(rows) < 2:
        raise DataError(f"{path} holds {len(rows)} poses; at least 2 are needed to interpolate")
    a = np.array(rows)
    a = a[np.argsort(a[:, 0], kind="stable")]
    q = a[:, 4:] / np.linalg.norm(a[:, 4:], axis=1, keepdims=True)
    return a[:, 0], a[:, 1:4], q


def associate(
    first: np.ndarray, second: np.ndarray, max_difference: float = 0.02, offset: float = 0.0
) -> list[tuple[int, int]]:
    """One-to-one nearest-timestamp association (the TUM benchmark's ``associate.py``).

    Every pair (a, b) with ``|first[a] - (second[b] + offset)| < max_difference`` is a candidate; candidates
    are taken greedily in order of increasing difference, each timestamp at most once.

    Returns:
        [(index into first, index into second)] sorted by the first timestamp.
    """
    a = np.asarray(first, np.float64).reshape(-1)
    b = np.asarray(second, np.float64).reshape(-1) + offset
    if len(a) == 0 or len(b) == 0:
        return []
    order_b = np.argsort(b, kind="stable")
    bs = b[order_b]
    cand = []  # (difference, ia, ib)
    lo = np.searchsorted(bs, a - max_difference, side="left")
    hi = np.searchsorted(bs, a + max_difference, side="right")
    for ia in range(len(a)):
        for k in range(lo[ia], hi[ia]):
            d = abs(a[ia] - bs[k])
            if d < max_difference:
                cand.append((d, ia, int(order_b[k])))
    cand.sort()
    used_a, used_b, out = set(), set(), []
    for _, ia, ib in cand:
        if ia not in used_a and ib not in used_b:
            used_a.add(ia)
            used_b.add(ib)
            out.append((ia, ib))
    return sorted(out)


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation of unit quaternions (..., 4) in (qx, qy, qz, qw) order."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)  # the shorter arc
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    small = sin < 1e-9
    w0 = np.where(small, 1 - s, np.sin((1 - s) * theta) / np.where(small, 1, sin))
    w1 = np.where(small, s, np.sin(s * theta) / np.where(small, 1, sin))
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def interpolate_trajectory(
    t: np.ndarray, xyz: np.ndarray, quat: np.ndarray, query: np.ndarray, max_gap: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world poses at ``query`` times: linear position, slerp rotation between the bracketing samples.

    Args:
        t, xyz, quat: the trajectory (sorted times, (N, 3) positions, (N, 4) quaternions qx qy qz qw).
        query: (Q,) times.
        max_gap: the bracketing samples may be at most this far apart (s); a query outside the trajectory or
            in a longer gap gets no pose.

    Returns:
        poses (Q, 4, 4) float64 (identity where invalid), valid (Q,) bool.
    """
    t = np.asarray(t, np.float64)
    query = np.asarray(query, np.float64).reshape(-1)
    i1 = np.clip(np.searchsorted(t, query, side="right"), 1, len(t) - 1)  # t[i0] <= query <= t[i1]
    i0 = i1 - 1
    span = t[i1] - t[i0]
    valid = (query >= t[0]) & (query <= t[-1]) & (span <= max_gap)
    s = np.where(span > 0, (query - t[i0]) / np.where(span > 0, span, 1.0), 0.0)
    s = np.clip(s, 0.0, 1.0)
    pos = xyz[i0] + s[:, None] * (xyz[i1] - xyz[i0])
    q = _slerp(quat[i0], quat[i1], s)
    T = np.tile(np.eye(4), (len(query), 1, 1))
    T[:, :3, :3] = quaternion_matrix(q)
    T[:, :3, 3] = pos
    T[~valid] = np.eye(4)
    return T, valid


def warp_depth(
    depth: np.ndarray, K: np.ndarray, T_dst_from_src: np.ndarray, K_dst: np.ndarray | None = None
) -> np.ndarray:
    """Forward-warp a z-depth map (m, 0 = none) of the camera ``K`` into another pose, and camera ``K_dst`` (None:
    ``K``; the same image size).

    Each valid pixel is back-projected, moved by ``T_dst_from_src`` and splatted onto the pixels whose centres lie
    within half a pixel of its projection (1 to 4 pixels; exactly its own pixel under the identity); the
    nearest depth wins (z-buffer). Pixels nothing lands on get 0.
    """
    depth = np.asarray(depth, np.float64)
    h, w = depth.shape
    v, u = np.nonzero(depth > 0)
    pts = backproject_pixels(np.stack([u, v], 1), depth[v, u], K)
    M = np.asarray(T_dst_from_src, np.float64)
    K = np.asarray(K if K_dst is None else K_dst, np.float64)
    # written out: a BLAS (N, 3) @ (3, 3) product is far slower here (as in prepare.fuse_fragment)
    x, y, z = (pts[:, 0] * M[r, 0] + pts[:, 1] * M[r, 1] + pts[:, 2] * M[r, 2] + M[r, 3] for r in range(3))
    front = z > 1e-6
    x, y, z = x[front], y[front], z[front]
    uu = (K[0, 0] * x + K[0, 1] * y) / z + K[0, 2]
    vv = K[1, 1] * y / z + K[1, 2]
    idx, zs = [], []
    for cu in (np.ceil(uu - 0.5), np.floor(uu + 0.5)):
        for cv in (np.ceil(vv - 0.5), np.floor(vv + 0.5)):
            ok = (cu >= 0) & (cu < w) & (cv >= 0) & (cv < h)
            idx.append((cv[ok] * w + cu[ok]).astype(np.int64))
            zs.append(z[ok])
    idx, z = np.concatenate(idx), np.concatenate(zs)
    out = np.zeros(h * w)
    if len(idx):
        order = np.argsort(idx + z / (z.max() * 2.0), kind="stable")  # by pixel, then nearest first
        idx, z = idx[order], z[order]
        first = np.ones(len(idx), bool)
        first[1:] = idx[1:] != idx[:-1]
        out[idx[first]] = z[first]
    return out.reshape(h, w)


# --------------------------------------------------------------------------- writing converted frames
def _png_bytes(depth_mm: np.ndarray, path: Path) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", depth_mm)
    if not ok:
        raise DataError(f"could not encode {path}")
    return buf.tobytes()


def _depth_mm(depth_m: np.ndarray) -> np.ndarray:
    return np.clip(np.round(depth_m * MM), 0, 65534).astype(np.uint16)


def _pose_text(T: np.ndarray) -> bytes:
    return "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in T).encode()


def _k_text(K: np.ndarray) -> bytes:
    return "".join(" ".join(f"{v:.9f}" for v in row) + "\n" for row in K).encode()


def _need(path: Path, what: str) -> Path:
    if not path.is_file():
        raise DataError(f"expected {path} ({what})")
    return path


def _kitchen_frames(src: Path) -> list[int]:
    seq = src / SEQ
    if not seq.is_dir():
        raise DataError(f"expected {seq}/frame-000000.pose.txt (7-Scenes layout: {src}/seq-01/)")
    frames = sorted(int(f.name[6:12]) for f in seq.glob("frame-??????.pose.txt"))
    if not frames:
        raise DataError(f"expected {seq / 'frame-000000.pose.txt'} (no pose files in {seq})")
    return frames


def kitchen_layout(n: int, cfg: RealDataConfig) -> tuple[int, int, int]:
    """(train, gap, tail) frame counts of RedKitchen's n converted frames (train and tail whole fragments)."""
    F = cfg.frames_per_fragment
    if not cfg.val_kitchen:
        return F * (n // F), n - F * (n // F), 0
    tail = F * max(1, int(round(n * cfg.tail_fraction / F)))
    gap = F if cfg.gap_frames is None else cfg.gap_frames
    train = F * ((n - tail - gap) // F)
    if train < F:
        raise DataError(
            f"{n} RedKitchen frames are too few for a train fragment, a gap of {gap} and a tail of "
            f"{tail} frames (frames_per_fragment {F}); convert more frames or pass val_kitchen=False"
        )
    return train, n - tail - train, tail


def convert_kitchen(
    src: str | Path, raw: str | Path, cfg: RealDataConfig = RealDataConfig(), progress: bool = True
) -> dict:
    """7-Scenes RedKitchen -> ``raw/7scenes-redkitchen`` (train) and ``raw/7scenes-redkitchen-tail`` (val_kitchen).

    Raises:
        DataError: naming the missing file (intrinsics, a frame's colour, depth or pose) -- checked before writing.
    """
    src, raw = Path(src), Path(raw)
    kf = _need(src / INTRINSICS_FILE, "the 3x3 K of 7-Scenes")
    try:
        K = read_intrinsics(kf)
    except InputFileError as exc:
        raise DataError(str(exc)) from None
    frames = _kitchen_frames(src)
    if cfg.max_frames is not None:
        frames = frames[: cfg.max_frames]
    seq = src / SEQ
    for fr in frames:
        for kind in ("color.jpg", "depth.png", "pose.txt"):
            _need(seq / f"frame-{fr:06d}.{kind}", f"RedKitchen frame {fr}'s {kind.split('.')[0]}")
    n_train, n_gap, n_tail = kitchen_layout(len(frames), cfg)
    parts = (
        [(KITCHEN, frames[:n_train]), (KITCHEN_TAIL, frames[n_train + n_gap :])]
        if n_tail
        else [(KITCHEN, frames[:n_train])]
    )
    cam = cfg.kitchen_color_camera
    K_out = K if cam is None else np.array([[cam[0], 0.0, cam[2]], [0.0, cam[1], cam[3]], [0.0, 0.0, 1.0]])
    with progress_bar(total=n_train + n_tail, desc="convert 7-Scenes", unit="frame", enabled=progress) as bar:
        for scene, part in parts:
            out = raw / scene
            atomic_write_bytes(out / INTRINSICS_FILE, _k_text(K_out))
            warped = "" if cam is None else "; depth warped into the colour camera of camera-intrinsics.txt"
            lines = [f"# converted frame <- {seq} (7-Scenes RedKitchen, every 2nd recorded frame{warped})"]
            for k, fr in enumerate(part):
                stem = f"frame-{fr:06d}"
                dst = out / SEQ / f"frame-{k:06d}"
                try:
                    read_pose(seq / f"{stem}.pose.txt")  # a malformed pose stops the build, naming the file
                except InputFileError as exc:
                    raise DataError(str(exc)) from None
                for kind in ("color.jpg", "pose.txt"):
                    atomic_write_bytes(Path(f"{dst}.{kind}"), (seq / f"{stem}.{kind}").read_bytes())
                depth_src = seq / f"{stem}.depth.png"
                if cam is None:
                    atomic_write_bytes(Path(f"{dst}.depth.png"), depth_src.read_bytes())
                else:
                    depth = warp_depth(read_depth(depth_src, MM), K, np.eye(4), K_out)
                    atomic_write_bytes(Path(f"{dst}.depth.png"), _png_bytes(_depth_mm(depth), depth_src))
                lines.append(f"frame-{k:06d} {SEQ}/{stem}")
                bar.update(1)
            atomic_write_bytes(out / "sources.txt", ("\n".join(lines) + "\n").encode())
    return {
        "source": str(src),
        "frames_source": len(frames),
        "K": K_out.tolist(),
        "depth_K": K.tolist(),
        "depth_warped_to_color_camera": cam is not None,
        "train_frames": [frames[0], frames[n_train - 1]] if n_train else [],
        "gap_frames": [frames[n_train], frames[n_train + n_gap - 1]] if n_gap else [],
        "tail_frames": [frames[n_train + n_gap], frames[-1]] if n_tail else [],
        "counts": {"train": n_train, "gap": n_gap, "tail": n_tail},
    }


def convert_tum(
    src: str | Path, raw: str | Path, cfg: RealDataConfig = RealDataConfig(), progress: bool = True
) -> dict:
    """TUM fr1/rpy -> ``raw/tum-fr1-rpy`` (associated, pose-interpolated, depth warped to the colour time, mm).

    Raises:
        DataError: naming the missing or malformed file (the lists, the trajectory, a listed image).
    """
    src, raw = Path(src), Path(raw)
    t_rgb, rgb = read_tum_list(src / "rgb.txt")
    t_dep, dep = read_tum_list(src / "depth.txt")
    gt_t, gt_xyz, gt_q = read_tum_trajectory(src / "groundtruth.txt")
    t_cap = t_dep - cfg.tum_depth_delay  # when the depth was captured
    matches = associate(t_rgb, t_cap, cfg.max_time_difference)
    T_rgb, ok_rgb = interpolate_trajectory(gt_t, gt_xyz, gt_q, t_rgb[[a for a, _ in matches]], cfg.max_gt_gap)
    T_dep, ok_dep = interpolate_trajectory(gt_t, gt_xyz, gt_q, t_cap[[b for _, b in matches]], cfg.max_gt_gap)
    dropped = {
        "colour without depth": len(t_rgb) - len(matches),
        "depth without colour": len(t_dep) - len(matches),
        "no ground truth": int(np.count_nonzero(~(ok_rgb & ok_dep))),
    }
    keep = [i for i in range(len(matches)) if ok_rgb[i] and ok_dep[i]]
    if cfg.max_frames is not None:
        keep = keep[: cfg.max_frames]
    if not keep:
        raise DataError(
            f"no colour frame of {src / 'rgb.txt'} has a depth frame within {cfg.max_time_difference} s "
            f"and a ground-truth pose"
        )
    for i in keep:
        a, b = matches[i]
        _need(src / rgb[a], f"listed in {src / 'rgb.txt'}")
        _need(src / dep[b], f"listed in {src / 'depth.txt'}")
    out = raw / TUM
    atomic_write_bytes(out / INTRINSICS_FILE, _k_text(TUM_K))
    lines = [
        "# converted frame <- colour, depth, colour time, depth time as listed (TUM fr1/rpy; pose at the colour "
        f"time; depth captured {cfg.tum_depth_delay} s before its listed time, warped to the colour time, mm)"
    ]
    dts, motion_deg = [], []
    with progress_bar(total=len(keep), desc="convert TUM", unit="frame", enabled=progress) as bar:
        for k, i in enumerate(keep):
            a, b = matches[i]
            dst = out / SEQ / f"frame-{k:06d}"
            try:
                d = read_depth(src / dep[b], TUM_DEPTH_SCALE)
            except InputFileError as exc:
                raise DataError(str(exc)) from None
            M = np.linalg.inv(T_rgb[i]) @ T_dep[i]  # depth camera (depth time) -> colour camera (colour time)
            if cfg.warp_depth:
                d = warp_depth(d, TUM_K, M)
            atomic_write_bytes(Path(f"{dst}.depth.png"), _png_bytes(_depth_mm(d), dst))
            atomic_write_bytes(Path(f"{dst}.color.jpg"), (src / rgb[a]).read_bytes())
            atomic_write_bytes(Path(f"{dst}.pose.txt"), _pose_text(T_rgb[i]))
            dts.append(t_cap[b] - t_rgb[a])
            motion_deg.append(float(np.degrees(np.arccos(np.clip((np.trace(M[:3, :3]) - 1) / 2, -1, 1)))))
            lines.append(f"frame-{k:06d} {rgb[a]} {dep[b]} {t_rgb[a]:.6f} {t_dep[b]:.6f}")
            bar.update(1)
    atomic_write_bytes(out / "sources.txt", ("\n".join(lines) + "\n").encode())
    adt = np.abs(dts)
    return {
        "source": str(src),
        "colour_frames": len(t_rgb),
        "depth_frames": len(t_dep),
        "associated": len(matches),
        "converted": len(keep),
        "dropped": dropped,
        "K": TUM_K.tolist(),
        "depth_warped": cfg.warp_depth,
        "depth_delay_s": cfg.tum_depth_delay,
        "abs_capture_dt_s": {"median": round(float(np.median(adt)), 5), "max": round(float(adt.max()), 5)},
        "depth_to_colour_rotation_deg": {
            "median": round(float(np.median(motion_deg)), 3),
            "max": round(float(np.max(motion_deg)), 3),
        },
    }


# --------------------------------------------------------------------------- the build
def build_real(
    shared: str | Path,
    out: str | Path,
    cfg: RealDataConfig = RealDataConfig(),
    progress: bool = True,
    overwrite: bool = False,
    keep_raw: bool = True,
) -> dict:
    """Convert both real sequences into ``out/raw`` and prepare them into ``out`` (see the module docstring).

    Args:
        shared: the ``realdata`` folder (``7scenes-redkitchen/``, ``tum-fr1-rpy/``).
        out: output data root.
        cfg: settings.
        progress: progress bars.
        overwrite: rebuild into a folder that holds a build (its raw, scene and metadata folders are replaced).
        keep_raw: keep ``out/raw`` (the converted frames) after preparing.

    Returns:
        the build record, also written to ``out/metadata/realdata.json``; ``["pairs"]`` is split -> pairs.

    Raises:
        DataError: a missing input file (named), or ``out`` holds a build and ``overwrite`` is False.
    """
    cfg.check()
    t0 = time.perf_counter()
    shared, out = Path(shared), Path(out)
    if not shared.is_dir():
        raise DataError(f"{shared} is not a folder (expected the realdata folder with {KITCHEN_DIR}/ and {TUM_DIR}/)")
    for sub in (KITCHEN_DIR, TUM_DIR):
        if not (shared / sub).is_dir():
            raise DataError(f"expected {shared / sub}/ (see {shared / 'README.md'})")
    info_path = out / "metadata" / "realdata.json"
    if info_path.exists() and not overwrite:
        raise DataError(f"{info_path} exists: {out} already holds a build (pass --overwrite to rebuild)")
    stale = [p for p in (out / "raw", out / "metadata", *(out / s for s in SPLITS)) if p.exists()]
    if stale and not overwrite:
        raise DataError(f"{stale[0]} exists: {out} holds (part of) a build (pass --overwrite to replace it)")
    for p in stale:
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    raw = out / "raw"
    info: dict = {"name": "real", "config": asdict(cfg), "splits": dict(SPLITS)}
    t = time.perf_counter()
    info["kitchen"] = convert_kitchen(shared / KITCHEN_DIR, raw, cfg, progress)
    info["tum"] = convert_tum(shared / TUM_DIR, raw, cfg, progress)
    info["seconds"] = {"convert": round(time.perf_counter() - t, 1)}
    splits = {s: sp for s, sp in SPLITS.items() if (raw / s).is_dir()}
    report = prepare(
        raw, out, cfg.prepare_config(), scene_splits=splits, progress=progress, image_offsets=tuple(cfg.offsets())
    )
    info["seconds"]["prepare"] = round(report.seconds, 1)
    info["image_offsets"] = cfg.offsets()
    info["pairs"] = dict(report.pairs)
    info["images"], info["fragments"] = {}, {}
    for sp in report.pairs:
        rows = read_metadata(out / "metadata" / f"{sp}.pkl")
        info["images"][sp] = len({r["image_file"] for r in rows})
        info["fragments"][sp] = len({r["cloud_file"] for r in rows})
    info["overlap_histogram_pairs"] = report.overlap_histogram_pairs
    info["pose_stats"] = report.pose_stats
    info["skipped"] = {"count": len(report.skipped), "first": report.skipped[:5]}
    if not keep_raw:
        shutil.rmtree(raw, ignore_errors=True)
    info["seconds"]["total"] = round(time.perf_counter() - t0, 1)
    atomic_write_bytes(info_path, (json.dumps(info, indent=1) + "\n").encode())
    return info


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out")
    ap.add_argument("--shared", default="../shared/realdata")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--overwrite", action="store_true")
    a = ap.parse_args(argv)
    info = build_real(a.shared, a.out, RealDataConfig(max_frames=a.max_frames), overwrite=a.overwrite)
    print(json.dumps(info["pairs"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
