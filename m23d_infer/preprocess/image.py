"""Image preparation: any grey/RGB/RGBA image -> the matcher's (1, 1, H, W) input, with K scaled to match.

The model input is grey in [0, 1] minus the image's own mean (docs/DESIGN.md §2, "Preprocess").
Resizing maps pixel centres the way ``cv2.resize`` does: with sx = W'/W,
sy = H'/H, source pixel u maps to (u + 0.5) * sx - 0.5, so

    fx' = fx * sx,  cx' = (cx + 0.5) * sx - 0.5,   fy' = fy * sy,  cy' = (cy + 0.5) * sy - 0.5

and a 3-D point projects to the same place in the image content before and
after resizing.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from m23d_infer.errors import ImageAspectError, InputShapeError
from m23d_infer.preprocess.validate import input_array, validate_intrinsics

__all__ = [
    "PreparedImage",
    "prepare_image",
    "to_float_image",
    "rgb_image",
    "scale_intrinsics",
    "resize_depth",
    "validate_intrinsics",
    "ASPECT_TOLERANCE",
    "MAX_UPSCALE",
]

#: Largest relative difference between the image's and the model's aspect ratio (W/H).
ASPECT_TOLERANCE = 0.01
#: Largest upscaling factor (per axis) from the input image to the model's input. A smaller image
#: (e.g. 10x10 px for a 160x160 model) holds too little detail to match and is refused, not blown up.
MAX_UPSCALE = 4.0
#: Integer images whose float copy would exceed this many bytes are first shrunk in their own dtype
#: (INTER_AREA, ~1/255 quantisation) so that a 12-megapixel photo never costs a 150 MB float copy.
_NATIVE_RESIZE_BYTES = 64 * 2**20
#: Tolerance for float images slightly outside [0, 1] (clipped); further out is refused.
_FLOAT_RANGE_TOL = 1e-3


@dataclass
class PreparedImage:
    """The matcher's image input and what goes with it.

    Attributes:
        tensor: (1, 1, H', W') float32 grey in [0, 1] minus its own mean.
        K: (3, 3) float64 intrinsics of the resized image (model pixels).
        rgb: (H', W', 3) uint8 resized colour image (for display).
        scale: (sx, sy) = (W'/W, H'/H).
        original_hw: (H, W) of the input image.
    """

    tensor: np.ndarray
    K: np.ndarray
    rgb: np.ndarray
    scale: tuple[float, float]
    original_hw: tuple[int, int] = (0, 0)


def _image_array(image) -> np.ndarray:
    """``np.asarray(image)``; InputShapeError for None or what is no array (e.g. a ragged nested list)."""
    return input_array(image, "the image is None (was the file read?)", "the image is")


def to_float_image(image) -> np.ndarray:
    """HxW, HxWx1, HxWx3 (RGB) or HxWx4 (RGBA) uint8/uint16/float -> (H, W, C) float32 in [0, 1], C in {1, 3}.

    Floats must already be in [0, 1]. Alpha is dropped.
    """
    img = _image_array(image)
    if img.ndim not in (2, 3):
        raise InputShapeError(
            f"the image must be HxW (grey), HxWx3 (RGB) or HxWx4 (RGBA); got {img.ndim}-D shape {img.shape}"
        )
    if img.ndim == 2:
        img = img[:, :, None]
    if img.shape[2] not in (1, 3, 4):
        raise InputShapeError(
            f"the image has {img.shape[2]} channels (shape {img.shape}); use 1 (grey), 3 (RGB) or 4 (RGBA)"
            + ("; for a CHW array transpose it to HWC" if img.shape[0] in (1, 3, 4) else "")
        )
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise InputShapeError(f"the image is empty (shape {img.shape})")
    img = img[:, :, :3]
    if img.dtype == np.uint8:
        out = img.astype(np.float32) / 255.0
    elif img.dtype == np.uint16:
        out = img.astype(np.float32) / 65535.0
    elif np.issubdtype(img.dtype, np.floating):
        out = img.astype(np.float32)
        if not np.isfinite(out).all():
            raise InputShapeError("the image contains NaN or Inf values")
        lo, hi = float(out.min()), float(out.max())
        if lo < -_FLOAT_RANGE_TOL or hi > 1 + _FLOAT_RANGE_TOL:
            raise InputShapeError(
                f"a float image must be in [0, 1], got values in [{lo:g}, {hi:g}]"
                + ("; divide by 255" if hi <= 255 else "")
            )
        out = np.clip(out, 0.0, 1.0)
    else:
        raise InputShapeError(f"unsupported image dtype {img.dtype}; use uint8, uint16 or float in [0, 1]")
    return np.ascontiguousarray(out)


def rgb_image(image) -> np.ndarray:
    """Any image :func:`to_float_image` accepts -> (H, W, 3) uint8 RGB at its own size (grey repeated)."""
    img = to_float_image(image)
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    return _to_uint8(img)


def _to_uint8(img: np.ndarray) -> np.ndarray:
    """A float image in [0, 1] -> uint8, rounded."""
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by (sx, sy) with cv2.resize's pixel-centre mapping (see the module docstring)."""
    k = np.array(K, dtype=np.float64)
    out = k.copy()
    out[0, 0] = k[0, 0] * sx
    out[0, 1] = k[0, 1] * sx
    out[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
    out[1, 1] = k[1, 1] * sy
    out[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
    return out


def _interpolation(sx: float, sy: float) -> int:
    return cv2.INTER_AREA if sx <= 1 and sy <= 1 else cv2.INTER_LINEAR


def _check_aspect(h: int, w: int, th: int, tw: int, tol: float) -> None:
    rel = (w / h) / (tw / th) - 1.0
    if abs(rel) > tol:
        raise ImageAspectError(
            f"the image is {w}x{h} (aspect {w / h:.4f}) but the model takes {tw}x{th} (aspect {tw / th:.4f}); "
            f"crop or pad the image to a {tw}:{th} aspect ratio (and adjust cx, cy) before registering"
        )


def _shrink_large_integer_image(image, th: int, tw: int):
    """A large uint8/uint16 HxWxC image shrunk to (th, tw) in its own dtype, else ``image`` itself.

    Only when the float copy would exceed ``_NATIVE_RESIZE_BYTES``, the image is larger than the target
    on both axes and its aspect matches (otherwise the normal checks report the problem).
    """
    img = _image_array(image)
    if img.dtype not in (np.uint8, np.uint16) or img.ndim not in (2, 3):
        return image
    if img.ndim == 3 and img.shape[2] not in (1, 3, 4):
        return image
    h, w = img.shape[:2]
    c = img.shape[2] if img.ndim == 3 else 1
    if h * w * min(c, 3) * 4 <= _NATIVE_RESIZE_BYTES or h <= th or w <= tw:
        return image
    if abs((w / h) / (tw / th) - 1.0) > ASPECT_TOLERANCE:
        return image
    small = cv2.resize(np.ascontiguousarray(img[:, :, :3] if c == 4 else img), (tw, th), interpolation=cv2.INTER_AREA)
    return small


def _check_size(h: int, w: int, th: int, tw: int, max_upscale: float) -> None:
    min_h, min_w = int(np.ceil(th / max_upscale)), int(np.ceil(tw / max_upscale))
    if h < min_h or w < min_w:
        raise InputShapeError(
            f"the image is {w}x{h} px, too small for the model's {tw}x{th} input (at most {max_upscale:g}x "
            f"upscaling: at least {min_w}x{min_h} px); pass the camera's full-resolution image"
        )


def prepare_image(
    image, K, target_hw: tuple[int, int], aspect_tolerance: float = ASPECT_TOLERANCE, max_upscale: float = MAX_UPSCALE
) -> PreparedImage:
    """Convert, resize and normalise an image for the matcher.

    Any size from ``target / max_upscale`` up is accepted (larger images are
    downsampled with INTER_AREA, K scaled to match).

    Args:
        image: HxW grey, HxWx3 RGB or HxWx4 RGBA; uint8, uint16 or float in [0, 1].
        K: (3, 3) intrinsics of ``image`` (pixels, OpenCV convention).
        target_hw: (H', W') model input size.
        aspect_tolerance: largest relative aspect-ratio difference accepted.
        max_upscale: largest upscaling factor per axis (smaller images are refused).

    Returns:
        PreparedImage (tensor (1,1,H',W') f32, K scaled, rgb (H',W',3) uint8, scale (sx, sy)).

    Raises:
        InputShapeError, ImageAspectError, IntrinsicsError.
    """
    th, tw = int(target_hw[0]), int(target_hw[1])
    if th <= 0 or tw <= 0:
        raise InputShapeError(f"target size must be positive, got {target_hw}")
    raw = _shrink_large_integer_image(image, th, tw)
    img = to_float_image(raw)
    h, w = img.shape[:2] if raw is image else np.asarray(image).shape[:2]
    _check_size(h, w, th, tw, max_upscale)
    k = validate_intrinsics(K, (h, w))
    _check_aspect(h, w, th, tw, aspect_tolerance)
    sx, sy = tw / w, th / h
    if img.shape[:2] != (th, tw):
        img = cv2.resize(img, (tw, th), interpolation=_interpolation(sx, sy))
        if img.ndim == 2:
            img = img[:, :, None]
    if img.shape[2] == 3:
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        rgb = img
    else:
        grey = img[:, :, 0]
        rgb = np.repeat(img, 3, axis=2)
    grey = grey.astype(np.float32)
    tensor = (grey - grey.mean(dtype=np.float64)).astype(np.float32)[None, None]
    rgb8 = _to_uint8(rgb)
    return PreparedImage(
        tensor=np.ascontiguousarray(tensor),
        K=scale_intrinsics(k, sx, sy),
        rgb=rgb8,
        scale=(sx, sy),
        original_hw=(h, w),
    )


def resize_depth(depth: np.ndarray, target_hw: tuple[int, int]) -> np.ndarray:
    """Resize an (H, W) depth map (m) to target_hw with nearest-neighbour sampling (no mixed depths)."""
    d = np.asarray(depth, np.float32)
    if d.ndim != 2 or d.size == 0:
        raise InputShapeError(f"depth must be a non-empty HxW array, got shape {d.shape}")
    th, tw = int(target_hw[0]), int(target_hw[1])
    if d.shape == (th, tw):
        return d
    return cv2.resize(d, (tw, th), interpolation=cv2.INTER_NEAREST)
