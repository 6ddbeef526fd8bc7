"""Checks of user inputs (intrinsics, point clouds) with messages that say what to fix.

The tolerances below are input-checking policy, not model constants: they are
not stored with a model and every check takes them as keyword arguments.
"""

from __future__ import annotations

import warnings

import numpy as np

from m23d_infer.config import MatchingConfig
from m23d_infer.errors import InputShapeError, IntrinsicsError

__all__ = [
    "validate_intrinsics",
    "validate_cloud",
    "validate_colors",
    "validate_distortion",
    "check_cloud_extent",
    "check_point_spacing",
    "PRINCIPAL_POINT_MARGIN",
    "MAX_INVALID_POINT_FRACTION",
    "MAX_CLOUD_EXTENT",
    "MAX_COORDINATE",
    "DISTORTION_SIZES",
]

#: The principal point may lie at most this fraction of the image size outside the image.
PRINCIPAL_POINT_MARGIN = 0.25
#: Up to this fraction of non-finite cloud rows are dropped with a warning; more is refused.
MAX_INVALID_POINT_FRACTION = 0.10
#: Largest robust extent (m, 0.5th..99.5th percentile range along an axis) of a cloud. m23d models work on
#: indoor scenes in metres (2.5 cm voxels, <= 6 m depth); a cloud larger than this is almost always in
#: millimetres (or an uncropped large scan). After the max_points cap it would be too sparse to match anyway.
MAX_CLOUD_EXTENT = 100.0
#: Largest |coordinate| accepted (m): float64 still resolves 0.1 um there (geo-referenced clouds are fine,
#: the registrar re-centres them before the float32 network inputs).
MAX_COORDINATE = 1e9
#: Numbers of OpenCV distortion coefficients accepted.
DISTORTION_SIZES = (4, 5, 8, 12, 14)
#: Rows used to estimate a cloud's extent (percentiles on a strided subsample: O(1) memory in N).
_EXTENT_SAMPLE = 200_000
#: Points whose nearest-neighbour distance estimates the spacing of a cloud.
_SPACING_SAMPLE = 2000
#: Tolerance on the zero entries and the last row of K.
_K_TOL = 1e-6


def validate_intrinsics(K, image_hw: tuple[int, int], margin: float = PRINCIPAL_POINT_MARGIN) -> np.ndarray:
    """Check a pinhole matrix for an image of ``image_hw`` = (H, W) pixels.

    Accepted: ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` with fx, fy >= 1 px and
    the principal point within ``margin`` x the image size of the image.

    Returns:
        K as a (3, 3) float64 array.

    Raises:
        IntrinsicsError: with what is wrong and how to fix it.
    """
    try:
        k = np.array(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise IntrinsicsError(f"K must be a 3x3 numeric matrix: {exc}") from None
    if k.shape != (3, 3):
        raise IntrinsicsError(f"K must be a 3x3 matrix, got shape {k.shape}")
    if not np.isfinite(k).all():
        raise IntrinsicsError("K contains NaN or Inf")
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    if fx <= 0 or fy <= 0:
        raise IntrinsicsError(f"focal lengths must be positive, got fx={fx:g}, fy={fy:g}")
    if not np.allclose(k[2], [0, 0, 1], rtol=0, atol=_K_TOL):
        hint = " (divide K by K[2,2])" if np.allclose(k[2, :2], 0) and k[2, 2] != 0 else ""
        raise IntrinsicsError(f"the last row of K must be [0, 0, 1], got {k[2].tolist()}{hint}")
    if abs(k[0, 1]) > _K_TOL * fx:
        raise IntrinsicsError(f"K has skew K[0,1]={k[0, 1]:g}; m23d supports zero-skew pinhole cameras only")
    if abs(k[1, 0]) > _K_TOL * fy:
        raise IntrinsicsError(f"K[1,0] must be 0, got {k[1, 0]:g} (is K transposed?)")
    h, w = int(image_hw[0]), int(image_hw[1])
    if fx < 1 or fy < 1:
        raise IntrinsicsError(
            f"fx={fx:g}, fy={fy:g} px look like normalised intrinsics; multiply row 0 by the width and row 1 by "
            "the height in pixels"
        )
    if not (-margin * w <= cx <= (1 + margin) * w and -margin * h <= cy <= (1 + margin) * h):
        raise IntrinsicsError(
            f"principal point ({cx:g}, {cy:g}) is far outside the {w}x{h} image; are the intrinsics for "
            "another resolution? Scale K to this image"
        )
    return k


def input_array(value, if_none: str, subject: str) -> np.ndarray:
    """``np.asarray(value)`` of a user's input; InputShapeError with ``if_none`` for None, and "``subject`` not an
    array: ..." for what numpy cannot make an array of (e.g. a ragged nested list)."""
    if value is None:
        raise InputShapeError(if_none)
    try:
        return np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise InputShapeError(f"{subject} not an array: {exc}") from None


def validate_colors(colors, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Check per-point colours -> ((N, 3) uint8 RGB, (N,) bool: the point has a colour).

    ``colors``: (N, 3) RGB or (N, 4) RGBA, uint8 0-255 or floats in [0, 1] (as Open3D stores them); alpha 0 marks
    a point without a colour (e.g. one no camera saw). ``num_points``: the cloud's row count N (-1: not known).

    Raises:
        InputShapeError: None, not (N, 3|4), a row count other than the cloud's, non-finite, or out of range.
    """
    c = input_array(
        colors, "the cloud's colours are None; pass (N, 3) uint8 RGB, one row per point", "the cloud's colours are"
    )
    if c.ndim != 2 or c.shape[1] not in (3, 4):
        raise InputShapeError(f"the cloud's colours must be (N, 3) RGB or (N, 4) RGBA, got shape {c.shape}")
    if num_points >= 0 and len(c) != num_points:
        raise InputShapeError(f"{len(c)} colours for {num_points} points: pass one colour per point, in the same order")
    if c.dtype != np.uint8:
        if not np.issubdtype(c.dtype, np.number) or np.issubdtype(c.dtype, np.complexfloating):
            raise InputShapeError(f"the cloud's colours must be numbers, got dtype {c.dtype}")
        f = c.astype(np.float64)
        if not np.isfinite(f).all():
            raise InputShapeError("the cloud's colours contain NaN or Inf")
        if np.issubdtype(c.dtype, np.floating):
            if f.min() < 0 or f.max() > 1:
                raise InputShapeError(
                    f"float colours must be in [0, 1], got [{f.min():g}, {f.max():g}]"
                    + ("; divide by 255 or pass uint8" if f.max() <= 255 else "")
                )
            f = f * 255.0
        elif f.min() < 0 or f.max() > 255:
            raise InputShapeError(f"integer colours must be in 0-255, got [{f.min():g}, {f.max():g}]")
        c = np.clip(np.rint(f), 0, 255).astype(np.uint8)
    known = c[:, 3] > 0 if c.shape[1] == 4 else np.ones(len(c), bool)
    return np.ascontiguousarray(c[:, :3]), known


def validate_cloud(
    points,
    min_points: int = MatchingConfig.min_correspondences,
    max_invalid_fraction: float = MAX_INVALID_POINT_FRACTION,
    dtype=np.float32,
) -> np.ndarray:
    """Check a point cloud and return its coordinates as (N, 3) ``dtype`` (float32 by default; m).

    Columns beyond the first three (colours, normals) are ignored. Rows with
    NaN/Inf are dropped with a ``UserWarning`` when they are at most
    ``max_invalid_fraction`` of the cloud, refused otherwise.

    Raises:
        InputShapeError: None, not 2-D, fewer than 3 columns, non-numeric, empty,
            fewer than ``min_points`` finite points, all points identical, or
            coordinates beyond ``MAX_COORDINATE``.
    """
    p = input_array(points, "the point cloud is None; pass an (N, 3) array of x, y, z in metres", "the point cloud is")
    if not np.issubdtype(p.dtype, np.number) or np.issubdtype(p.dtype, np.complexfloating):
        raise InputShapeError(f"the point cloud must be numeric, got dtype {p.dtype}")
    if p.ndim != 2:
        raise InputShapeError(f"the point cloud must be a 2-D (N, 3) array, got shape {p.shape}")
    if p.shape[1] < 3:
        raise InputShapeError(
            f"the point cloud needs 3 columns (x, y, z), got shape {p.shape}"
            + ("; for a (3, N) array transpose it to (N, 3)" if p.shape[0] in (3, 4) else "")
        )
    if p.shape[0] in (3, 4) and p.shape[1] >= 10:  # x y z + normals + colours is 9 columns
        raise InputShapeError(
            f"the point cloud has shape {p.shape}: {p.shape[0]} points of {p.shape[1]} columns; "
            "pass (N, 3) rows of x, y, z (transpose a (3, N) or (4, N) array)"
        )
    if p.shape[0] == 0:
        raise InputShapeError("the point cloud is empty")
    xyz = p[:, :3].astype(np.float64, copy=False)
    finite = np.isfinite(xyz).all(axis=1)
    n_bad = int((~finite).sum())
    if n_bad:
        frac = n_bad / len(xyz)
        if frac > max_invalid_fraction:
            raise InputShapeError(
                f"{n_bad} of {len(xyz)} points ({100 * frac:.0f} %) contain NaN/Inf (more than "
                f"{100 * max_invalid_fraction:.0f} %); clean the cloud first"
            )
        warnings.warn(f"dropped {n_bad} of {len(xyz)} points with NaN/Inf coordinates", UserWarning, stacklevel=2)
        xyz = xyz[finite]
    if len(xyz) and not (np.abs(xyz) <= MAX_COORDINATE).all():
        raise InputShapeError(
            f"the point cloud has coordinates up to {np.abs(xyz).max():.3g}, farther than {MAX_COORDINATE:g} m "
            "from the origin; expected metres (subtract a local origin first)"
        )
    if len(xyz) < min_points:
        raise InputShapeError(f"the point cloud has {len(xyz)} valid points; at least {min_points} are needed")
    if np.all(xyz.max(axis=0) - xyz.min(axis=0) == 0):
        raise InputShapeError(f"all {len(xyz)} points are identical ({xyz[0].tolist()}); the cloud has no extent")
    return np.ascontiguousarray(xyz, dtype=dtype)


def _robust_ranges(points: np.ndarray) -> np.ndarray:
    step = max(1, len(points) // _EXTENT_SAMPLE)
    sample = np.asarray(points[::step], np.float64)
    lo, hi = np.percentile(sample, [0.5, 99.5], axis=0)
    return hi - lo


def check_cloud_extent(points: np.ndarray, max_extent: float = MAX_CLOUD_EXTENT) -> None:
    """Refuse a cloud whose robust extent exceeds ``max_extent`` metres (millimetres or an uncropped scan).

    The extent is the 0.5th..99.5th percentile range per axis, so a few stray far points do not count.

    Raises:
        InputShapeError: saying the extent and suggesting to divide by 1000 or to crop.
    """
    ranges = _robust_ranges(points)
    big = float(ranges.max())
    if big > max_extent:
        dims = " x ".join(f"{r:.4g}" for r in ranges)
        raise InputShapeError(
            f"the point cloud spans {dims} (units as given), more than {max_extent:g} m: m23d expects metres "
            f"(indoor scenes). If the cloud is in millimetres, divide it by 1000; if it is a large scan, crop it "
            "to the part the camera sees"
        )


def check_point_spacing(points0: np.ndarray, voxel_size: float, max_spacing: float) -> None:
    """Refuse a voxelised cloud whose median nearest-neighbour spacing exceeds ``max_spacing`` (m).

    Args:
        points0: (N, 3) the cloud after voxelisation at ``voxel_size`` (m).
        voxel_size: the model's stage-0 voxel (m), for the message.
        max_spacing: largest accepted median spacing; the registrar uses the model's largest
            neighbour-search radius (beyond it no point has a neighbour at any stage).

    Raises:
        InputShapeError: the cloud is far sparser than the model's voxel size (wrong units?).
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points0, np.float64)
    if len(pts) < 2:
        return
    step = max(1, len(pts) // _SPACING_SAMPLE)
    d, _ = cKDTree(pts).query(pts[::step], k=2)
    spacing = float(np.median(d[:, 1]))
    if spacing > max_spacing:
        raise InputShapeError(
            f"the point cloud's median point spacing is {spacing:.4g} (units as given), "
            f"{spacing / voxel_size:.0f}x the model's {voxel_size:g} m voxel size: the points are too far apart "
            "to match. m23d expects metres: if the cloud is in millimetres divide it by 1000 (centimetres: by 100); "
            "otherwise pass a denser cloud"
        )


def validate_distortion(dist) -> np.ndarray | None:
    """Check OpenCV distortion coefficients: None, or 4, 5, 8, 12 or 14 finite numbers -> (n,) float64.

    Raises:
        InputShapeError: wrong count, non-numeric or NaN/Inf.
    """
    if dist is None:
        return None
    try:
        d = np.array(dist, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InputShapeError(f"distortion coefficients must be numbers: {exc}") from None
    if d.size not in DISTORTION_SIZES:
        raise InputShapeError(
            f"distortion takes {', '.join(map(str, DISTORTION_SIZES))} OpenCV coefficients "
            f"(k1, k2, p1, p2[, k3, ...]), got {d.size}"
        )
    if not np.isfinite(d).all():
        raise InputShapeError("distortion coefficients contain NaN or Inf")
    return d
