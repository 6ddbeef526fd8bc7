"""Kinect-like depth and colour sensor models.

Depth (after Nguyen et al., 3DIMPVT 2012, and Kinect v1 disparity quantisation):
  * axial noise ``sigma(z) = a + b * (z - z0)^2`` (m), i.e. growing with depth squared;
  * disparity quantisation: depth steps of ``z^2 / (disparity_constant * subpixel)``;
  * holes: beyond ``max_range`` / under ``min_range``, at grazing incidence (the
    probability of a hole ramps from 0 at ``grazing_start_deg`` to 1 at ``grazing_full_deg``),
    at depth discontinuities (object edges: both sides of a jump, partly), and sparse speckle;
  * stored in millimetres (uint16), 0 = no depth.
Colour: Gaussian read noise, optional small Gaussian blur (hand shake / focus),
per-frame auto-exposure jitter.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class DepthSensorConfig:
    noise: bool = True  # axial noise + disparity quantisation (False: exact depth, rounded to mm)
    holes: bool = True  # grazing-angle, edge and speckle holes
    min_range: float = 0.4  # m; closer -> no depth
    max_range: float = 6.0  # m; farther -> no depth (Kinect-like ~6 m)
    sigma_a: float = 0.0012  # m, axial noise at z0
    sigma_b: float = 0.0019  # m / m^2
    sigma_z0: float = 0.4  # m
    disparity_constant: float = 580.0 * 0.075  # focal (px) * baseline (m) of a Kinect v1
    disparity_subpixel: float = 8.0  # disparity is measured in 1/8 px
    grazing_start_deg: float = 72.0  # incidence angle where holes start ...
    grazing_full_deg: float = 84.0  # ... and where every pixel is a hole
    edge_jump: float = 0.04  # m (+ edge_jump_rel * z): a depth jump this large is an edge
    edge_jump_rel: float = 0.03
    edge_drop: float = 0.6  # probability that an edge pixel is a hole
    speckle: float = 0.002  # probability of an isolated hole

    @classmethod
    def ideal(cls) -> "DepthSensorConfig":
        """Noise-free depth (only the mm rounding and the range limits remain)."""
        return cls(noise=False, holes=False)


@dataclass(frozen=True)
class ColourSensorConfig:
    noise_sigma: float = 2.0  # read noise, std in 8-bit units
    blur_probability: float = 0.3  # a frame is blurred with this probability ...
    blur_sigma: tuple[float, float] = (0.4, 1.1)  # ... with a Gaussian sigma (px) drawn from this range
    exposure_jitter: float = 0.06  # per-frame relative auto-exposure change (std)

    @classmethod
    def ideal(cls) -> "ColourSensorConfig":
        return cls(noise_sigma=0.0, blur_probability=0.0, exposure_jitter=0.0)


def simulate_depth(
    z: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator, cfg: DepthSensorConfig
) -> np.ndarray:
    """Sensor depth from the exact z-depth.

    Args:
        z: (H, W) float exact z-depth (m); inf or <= 0 where the ray hit nothing.
        cos_incidence: (H, W) |cos| of the angle between the ray and the surface normal.
        rng: the frame's random generator.
        cfg: sensor settings.

    Returns:
        (H, W) uint16 depth in millimetres, 0 = no depth.
    """
    z = np.where(np.isfinite(z), z, 0.0).astype(np.float64)
    valid = (z >= cfg.min_range) & (z <= cfg.max_range)
    out = z.copy()
    if cfg.noise:
        sigma = cfg.sigma_a + cfg.sigma_b * (z - cfg.sigma_z0) ** 2
        out = z + rng.standard_normal(z.shape) * sigma
        c = cfg.disparity_constant * cfg.disparity_subpixel
        disp = np.round(c / np.maximum(out, 1e-3))
        out = c / np.maximum(disp, 1.0)
    if cfg.holes:
        # one uniform draw per pixel: a hole where it falls below the largest hole probability
        cos_start, cos_full = np.cos(np.radians(cfg.grazing_start_deg)), np.cos(np.radians(cfg.grazing_full_deg))
        p = np.full(z.shape, cfg.speckle)
        graze = cos_incidence < cos_start
        if graze.any():
            ang = np.degrees(np.arccos(np.clip(cos_incidence[graze], 0.0, 1.0)))
            pg = np.clip((ang - cfg.grazing_start_deg) / (cfg.grazing_full_deg - cfg.grazing_start_deg), 0.0, 1.0)
            p[graze] = np.maximum(p[graze], pg)
        p[cos_incidence <= cos_full] = 1.0
        edge = _depth_edges(np.where(valid, z, 0.0), cfg)
        p[edge] = np.maximum(p[edge], cfg.edge_drop)
        valid &= ~(rng.random(z.shape) < p)
    mm = np.where(valid, np.round(out * 1000.0), 0.0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


def _depth_edges(z: np.ndarray, cfg: DepthSensorConfig) -> np.ndarray:
    """Pixels next to a depth jump (either side), including jumps to 'no depth'."""
    edge = np.zeros(z.shape, bool)
    for axis in (0, 1):
        a = np.diff(z, axis=axis)
        zz = np.maximum(np.take(z, range(1, z.shape[axis]), axis=axis), np.take(z, range(z.shape[axis] - 1), axis=axis))
        jump = np.abs(a) > cfg.edge_jump + cfg.edge_jump_rel * zz
        if axis == 0:
            edge[1:] |= jump
            edge[:-1] |= jump
        else:
            edge[:, 1:] |= jump
            edge[:, :-1] |= jump
    return edge


def simulate_colour(rgb: np.ndarray, rng: np.random.Generator, cfg: ColourSensorConfig) -> np.ndarray:
    """(H, W, 3) float sRGB in [0, 1] -> uint8 with read noise and optional blur."""
    img = rgb.astype(np.float32) * 255.0
    if cfg.blur_probability > 0 and rng.random() < cfg.blur_probability:
        s = float(rng.uniform(*cfg.blur_sigma))
        img = cv2.GaussianBlur(img, (0, 0), s)
    if cfg.noise_sigma > 0:
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(cfg.noise_sigma)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
