"""Checks of user inputs (intrinsics, point clouds) with messages that say what to fix.

The tolerances below are input-checking policy, not model constants: they are
not stored with a model and every check takes them as keyword arguments.
"""
from __future__ import annotations

import warnings

import numpy as np

from m23d_infer.config import MatchingConfig
from m23d_infer.errors import InputShapeError, IntrinsicsError

__all__ = ["validate_intrinsics", "validate_cloud", "PRINCIPAL_POINT_MARGIN", "MAX_INVALID_POINT_FRACTION"]

#: The principal point may lie at most this fraction of the image size outside the image.
PRINCIPAL_POINT_MARGIN = 0.25
#: Up to this fraction of non-finite cloud rows are dropped with a warning; more is refused.
MAX_INVALID_POINT_FRACTION = 0.10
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


def validate_cloud(
    points,
    min_points: int = MatchingConfig.min_correspondences,
    max_invalid_fraction: float = MAX_INVALID_POINT_FRACTION,
) -> np.ndarray:
    """Check a point cloud and return its coordinates as (N, 3) float32 (m).

    Columns beyond the first three (colours, normals) are ignored. Rows with
    NaN/Inf are dropped with a ``UserWarning`` when they are at most
    ``max_invalid_fraction`` of the cloud, refused otherwise.

    Raises:
        InputShapeError: not 2-D, fewer than 3 columns, non-numeric, empty,
            fewer than ``min_points`` finite points, or all points identical.
    """
    try:
        p = np.asarray(points)
    except (TypeError, ValueError) as exc:
        raise InputShapeError(f"the point cloud is not an array: {exc}") from None
    if not np.issubdtype(p.dtype, np.number) or np.issubdtype(p.dtype, np.complexfloating):
        raise InputShapeError(f"the point cloud must be numeric, got dtype {p.dtype}")
    if p.ndim != 2:
        raise InputShapeError(f"the point cloud must be a 2-D (N, 3) array, got shape {p.shape}")
    if p.shape[1] < 3:
        raise InputShapeError(f"the point cloud needs 3 columns (x, y, z), got shape {p.shape}")
    if p.shape[0] == 0:
        raise InputShapeError("the point cloud is empty")
    xyz = p[:, :3].astype(np.float64)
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
    if len(xyz) < min_points:
        raise InputShapeError(f"the point cloud has {len(xyz)} valid points; at least {min_points} are needed")
    if np.all(xyz.max(axis=0) - xyz.min(axis=0) == 0):
        raise InputShapeError(f"all {len(xyz)} points are identical ({xyz[0].tolist()}); the cloud has no extent")
    return np.ascontiguousarray(xyz, dtype=np.float32)
