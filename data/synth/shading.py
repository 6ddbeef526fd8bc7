"""Lambertian shading from one or two point lights plus an ambient term, and exposure.

Radiance of a surface point with linear albedo ``a`` and unit normal ``n``
(turned to face the camera, surfaces are two-sided)::

    L = a * (ambient + sum_l visible_l * colour_l * intensity_l * max(0, n . l_hat) / (1 + d_l^2))

then ``exposure`` scales it and a gamma-2.2 tone curve with clipping maps it to sRGB.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PointLight:
    position: np.ndarray  # (3,) world (m)
    colour: np.ndarray  # (3,) relative RGB
    intensity: float  # irradiance at 1 m on a facing surface (before the 1/(1+d^2) falloff)


@dataclass(frozen=True)
class Lighting:
    lights: tuple[PointLight, ...]
    ambient: np.ndarray  # (3,) ambient irradiance
    exposure: float  # per-scene exposure gain (per-frame auto-exposure jitters around it)


def shade(
    albedo: np.ndarray, points: np.ndarray, normals: np.ndarray, lighting: Lighting, visible: np.ndarray | None = None
) -> np.ndarray:
    """Irradiance-weighted albedo (linear).

    Args:
        albedo: (N, 3) linear albedo.
        points: (N, 3) surface points, world (m).
        normals: (N, 3) unit normals facing the camera.
        lighting: the scene's lights.
        visible: (L, N) bool, False where light l is occluded (shadow); None = no shadows.

    Returns:
        (N, 3) float32 linear radiance (before exposure).
    """
    irr = np.empty(albedo.shape, np.float32)
    irr[:] = lighting.ambient.astype(np.float32)
    for i, light in enumerate(lighting.lights):
        d = light.position.astype(np.float32) - points
        dist2 = np.einsum("ij,ij->i", d, d)
        w = np.einsum("ij,ij->i", d, normals)
        np.maximum(w, 0.0, out=w)
        w *= np.float32(light.intensity) / (np.sqrt(np.maximum(dist2, 1e-12)) * (1.0 + dist2))
        if visible is not None:
            w *= visible[i]
        irr += w[:, None] * light.colour.astype(np.float32)[None, :]
    irr *= albedo
    return irr


def tone_map(radiance: np.ndarray, exposure: float) -> np.ndarray:
    """Linear radiance -> sRGB-ish [0, 1] with exposure and gamma 2.2 (clipped)."""
    x = np.clip(radiance * np.float32(exposure), 0.0, 1.0)
    return np.power(x, np.float32(1.0 / 2.2), out=x)
