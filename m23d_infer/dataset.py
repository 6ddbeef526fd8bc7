"""Reader of the 2D3D-MATR metadata format (no torch).

A split is a pickle holding a list of dicts, one per image-cloud pair::

    {"scene_name": str,                # e.g. "chess" or "scene-0003"
     "image_file": str,                # colour PNG, relative to the data root
     "depth_file": str,                # depth PNG in millimetres (uint16, 0 = none), same size as the image
     "cloud_file": str,                # .npy (N, 3) point cloud, its own frame (m)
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
from m23d_infer.io.readers import read_cloud, read_depth, read_image, read_intrinsics, read_pose

__all__ = [
    "read_metadata",
    "write_metadata",
    "load_pair",
    "check_files",
    "metadata_root",
    "Pair",
    "read_color",
    "read_depth",
    "read_intrinsics",
    "read_pose",
    "read_cloud",
]

#: The keys every metadata entry has (2D3D-MATR format).
METADATA_KEYS = ("scene_name", "image_file", "depth_file", "cloud_file", "overlap", "cloud_to_image")
#: Name of the per-scene intrinsics file.
INTRINSICS_FILE = "camera-intrinsics.txt"
#: Depth PNG units per metre (millimetres).
DEPTH_SCALE = 1000.0


@dataclass
class Pair:
    """One image-cloud pair.

    Attributes:
        image: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 z-depth (m), 0 = no depth.
        cloud: (N, 3) float64 points in the cloud's own frame (m).
        K: (3, 3) float64 intrinsics of ``image``.
        T_cam_from_cloud: (4, 4) float64 ground truth, x_cam = R p + t.
        scene_name, image_file, cloud_file: from the metadata entry.
        overlap: from the metadata entry.
        cloud_colors: (N, 4) uint8 RGBA of the cloud's points (alpha 0: no colour) when ``<cloud>.colors.npy``
            lies beside the cloud (``m23d data colors``), else None.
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
    cloud_colors: np.ndarray | None = None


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


def check_writable(path: str | os.PathLike) -> None:
    """Raise InputFileError now if ``path`` cannot be written (a folder, or no permission), so that a long
    run does not find out at its end. Creates the missing parent folders, as the writers do."""
    path = Path(path)
    if path.is_dir():
        raise InputFileError(f"{path} is a folder; pass a file name to write")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".check", dir=path.parent)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise InputFileError(f"cannot write {path}: {exc.strerror or exc}") from None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_save_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


# --------------------------------------------------------------------------- small readers
def read_color(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB (grey is repeated, alpha dropped); other readers: ``m23d_infer.io.readers``."""
    image = read_image(path)
    if image.dtype != np.uint8:
        raise InputFileError(f"colour image {path} must be 8-bit, got {image.dtype}")
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    return np.ascontiguousarray(image[:, :, :3])


# --------------------------------------------------------------------------- metadata
class _SafeUnpickler(pickle.Unpickler):
    _ALLOWED = {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("collections", "OrderedDict"),
        ("builtins", "bytearray"),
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
            raise DataError(
                f"{path}: entry {i} lacks the keys {missing} (2D3D-MATR format needs {list(METADATA_KEYS)})"
            )
        try:
            T = np.asarray(e["cloud_to_image"], dtype=np.float64)
        except (TypeError, ValueError):
            raise DataError(
                f"{path}: entry {i} cloud_to_image must be a finite 4x4 matrix of numbers, "
                f"got {e['cloud_to_image']!r:.80}"
            ) from None
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise DataError(f"{path}: entry {i} cloud_to_image must be a finite 4x4 matrix, got shape {T.shape}")
        entry = dict(e)
        entry["cloud_to_image"] = T
        try:
            entry["overlap"] = float(e["overlap"])
        except (TypeError, ValueError):
            raise DataError(f"{path}: entry {i} overlap must be a number, got {e['overlap']!r:.80}") from None
        for k in ("scene_name", "image_file", "depth_file", "cloud_file"):
            entry[k] = str(e[k])
        out.append(entry)
    return out


def subsample(entries: list[dict], every: int = 1, limit: int | None = None) -> list[dict]:
    """Every ``every``-th entry (an even subsample over all scenes), then at most the first ``limit``.

    Raises:
        DataError: ``every`` < 1.
    """
    if every < 1:
        raise DataError(f"every must be >= 1, got {every}")
    entries = entries[::every]
    return entries if limit is None else entries[: max(0, int(limit))]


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
    return [
        root / entry["image_file"],
        root / entry["depth_file"],
        root / entry["cloud_file"],
        root / entry["scene_name"] / INTRINSICS_FILE,
    ]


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


#: Colours of a cloud ``X.npy`` live beside it as ``X.colors.npy`` ((N, 4) uint8 RGBA; ``m23d data colors``).
COLORS_SUFFIX = ".colors.npy"


def colors_path(cloud_file: str | os.PathLike) -> Path:
    """Where the colours of the cloud ``cloud_file`` live (``COLORS_SUFFIX``)."""
    p = Path(cloud_file)
    return p.with_name(p.name[: -len(p.suffix)] + COLORS_SUFFIX)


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
    depth = read_depth(root / entry["depth_file"], DEPTH_SCALE)
    if depth.shape != image.shape[:2]:
        raise DataError(
            f"depth {entry['depth_file']} is {depth.shape[1]}x{depth.shape[0]} but the image "
            f"{entry['image_file']} is {image.shape[1]}x{image.shape[0]}"
        )
    cloud = read_cloud(root / entry["cloud_file"])
    colors_file = colors_path(root / entry["cloud_file"])
    colors = None
    if colors_file.is_file():
        colors = np.load(colors_file)
        if colors.shape != (len(cloud), 4) or colors.dtype != np.uint8:
            raise DataError(f"{colors_file}: expected ({len(cloud)}, 4) uint8 RGBA, got {colors.shape} {colors.dtype}")
    return Pair(
        image=image,
        depth=depth,
        cloud=cloud,
        K=K.copy(),
        T_cam_from_cloud=np.asarray(entry["cloud_to_image"], np.float64).copy(),
        scene_name=scene,
        image_file=entry["image_file"],
        cloud_file=entry["cloud_file"],
        overlap=float(entry["overlap"]),
        cloud_colors=colors,
    )
