"""Reader of the 2D3D-MATR metadata format (no torch).

A split is a pickle holding a list of dicts, one per image-cloud pair::

    {"scene_name": str,                # e.g. "chess" or "scene-0003"
     "image_file": str,                # colour PNG, relative to the data root
     "depth_file": str,                # depth PNG in millimetres (uint16, 0 = none), same size as the image
     "cloud_file": str,                # .npy (N, 3) float32 point cloud, its own frame (m)
     "overlap": float,                 # see m23d.data.prepare.compute_overlap
     "cloud_to_image": (4, 4) array}   # T_cam_from_cloud: x_cam = R p + t

and each scene has ``<root>/<scene_name>/camera-intrinsics.txt`` (3x3 K, pixel-centre
convention). Paths are relative to the data *root*: the folder holding the pickle,
or its parent when the pickle lies in a folder named ``metadata`` (the 2D3D-MATR
layout ``<root>/metadata/train.pkl``).

Pickles can run code when loaded; :func:`read_metadata` uses a restricted unpickler
that only rebuilds plain Python containers and numpy arrays.
"""
from __future__ import annotations

import io
import os
import pickle
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from m23d_infer.errors import DataError, InputFileError

#: The keys every metadata entry has (2D3D-MATR format).
METADATA_KEYS = ("scene_name", "image_file", "depth_file", "cloud_file", "overlap", "cloud_to_image")
#: Name of the per-scene intrinsics file.
INTRINSICS_FILE = "camera-intrinsics.txt"
#: Depth PNG units per metre (millimetres).
DEPTH_SCALE = 1000.0
#: 7-Scenes stores 65535 where the Kinect had no depth.
DEPTH_INVALID_RAW = 65535


@dataclass
class Pair:
    """One image-cloud pair.

    Attributes:
        image: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 z-depth (m), 0 = no depth.
        cloud: (N, 3) float32 points in the cloud's own frame (m).
        K: (3, 3) float64 intrinsics of ``image``.
        T_cam_from_cloud: (4, 4) float64 ground truth, x_cam = R p + t.
        scene_name, image_file, cloud_file: from the metadata entry.
        overlap: from the metadata entry.
    """

    image: np.ndarray
    depth: np.ndarray
    cloud: np.ndarray
    K: np.ndarray
    T_cam_from_cloud: np.ndarray
    scene_name: str
    image_file: str
    cloud_file: str
    overlap: float


# --------------------------------------------------------------------------- atomic writes
def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename,
    so a reader never sees a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_save_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


# --------------------------------------------------------------------------- small readers
def read_intrinsics(path: str | os.PathLike) -> np.ndarray:
    """(3, 3) float64 K from a whitespace-separated text file (3x3, or fx fy cx cy)."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"intrinsics file not found: {path}")
    try:
        vals = np.loadtxt(path, dtype=np.float64).reshape(-1)
    except ValueError as exc:
        raise InputFileError(f"cannot read intrinsics {path}: {exc}") from None
    if vals.size == 9:
        K = vals.reshape(3, 3)
    elif vals.size == 4:
        K = np.array([[vals[0], 0, vals[2]], [0, vals[1], vals[3]], [0, 0, 1.0]])
    else:
        raise InputFileError(f"intrinsics {path} must hold a 3x3 matrix or fx fy cx cy, found {vals.size} numbers")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise InputFileError(f"intrinsics {path} is not a pinhole matrix [[fx,s,cx],[0,fy,cy],[0,0,1]]: {K.tolist()}")
    return K


def read_pose(path: str | os.PathLike) -> np.ndarray:
    """(4, 4) float64 matrix from a text file (7-Scenes ``frame-NNNNNN.pose.txt``)."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"pose file not found: {path}")
    try:
        T = np.loadtxt(path, dtype=np.float64)
    except ValueError as exc:
        raise InputFileError(f"cannot read pose {path}: {exc}") from None
    if T.shape != (4, 4):
        raise InputFileError(f"pose {path} must be a 4x4 matrix, got shape {T.shape}")
    return T


def read_color(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"image file not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputFileError(f"cannot decode image {path}")
    return np.ascontiguousarray(img[..., ::-1])


def read_depth(path: str | os.PathLike, scale: float = DEPTH_SCALE) -> np.ndarray:
    """(H, W) float32 z-depth (m) from a 16-bit PNG (``scale`` units per metre); 0 (and 65535) = no depth."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"depth file not found: {path}")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputFileError(f"cannot decode depth image {path}")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise InputFileError(f"depth image {path} must be single-channel 16-bit, got {raw.dtype} with shape {raw.shape}")
    d = raw.astype(np.float32) / np.float32(scale)
    d[raw == DEPTH_INVALID_RAW] = 0.0
    return d


def read_cloud_npy(path: str | os.PathLike) -> np.ndarray:
    """(N, 3) float32 from a .npy file."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"cloud file not found: {path}")
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise InputFileError(f"cannot read cloud {path}: {exc}") from None
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise InputFileError(f"cloud {path} must be an (N, 3) array, got shape {arr.shape}")
    return np.ascontiguousarray(arr[:, :3], dtype=np.float32)


# --------------------------------------------------------------------------- metadata
class _SafeUnpickler(pickle.Unpickler):
    _ALLOWED = {
        ("numpy", "ndarray"), ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
        ("collections", "OrderedDict"), ("builtins", "bytearray"),
    }

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in self._ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name} (metadata holds only lists, dicts and arrays)")


def metadata_root(metadata_path: str | os.PathLike) -> Path:
    """The folder the entries' paths are relative to (see the module docstring)."""
    p = Path(metadata_path).resolve().parent
    return p.parent if p.name == "metadata" else p


def read_metadata(path: str | os.PathLike) -> list[dict]:
    """Read and validate a split's metadata pickle.

    Returns:
        list of dicts with :data:`METADATA_KEYS`; ``cloud_to_image`` as (4, 4) float64,
        ``overlap`` as float. Extra keys are kept.

    Raises:
        InputFileError: the file is missing or not a pickle.
        DataError: the pickle is not a list of entries in the 2D3D-MATR format.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"metadata file not found: {path}")
    try:
        with open(path, "rb") as f:
            data = _SafeUnpickler(f).load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, ValueError, TypeError) as exc:
        raise InputFileError(f"{path} is not a readable metadata pickle: {exc}") from None
    if not isinstance(data, list):
        raise DataError(f"{path}: expected a list of pair dicts (2D3D-MATR format), got {type(data).__name__}")
    out = []
    for i, e in enumerate(data):
        if not isinstance(e, dict):
            raise DataError(f"{path}: entry {i} is a {type(e).__name__}, not a dict")
        missing = [k for k in METADATA_KEYS if k not in e]
        if missing:
            raise DataError(f"{path}: entry {i} lacks the keys {missing} (2D3D-MATR format needs {list(METADATA_KEYS)})")
        T = np.asarray(e["cloud_to_image"], dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise DataError(f"{path}: entry {i} cloud_to_image must be a finite 4x4 matrix, got shape {T.shape}")
        entry = dict(e)
        entry["cloud_to_image"] = T
        entry["overlap"] = float(e["overlap"])
        for k in ("scene_name", "image_file", "depth_file", "cloud_file"):
            entry[k] = str(e[k])
        out.append(entry)
    return out


def write_metadata(path: str | os.PathLike, entries: Iterable[dict]) -> None:
    """Write a split's metadata pickle atomically (entries as :func:`read_metadata` returns them)."""
    rows = []
    for e in entries:
        missing = [k for k in METADATA_KEYS if k not in e]
        if missing:
            raise DataError(f"metadata entry lacks the keys {missing}")
        r = dict(e)
        r["cloud_to_image"] = np.asarray(e["cloud_to_image"], dtype=np.float64).reshape(4, 4)
        r["overlap"] = float(e["overlap"])
        rows.append(r)
    atomic_write_bytes(path, pickle.dumps(rows, protocol=4))


def entry_files(entry: dict, root: str | os.PathLike) -> list[Path]:
    """The files an entry refers to: image, depth, cloud and its scene's intrinsics."""
    root = Path(root)
    return [root / entry["image_file"], root / entry["depth_file"], root / entry["cloud_file"],
            root / entry["scene_name"] / INTRINSICS_FILE]


def check_files(entries: Iterable[dict], root: str | os.PathLike) -> None:
    """Raise :class:`DataError` naming the first referenced file that does not exist."""
    seen: set[Path] = set()
    for i, e in enumerate(entries):
        for f in entry_files(e, root):
            if f in seen:
                continue
            if not f.is_file():
                raise DataError(f"metadata entry {i} ({e['scene_name']}) refers to a missing file: {f}")
            seen.add(f)


def load_pair(entry: dict, root: str | os.PathLike, intrinsics_cache: dict | None = None) -> Pair:
    """Load one metadata entry's image, depth, cloud, K and ground-truth pose.

    Args:
        entry: a dict from :func:`read_metadata`.
        root: the data root (:func:`metadata_root`).
        intrinsics_cache: optional dict scene_name -> K, filled on first use.

    Raises:
        DataError: a referenced file is missing (the message names it), or the depth
            image's size differs from the colour image's.
        InputFileError: a referenced file cannot be decoded.
    """
    root = Path(root)
    for f in entry_files(entry, root):
        if not f.is_file():
            raise DataError(f"{entry['scene_name']}: missing file {f}")
    scene = entry["scene_name"]
    if intrinsics_cache is not None and scene in intrinsics_cache:
        K = intrinsics_cache[scene]
    else:
        K = read_intrinsics(root / scene / INTRINSICS_FILE)
        if intrinsics_cache is not None:
            intrinsics_cache[scene] = K
    image = read_color(root / entry["image_file"])
    depth = read_depth(root / entry["depth_file"])
    if depth.shape != image.shape[:2]:
        raise DataError(f"depth {entry['depth_file']} is {depth.shape[1]}x{depth.shape[0]} but the image "
                        f"{entry['image_file']} is {image.shape[1]}x{image.shape[0]}")
    cloud = read_cloud_npy(root / entry["cloud_file"])
    return Pair(
        image=image, depth=depth, cloud=cloud, K=K.copy(),
        T_cam_from_cloud=np.asarray(entry["cloud_to_image"], np.float64).copy(),
        scene_name=scene, image_file=entry["image_file"], cloud_file=entry["cloud_file"],
        overlap=float(entry["overlap"]),
    )
