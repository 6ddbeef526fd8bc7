"""Photometric augmentation of a training image: what a real camera does to a picture.

Applied to the colour image (H, W, 3) uint8 before it is turned into the network's grey input, so the
pose and the geometry are untouched. Each effect is drawn independently with its probability from
:class:`PhotometricConfig`; the randomness comes from the caller's generator (the dataset seeds it per
epoch and pair, so a run is reproducible).

Effects, in camera order: vignetting (lens), exposure/gain and per-channel white balance, gamma,
contrast, motion or defocus blur, sensor noise (shot + read), JPEG compression.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class PhotometricConfig:
    """Probabilities and strengths of each effect (a probability of 0 turns it off)."""

    p_vignette: float = 0.3
    vignette_strength: float = 0.5  # max darkening at the corners (fraction)
    p_colour: float = 0.8
    exposure_range: tuple[float, float] = (0.5, 1.6)  # multiplicative gain
    white_balance: float = 0.15  # per-channel gain in [1 - wb, 1 + wb]
    gamma_range: tuple[float, float] = (0.7, 1.4)
    contrast_range: tuple[float, float] = (0.7, 1.3)
    p_blur: float = 0.3
    max_blur_px: int = 3  # largest kernel (px at the model input size)
    p_noise: float = 0.5
    max_noise_std: float = 0.03  # std of the read noise, fraction of full scale
    p_jpeg: float = 0.4
    jpeg_quality: tuple[int, int] = (30, 95)


def augment_photometric(image: np.ndarray, cfg: PhotometricConfig, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) or (H, W) uint8 -> the same shape and dtype, with random camera effects applied."""
    grey = image.ndim == 2
    x = image.astype(np.float32) / 255.0
    if grey:
        x = x[..., None]
    h, w = x.shape[:2]
    if rng.random() < cfg.p_vignette:
        cx, cy = w * rng.uniform(0.4, 0.6), h * rng.uniform(0.4, 0.6)
        xx = ((np.arange(w, dtype=np.float32) - cx) / (0.5 * w)) ** 2
        yy = ((np.arange(h, dtype=np.float32) - cy) / (0.5 * h)) ** 2
        r2 = yy[:, None] + xx[None, :]
        x = x * (1.0 - rng.uniform(0, cfg.vignette_strength) * np.clip(r2 / 2.0, 0, 1))[..., None]
    if rng.random() < cfg.p_colour:
        gain = rng.uniform(*cfg.exposure_range)
        balance = rng.uniform(1 - cfg.white_balance, 1 + cfg.white_balance, x.shape[2]).astype(np.float32)
        x = np.clip(x * gain * balance, 0, 1) ** rng.uniform(*cfg.gamma_range)
        mean = x.mean()
        x = (x - mean) * rng.uniform(*cfg.contrast_range) + mean
    x = np.clip(x, 0, 1)
    if rng.random() < cfg.p_blur and cfg.max_blur_px >= 2:
        k = int(rng.integers(2, cfg.max_blur_px + 1))
        if rng.random() < 0.5:  # motion blur along a random direction
            kernel = np.zeros((k, k), np.float32)
            angle = rng.uniform(0, np.pi)
            c = (k - 1) / 2
            for t in np.linspace(-c, c, 2 * k):
                kernel[int(round(c + t * np.sin(angle))), int(round(c + t * np.cos(angle)))] = 1
            kernel /= kernel.sum()
        else:  # defocus: a box
            kernel = np.full((k, k), 1.0 / (k * k), np.float32)
        x = cv2.filter2D(x, -1, kernel, borderType=cv2.BORDER_REFLECT)
        if x.ndim == 2:
            x = x[..., None]
    if rng.random() < cfg.p_noise:
        read = rng.uniform(0, cfg.max_noise_std)
        shot = np.sqrt(np.clip(x, 0, 1) * rng.uniform(0, 0.01))
        x = x + rng.standard_normal(x.shape).astype(np.float32) * (read + shot)
    out = (np.clip(x, 0, 1) * 255.0 + 0.5).astype(np.uint8)
    if rng.random() < cfg.p_jpeg:
        quality = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).reshape(out.shape)
    return out[..., 0] if grey else out
