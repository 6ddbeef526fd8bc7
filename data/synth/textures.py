"""Procedural textures, photo textures and the mip-mapped texture atlas.

Procedural textures are periodic (built from FFT noise and integer frequencies),
so they tile without seams: wood grain, tiles, fabric, stripes, checker, plain
paint with a gradient. Photo textures are the sample photos that scikit-image
ships with its wheel (no download); tiled ones are mirror-tiled to be seamless,
posters are mapped once.

All textures are stored as linear-light albedo in [0, 1], (S, S, 3) float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from m23d_infer.errors import DataError

#: Edge (texels) of every texture in the atlas (level 0 of the mip pyramid).
TEXTURE_SIZE = 256

#: scikit-image sample photos that ship with the wheel (no download). Colour ones
#: are used as posters/pictures; grey ones are tinted.
PHOTO_POSTERS = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "hubble_deep_field",
    "immunohistochemistry",
    "colorwheel",
    "camera",
    "moon",
    "coins",
    "clock",
    "page",
    "text",
)
PHOTO_TILES = ("brick", "grass", "gravel")


@dataclass(frozen=True)
class Material:
    """A texture and its physical scale.

    Attributes:
        texture: (S, S, 3) float32 linear albedo in [0, 1].
        tile: (tu, tv) metres covered by one repeat of the texture along u and v.
        name: a short description (for debugging and the scene's json).
    """

    texture: np.ndarray
    tile: tuple[float, float]
    name: str


# --------------------------------------------------------------------------- helpers
def _srgb_to_linear(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0.0, 1.0) ** 2.2).astype(np.float32)


def periodic_noise(
    rng: np.random.Generator,
    size: int = TEXTURE_SIZE,
    beta: float = 2.0,
    lowest: int = 1,
    highest: int | None = None,
    aspect: float = 1.0,
) -> np.ndarray:
    """Seamless (periodic) fractal noise, zero mean, unit std; (size, size) float32.

    ``beta`` is the spectral slope (2 = smooth, 1 = rough); frequencies below
    ``lowest`` and above ``highest`` cycles per texture are removed; ``aspect`` > 1
    stretches the noise along x (grain).
    """
    fy = np.fft.fftfreq(size) * size
    fx = np.fft.rfftfreq(size) * size
    FY, FX = np.meshgrid(fy, fx / aspect, indexing="ij")
    f = np.sqrt(FX**2 + FY**2)
    amp = np.where(f >= lowest, 1.0 / np.maximum(f, 1e-6) ** (beta / 2), 0.0)
    if highest is not None:
        amp = np.where(f <= highest, amp, 0.0)
    spec = amp * (rng.normal(size=amp.shape) + 1j * rng.normal(size=amp.shape))
    n = np.fft.irfft2(spec, s=(size, size))
    n = n - n.mean()
    return (n / (n.std() + 1e-12)).astype(np.float32)


def _palette(rng: np.random.Generator, kind: str) -> np.ndarray:
    """A random sRGB colour (3,) in [0, 1] from a family of plausible indoor colours."""
    if kind == "wood":
        base = np.array([0.55, 0.36, 0.2]) * rng.uniform(0.6, 1.3) + rng.normal(0, 0.04, 3)
    elif kind == "paint":
        hue = rng.uniform(0, 1)
        sat = rng.uniform(0.05, 0.45)
        val = rng.uniform(0.55, 0.95)
        base = (
            np.array(cv2.cvtColor(np.array([[[hue * 179, sat * 255, val * 255]]], np.uint8), cv2.COLOR_HSV2RGB)[0, 0])
            / 255.0
        )
    else:  # "any": saturated object colours
        hue = rng.uniform(0, 1)
        sat = rng.uniform(0.3, 0.95)
        val = rng.uniform(0.3, 0.95)
        base = (
            np.array(cv2.cvtColor(np.array([[[hue * 179, sat * 255, val * 255]]], np.uint8), cv2.COLOR_HSV2RGB)[0, 0])
            / 255.0
        )
    return np.clip(base, 0.02, 1.0)


def _grid(size: int = TEXTURE_SIZE) -> tuple[np.ndarray, np.ndarray]:
    t = (np.arange(size) + 0.5) / size
    return np.meshgrid(t, t, indexing="xy")  # X varies along columns, Y along rows, both in [0, 1)


def _mix(c0, c1, w):
    w = np.clip(w, 0, 1)[..., None]
    return np.asarray(c0) * (1 - w) + np.asarray(c1) * w


# --------------------------------------------------------------------------- procedural (sRGB in, linear out)
def wood(rng: np.random.Generator) -> np.ndarray:
    X, Y = _grid()
    distort = periodic_noise(rng, beta=3.0, lowest=1, highest=6)
    rings = int(rng.integers(6, 18))
    g = np.sin(2 * np.pi * (rings * Y + 0.35 * distort)) * 0.5 + 0.5
    fine = periodic_noise(rng, beta=1.0, lowest=8, aspect=12.0)
    c0 = _palette(rng, "wood")
    c1 = c0 * rng.uniform(0.55, 0.8)
    img = _mix(c0, c1, g**3 + 0.08 * fine)
    return _srgb_to_linear(img)


def tiles(rng: np.random.Generator) -> np.ndarray:
    X, Y = _grid()
    n = int(rng.choice([2, 3, 4, 6, 8]))
    grout = rng.uniform(0.015, 0.05) * n
    cu, cv = (X * n) % 1.0, (Y * n) % 1.0
    is_grout = (cu < grout) | (cv < grout)
    c0, c1 = _palette(rng, "paint"), _palette(rng, "paint")
    ij = (np.floor(X * n) + np.floor(Y * n) * n).astype(int)
    var = rng.uniform(-0.06, 0.06, size=(n * n, 3))
    checker = ((np.floor(X * n) + np.floor(Y * n)) % 2 == 0) if rng.random() < 0.4 else np.zeros_like(X, bool)
    img = np.where(checker[..., None], c1, c0) + var[ij]
    img = img + 0.03 * periodic_noise(rng, beta=1.5, lowest=4)[..., None]
    img[is_grout] = _palette(rng, "paint") * 0.6
    return _srgb_to_linear(img)


def fabric(rng: np.random.Generator) -> np.ndarray:
    X, Y = _grid()
    k = int(rng.choice([32, 48, 64]))
    weave = np.sin(2 * np.pi * k * X) * np.sin(2 * np.pi * k * Y)
    c0 = _palette(rng, "any") * rng.uniform(0.5, 1.0)
    blotch = periodic_noise(rng, beta=2.5, lowest=1, highest=8)
    img = c0 * (
        1
        + 0.12 * weave[..., None]
        + 0.1 * blotch[..., None]
        + 0.06 * periodic_noise(rng, beta=0.5, lowest=16)[..., None]
    )
    return _srgb_to_linear(img)


def stripes(rng: np.random.Generator) -> np.ndarray:
    X, Y = _grid()
    n = int(rng.integers(2, 9))
    widths = rng.dirichlet(np.ones(n))
    edges = np.concatenate([[0], np.cumsum(widths)])
    cols = [_palette(rng, "any") for _ in range(n)]
    coord = X if rng.random() < 0.5 else Y
    idx = np.clip(np.searchsorted(edges, coord, side="right") - 1, 0, n - 1)
    img = np.array(cols)[idx] * (1 + 0.04 * periodic_noise(rng, beta=1.5, lowest=4)[..., None])
    return _srgb_to_linear(img)


def checker(rng: np.random.Generator) -> np.ndarray:
    X, Y = _grid()
    n = int(rng.choice([2, 4, 6, 8]))
    m = (np.floor(X * n) + np.floor(Y * n)) % 2
    img = _mix(_palette(rng, "any"), _palette(rng, "paint"), m)
    return _srgb_to_linear(img)


def paint(rng: np.random.Generator) -> np.ndarray:
    X, Y = _grid()
    c0 = _palette(rng, "paint")
    grad = periodic_noise(rng, beta=4.0, lowest=1, highest=3)
    img = c0 * (1 + 0.08 * grad[..., None] + 0.015 * periodic_noise(rng, beta=0.5, lowest=32)[..., None])
    return _srgb_to_linear(img)


PROCEDURAL = {"wood": wood, "tiles": tiles, "fabric": fabric, "stripes": stripes, "checker": checker, "paint": paint}


# --------------------------------------------------------------------------- photos
class PhotoBank:
    """Lazily loaded scikit-image sample photos (shipped with the wheel, no download)."""

    def __init__(self) -> None:
        try:
            import skimage.data  # noqa: F401
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise DataError(
                "photo textures need scikit-image: pip install 'm23d[data]' (or pass photo_textures=False)"
            ) from exc
        self._cache: dict[str, np.ndarray] = {}

    def get(self, name: str) -> np.ndarray:
        """(S, S, 3) float32 sRGB in [0, 1]; grey photos are replicated to 3 channels."""
        if name not in self._cache:
            import skimage.data

            img = getattr(skimage.data, name)()
            img = np.asarray(img)
            if img.ndim == 2:
                img = np.repeat(img[..., None], 3, axis=2)
            img = img[..., :3].astype(np.float32) / 255.0
            self._cache[name] = cv2.resize(img, (TEXTURE_SIZE, TEXTURE_SIZE), interpolation=cv2.INTER_AREA)
        return self._cache[name]

    def poster(self, rng: np.random.Generator) -> tuple[np.ndarray, str]:
        name = str(rng.choice(PHOTO_POSTERS))
        img = self.get(name)
        if np.allclose(img[..., 0], img[..., 1]):  # grey: tint it
            img = img * (0.6 + 0.4 * _palette(rng, "any"))
        return _srgb_to_linear(img), f"photo:{name}"

    def tile(self, rng: np.random.Generator) -> tuple[np.ndarray, str]:
        name = str(rng.choice(PHOTO_TILES))
        img = self.get(name)
        img = np.concatenate([img, img[:, ::-1]], axis=1)
        img = np.concatenate([img, img[::-1]], axis=0)  # mirror-tiled: seamless
        img = cv2.resize(img, (TEXTURE_SIZE, TEXTURE_SIZE), interpolation=cv2.INTER_AREA)
        img = img * (0.55 + 0.45 * _palette(rng, "paint"))
        return _srgb_to_linear(img), f"photo-tile:{name}"


# --------------------------------------------------------------------------- atlas
class TextureAtlas:
    """All of a scene's materials in one mip-mapped texel array, looked up per pixel.

    Level l holds (M, S/2^l, S/2^l, 3) texels, the 2x2 box average of level l-1; all
    levels are stored flat in one (sum_l M*s_l^2, 3) array so a lookup is one gather.
    """

    def __init__(self, materials: list[Material], min_level_size: int = 1) -> None:
        if not materials:
            raise ValueError("no materials")
        tex = np.stack([m.texture for m in materials]).astype(np.float32)
        levels = [tex]
        while levels[-1].shape[1] > min_level_size:
            t = levels[-1]
            levels.append(0.25 * (t[:, 0::2, 0::2] + t[:, 1::2, 0::2] + t[:, 0::2, 1::2] + t[:, 1::2, 1::2]))
        self.levels = levels
        self.size = tex.shape[1]
        self.num_materials = len(materials)
        self._flat = np.concatenate([lv.reshape(-1, 3) for lv in levels])
        sizes = np.array([lv.shape[1] for lv in levels], np.int64)
        if self.num_materials * (sizes**2).sum() >= 2**31:
            raise ValueError("too many materials for one atlas")
        self._level_size = sizes.astype(np.int32)
        self._level_offset = np.concatenate([[0], np.cumsum(self.num_materials * sizes**2)[:-1]]).astype(np.int32)
        self.tile = np.array([m.tile for m in materials], np.float32)  # (M, 2) metres per repeat
        self._inv_tile = (1.0 / self.tile).astype(np.float32)
        self._log2_texels = np.log2(self.size / self.tile.min(axis=1)).astype(np.float32)

    def lookup(self, material: np.ndarray, uv: np.ndarray, metres_per_pixel: np.ndarray) -> np.ndarray:
        """Texture colour at surface coordinates (nearest texel of the mip level of the footprint).

        Args:
            material: (N,) int material ids.
            uv: (N, 2) surface coordinates (m).
            metres_per_pixel: (N,) footprint of one image pixel on the surface (m), picks the mip level.

        Returns:
            (N, 3) float32 linear albedo.
        """
        rep = uv * self._inv_tile[material]  # texture repeats
        lvl = np.log2(np.maximum(metres_per_pixel, 1e-9)).astype(np.float32) + self._log2_texels[material]
        level = np.clip(lvl, 0, len(self.levels) - 1).astype(np.int32)  # floor for lvl >= 0
        s = self._level_size[level]
        frac = rep - np.floor(rep)
        x = np.minimum((frac[:, 0] * s).astype(np.int32), s - 1)
        y = np.minimum(((1.0 - frac[:, 1]) * s).astype(np.int32), s - 1)  # texture "up" = image row 0
        idx = self._level_offset[level] + (material.astype(np.int32) * s + y) * s + x
        return self._flat[idx]
