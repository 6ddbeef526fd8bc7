"""File readers and writers for images, depth maps, clouds, intrinsics and poses.

Every failure raises ``InputFileError`` naming the file and what is wrong
(missing, a directory, empty, unknown extension, unreadable, truncated, wrong
content); no traceback from OpenCV, Open3D or numpy leaks out.

Conventions: images come back RGB(A) (OpenCV's BGR is converted), 16-bit kept;
depth in metres (float32, 0 = missing); clouds (N, 3) float64 metres; K (3, 3)
float64 pixels; poses (4, 4) float64.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from m23d_infer.errors import InputFileError

__all__ = [
    "read_image",
    "read_depth",
    "read_cloud",
    "read_intrinsics",
    "read_camera",
    "read_pose",
    "write_cloud_ply",
    "IMAGE_EXTENSIONS",
    "DEPTH_EXTENSIONS",
    "CLOUD_EXTENSIONS",
    "INTRINSICS_EXTENSIONS",
    "POSE_EXTENSIONS",
]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DEPTH_EXTENSIONS = (".png", ".tif", ".tiff", ".npy")
CLOUD_EXTENSIONS = (".ply", ".pcd", ".xyz", ".txt", ".npy")
INTRINSICS_EXTENSIONS = (".txt", ".json")
POSE_EXTENSIONS = (".txt",)
#: 7-Scenes marks missing depth with this raw value.
_DEPTH_INVALID_U16 = 65535


def _check_file(path, extensions) -> Path:
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in extensions:
        raise InputFileError(f"{p}: unknown extension {ext or '(none)'!r}; supported: {', '.join(extensions)}")
    if not p.exists():
        raise InputFileError(f"{p}: file not found")
    if p.is_dir():
        raise InputFileError(f"{p}: is a directory, expected a file")
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise InputFileError(f"{p}: cannot be read ({exc.strerror})") from None
    if size == 0:
        raise InputFileError(f"{p}: file is empty")
    if not os.access(p, os.R_OK):
        raise InputFileError(f"{p}: permission denied")
    return p


def _read_bytes(p: Path) -> bytes:
    try:
        return p.read_bytes()
    except OSError as exc:
        raise InputFileError(f"{p}: cannot be read ({exc.strerror})") from None


def _truncation(p: Path, data: bytes) -> str:
    """A reason if a PNG/JPEG is visibly cut short, else ''."""
    ext = p.suffix.lower()
    if ext == ".png" and data.startswith(b"\x89PNG") and b"IEND" not in data[-32:]:
        return "PNG is truncated (no IEND chunk at the end)"
    if ext in (".jpg", ".jpeg") and data.startswith(b"\xff\xd8") and b"\xff\xd9" not in data[-16:]:
        return "JPEG is truncated (no end-of-image marker)"
    return ""


def _decode_image(p: Path, extensions) -> np.ndarray:
    import cv2

    p = _check_file(p, extensions)
    data = _read_bytes(p)
    cut = _truncation(p, data)
    if cut:
        raise InputFileError(f"{p}: {cut}")
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise InputFileError(f"{p}: OpenCV cannot decode it ({str(exc).strip().splitlines()[-1]})") from None
    if img is None or img.size == 0:
        raise InputFileError(f"{p}: not a readable image (corrupt or not really {p.suffix.lower()})")
    return img


def read_image(path) -> np.ndarray:
    """Read an image as HxW (grey), HxWx3 (RGB) or HxWx4 (RGBA), uint8 or uint16 as stored.

    Palette PNGs come back expanded to RGB (RGBA with transparency).
    """
    import cv2

    img = _decode_image(Path(path), IMAGE_EXTENSIONS)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    elif img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return np.ascontiguousarray(img)


def read_depth(path, scale: float = 1000.0) -> np.ndarray:
    """Read a depth map as (H, W) float32 metres, 0 where missing.

    Args:
        path: .png / .tif (16-bit), or .npy.
        scale: raw units per metre for integer maps (1000 = millimetres).
            Floating-point maps are taken as metres already. The raw value
            65535 (7-Scenes' "no depth") and NaN/negative values become 0.
    """
    p = Path(path)
    if not scale > 0:
        raise InputFileError(f"{p}: depth scale must be > 0, got {scale}")
    if p.suffix.lower() == ".npy":
        raw = _load_npy(_check_file(p, DEPTH_EXTENSIONS))
    else:
        raw = _decode_image(p, DEPTH_EXTENSIONS)
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[:, :, 0]
    if raw.ndim != 2:
        raise InputFileError(f"{p}: a depth map must have one channel, got shape {raw.shape}")
    if raw.dtype == np.uint8:
        raise InputFileError(
            f"{p}: an 8-bit depth map cannot hold depth; save it as 16-bit (e.g. millimetres) or float"
        )
    if np.issubdtype(raw.dtype, np.integer):
        d = raw.astype(np.float32) / np.float32(scale)
        if raw.dtype == np.uint16:
            d[raw == _DEPTH_INVALID_U16] = 0
    elif np.issubdtype(raw.dtype, np.floating):
        d = raw.astype(np.float32)
    else:
        raise InputFileError(f"{p}: depth must be integer or float, got dtype {raw.dtype}")
    d[~np.isfinite(d) | (d < 0)] = 0
    return d


def _load_npy(p: Path) -> np.ndarray:
    try:
        arr = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise InputFileError(f"{p}: not a readable .npy array (truncated or not numpy format: {exc})") from None
    if not isinstance(arr, np.ndarray):
        raise InputFileError(f"{p}: expected one array, got {type(arr).__name__}")
    return arr


def _load_text(p: Path) -> np.ndarray:
    data = _read_bytes(p)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputFileError(f"{p}: not a text file") from None
    rows = [line.replace(",", " ").split() for line in text.splitlines()]
    rows = [r for r in rows if r and not r[0].startswith("#")]
    if not rows:
        raise InputFileError(f"{p}: contains no numbers")
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise InputFileError(f"{p}: rows have different numbers of values {sorted(widths)} (truncated?)")
    try:
        return np.array(rows, dtype=np.float64)
    except ValueError as exc:
        raise InputFileError(f"{p}: not a table of numbers ({exc})") from None


def read_cloud(path) -> np.ndarray:
    """Read a point cloud as (N, 3) float64 (m, the file's frame): .ply/.pcd via Open3D, .xyz/.txt text
    (x y z [...]), .npy (N, >=3).

    Extra columns (colours, normals) are ignored. float64, so that geo-referenced coordinates (e.g. UTM,
    ~1e6 m, where float32 steps are 0.06-0.5 m) keep their precision until the runtime re-centres them.
    """
    p = _check_file(path, CLOUD_EXTENSIONS)
    ext = p.suffix.lower()
    if ext in (".ply", ".pcd"):
        import open3d as o3d

        _check_cloud_header(p)
        try:
            with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
                pc = o3d.io.read_point_cloud(str(p), format="auto")
        except (RuntimeError, ValueError, OSError) as exc:
            raise InputFileError(f"{p}: Open3D cannot read it ({exc})") from None
        pts = np.asarray(pc.points)
        if len(pts) == 0:
            raise InputFileError(f"{p}: no points could be read (empty, truncated or corrupt {ext})")
    elif ext == ".npy":
        pts = _load_npy(p)
    else:
        pts = _load_text(p)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise InputFileError(f"{p}: expected N rows of x y z (and optional extra columns), got shape {pts.shape}")
    if len(pts) == 0:
        raise InputFileError(f"{p}: contains no points")
    if not np.issubdtype(pts.dtype, np.number):
        raise InputFileError(f"{p}: point coordinates must be numbers, got dtype {pts.dtype}")
    return np.ascontiguousarray(pts[:, :3], dtype=np.float64)


def read_cloud_colors(path) -> np.ndarray | None:
    """The per-point colours of a cloud file, as (N, 3) uint8 RGB in the rows of :func:`read_cloud`, or None when
    the file carries none: .ply/.pcd colours (Open3D), columns 4-6 of .npy/.xyz/.txt (0-255, or all in [0, 1]).

    Raises:
        InputFileError: the file cannot be read, or its colour columns are out of range.
    """
    from m23d_infer.errors import InputShapeError
    from m23d_infer.preprocess.validate import validate_colors

    p = _check_file(path, CLOUD_EXTENSIONS)
    ext = p.suffix.lower()
    if ext in (".ply", ".pcd"):
        import open3d as o3d

        _check_cloud_header(p)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            pc = o3d.io.read_point_cloud(str(p), format="auto")
        if not pc.has_colors():
            return None
        cols = np.asarray(pc.colors)
    else:
        arr = _load_npy(p) if ext == ".npy" else _load_text(p)
        if arr.ndim != 2 or arr.shape[1] < 6:
            return None
        cols = arr[:, 3:6]
        if np.issubdtype(cols.dtype, np.floating) and np.isfinite(cols).all() and cols.max() > 1:
            cols = np.rint(cols)  # a text or float array holds 0-255 colours as floats
            if cols.min() >= 0 and cols.max() <= 255:
                cols = cols.astype(np.uint8)
    try:
        return validate_colors(cols, -1)[0]
    except InputShapeError as exc:
        raise InputFileError(f"{p}: {exc}") from None


_PLY_SIZES = {
    "char": 1,
    "uchar": 1,
    "int8": 1,
    "uint8": 1,
    "short": 2,
    "ushort": 2,
    "int16": 2,
    "uint16": 2,
    "int": 4,
    "uint": 4,
    "int32": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}


def _check_cloud_header(p: Path) -> None:
    """Header checks, and for PLY a size check, so that truncated files are refused before Open3D reads them."""
    data = _read_bytes(p)
    head = data[:65536]
    ext = p.suffix.lower()
    if ext == ".pcd":
        _check_pcd(p, data)
        return
    if not head.startswith(b"ply"):
        raise InputFileError(f"{p}: not a PLY file (no 'ply' magic line)")
    end = head.find(b"end_header")
    if end < 0:
        raise InputFileError(f"{p}: PLY header is incomplete (truncated?)")
    body_start = head.index(b"\n", end) + 1 if b"\n" in head[end:] else len(data)
    lines = head[:end].decode("ascii", "replace").splitlines()
    fmt, elements = "", []  # (name, count, row bytes or None if it has list properties)
    for line in lines:
        w = line.split()
        if not w:
            continue
        if w[0] == "format" and len(w) > 1:
            fmt = w[1]
        elif w[0] == "element" and len(w) == 3:
            try:
                elements.append([w[1], int(w[2]), 0])
            except ValueError:
                raise InputFileError(f"{p}: bad PLY element line {line!r}") from None
        elif w[0] == "property" and elements and elements[-1][2] is not None:
            if len(w) > 1 and w[1] == "list":
                elements[-1][2] = None
            elif len(w) > 1 and w[1] in _PLY_SIZES:
                elements[-1][2] += _PLY_SIZES[w[1]]
    vertex = [e for e in elements if e[0] == "vertex"]
    if not vertex:
        raise InputFileError(f"{p}: PLY file has no vertex element")
    if vertex[0][1] == 0:
        raise InputFileError(f"{p}: PLY file has 0 vertices")
    body = len(data) - body_start
    if fmt.startswith("binary"):
        need = 0
        for name, count, row in elements:  # fixed-size elements up to (and including) the vertices
            if row is None:
                break
            need += count * row
            if name == "vertex":
                break
        if body < need:
            raise InputFileError(f"{p}: PLY file is truncated ({body} of at least {need} data bytes)")
    elif fmt == "ascii":
        rows = sum(1 for ln in data[body_start:].splitlines() if ln.strip())
        before = 0
        for name, count, _ in elements:
            before += count
            if name == "vertex":
                break
        if rows < before:
            raise InputFileError(f"{p}: PLY file is truncated ({rows} data lines, header announces {before})")


def _check_pcd(p: Path, data: bytes) -> None:
    pos = data.find(b"\nDATA ")
    if pos < 0:
        raise InputFileError(f"{p}: PCD header is incomplete or not a PCD file (no DATA line)")
    eol = data.find(b"\n", pos + 1)
    kind = data[pos + 6 : eol if eol >= 0 else len(data)].strip()
    n = None
    for line in data[:pos].decode("ascii", "replace").splitlines():
        w = line.split()
        if len(w) == 2 and w[0] == "POINTS":
            try:
                n = int(w[1])
            except ValueError:
                raise InputFileError(f"{p}: bad PCD POINTS line {line!r}") from None
    if n == 0:
        raise InputFileError(f"{p}: PCD file has 0 points")
    if kind == b"ascii" and n is not None and eol >= 0:
        rows = sum(1 for ln in data[eol + 1 :].splitlines() if ln.strip())
        if rows < n:
            raise InputFileError(f"{p}: PCD file is truncated ({rows} data lines, header announces {n})")


def _k_from_json(p: Path, obj) -> tuple[np.ndarray, tuple[int, int] | None]:
    if isinstance(obj, dict) and "intrinsic" in obj and isinstance(obj["intrinsic"], dict):
        obj = obj["intrinsic"]  # PinholeCameraParameters JSON
    if not isinstance(obj, dict) or "intrinsic_matrix" not in obj:
        raise InputFileError(
            f"{p}: JSON intrinsics need an 'intrinsic_matrix' (9 numbers, column-major, Open3D "
            "PinholeCameraIntrinsic) at the top level or under 'intrinsic'"
        )
    try:
        m = np.array(obj["intrinsic_matrix"], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputFileError(f"{p}: 'intrinsic_matrix' must be 9 numbers") from None
    if m.size != 9:
        raise InputFileError(f"{p}: 'intrinsic_matrix' must have 9 numbers, got {m.size}")
    K = m.reshape(3, 3).T  # Open3D stores column-major
    hw = None
    if "width" in obj and "height" in obj:
        try:
            hw = (int(obj["height"]), int(obj["width"]))
        except (TypeError, ValueError):
            raise InputFileError(f"{p}: 'width'/'height' must be integers") from None
    return K, hw


def read_camera(path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """Read intrinsics and, when the file has it (Open3D JSON), the image size.

    Returns:
        K (3, 3) float64 and (H, W) or None.
    """
    p = _check_file(path, INTRINSICS_EXTENSIONS)
    if p.suffix.lower() == ".json":
        try:
            obj = json.loads(_read_bytes(p).decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputFileError(f"{p}: not valid JSON ({exc})") from None
        K, hw = _k_from_json(p, obj)
    else:
        K = _load_text(p)
        if K.shape != (3, 3):
            raise InputFileError(f"{p}: expected a 3x3 matrix (3 rows of 3 numbers), got shape {K.shape}")
        hw = None
    if not np.isfinite(K).all():
        raise InputFileError(f"{p}: intrinsics contain NaN or Inf")
    return K, hw


def read_intrinsics(path) -> np.ndarray:
    """Read K (3, 3) float64: a 3x3 text matrix (7-Scenes camera-intrinsics.txt) or Open3D camera JSON."""
    return read_camera(path)[0]


def read_pose(path) -> np.ndarray:
    """Read a 4x4 rigid transform from text (e.g. 7-Scenes frame-XXXXXX.pose.txt)."""
    p = _check_file(path, POSE_EXTENSIONS)
    T = _load_text(p)
    if T.shape != (4, 4):
        raise InputFileError(f"{p}: expected a 4x4 matrix (4 rows of 4 numbers), got shape {T.shape}")
    if not np.isfinite(T).all():
        raise InputFileError(f"{p}: pose contains NaN or Inf")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise InputFileError(f"{p}: the last row of a pose must be 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise InputFileError(f"{p}: the upper-left 3x3 block is not a rotation matrix")
    return T


def write_cloud_ply(path, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Write (N, 3) points (m) and optional (N, 3) colours (uint8 or float in [0, 1]) as a binary PLY."""
    import open3d as o3d

    p = Path(path)
    if p.suffix.lower() != ".ply":
        raise InputFileError(f"{p}: write_cloud_ply writes .ply files only")
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputFileError(f"{p}: points must be (N, 3), got shape {pts.shape}")
    if not p.parent.is_dir():
        raise InputFileError(f"{p}: folder {p.parent} does not exist")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != pts.shape:
            raise InputFileError(f"{p}: colours must be (N, 3) like the points, got shape {c.shape}")
        c = c / 255.0 if np.issubdtype(c.dtype, np.integer) else c
        pc.colors = o3d.utility.Vector3dVector(np.clip(c.astype(np.float64), 0, 1))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        ok = o3d.io.write_point_cloud(str(p), pc, write_ascii=False)
    if not ok:
        raise InputFileError(f"{p}: could not be written (permission or disk space?)")
    return p
