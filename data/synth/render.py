"""Ray-cast renderer: Open3D ``RaycastingScene`` + numpy texture lookup and shading.

One ``cast_rays`` per frame gives z-depth, triangle id, barycentric (u, v) and the
triangle normal of every pixel; the texture coordinate is interpolated from the
triangle's corner uvs with the barycentrics (hit = (1-a-b) v0 + a v1 + b v2),
the mip-mapped atlas gives the albedo, and optional shadow rays (``test_occlusions``)
decide which lights each point sees.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from m23d.data.synth.camera import camera_ray_directions
from m23d.data.synth.layout import SceneLayout
from m23d.data.synth.sensor import ColourSensorConfig, DepthSensorConfig, simulate_colour, simulate_depth
from m23d.data.synth.shading import shade, tone_map
from m23d.data.synth.textures import TextureAtlas

#: Background colour (sRGB) where a ray hits nothing.
BACKGROUND = np.array([0.05, 0.05, 0.06], np.float32)


@dataclass
class RayHits:
    """Per-pixel ray-cast results (H x W).

    z: exact z-depth (m), inf where nothing was hit; triangle: int64 triangle id, -1 = none;
    bary: (H, W, 2) barycentric (a, b); normal: (H, W, 3) unit triangle normal facing the camera;
    cos_incidence: |cos| between ray and normal; world_dirs: (H, W, 3) world ray directions
    (camera z = 1), so the hit point is ``camera_centre + z * world_dirs``.
    """

    z: np.ndarray
    triangle: np.ndarray
    bary: np.ndarray
    normal: np.ndarray
    cos_incidence: np.ndarray
    world_dirs: np.ndarray


@dataclass
class Frame:
    """A rendered frame: colour uint8 (H, W, 3) RGB (None if not rendered), depth uint16 mm (H, W),
    and the exact hits (for tests)."""

    color: np.ndarray | None
    depth_mm: np.ndarray
    hits: RayHits


class Renderer:
    """Renders one scene layout from arbitrary poses.

    Args:
        layout: the scene.
        shadows: cast shadow rays towards each light (one extra ray cast per light).
        nthreads: Open3D threads (0 = all cores).
        shadow_stride: shadow rays are cast at every ``shadow_stride``-th pixel and the
            visibility is upsampled bilinearly (soft shadow edges, 4x fewer rays at 2).
    """

    def __init__(self, layout: SceneLayout, shadows: bool = True, nthreads: int = 0, shadow_stride: int = 2) -> None:
        self.layout = layout
        self.shadows = shadows
        self.shadow_stride = shadow_stride
        self.nthreads = nthreads
        mesh = layout.mesh
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.triangles))
        self.atlas = TextureAtlas(layout.materials)
        # per-triangle texture-coordinate table: uv = uv0 + a * e1 + b * e2 (barycentric a, b)
        cuv = mesh.corner_uv.astype(np.float32)
        self._uv_table = np.concatenate([cuv[:, 0], cuv[:, 1] - cuv[:, 0], cuv[:, 2] - cuv[:, 0]], axis=1)  # (T, 6)
        self._dirs_cache: dict = {}

    def _dirs(self, K: np.ndarray, height: int, width: int) -> tuple:
        """Cached camera-frame ray directions (H*W, 3) float32 (z = 1), their norms, and their x, y columns."""
        key = (K.tobytes(), height, width)
        if key not in self._dirs_cache:
            d = camera_ray_directions(K, height, width).reshape(-1, 3).astype(np.float32)
            cols = (np.ascontiguousarray(d[:, 0]), np.ascontiguousarray(d[:, 1]))
            self._dirs_cache = {key: (d, np.linalg.norm(d, axis=1), cols)}
        return self._dirs_cache[key]

    def cast(self, T_world_from_cam: np.ndarray, K: np.ndarray, height: int, width: int) -> RayHits:
        """Ray-cast the scene from a camera (T_world_from_cam 4x4, K 3x3, image H x W)."""
        d_cam, d_norm, (du, dv) = self._dirs(K, height, width)
        R, t = T_world_from_cam[:3, :3].astype(np.float32), T_world_from_cam[:3, 3].astype(np.float32)
        rays = np.empty((len(d_cam), 6), np.float32)
        rays[:, :3] = t
        # d_world = R @ d_cam with d_cam.z = 1, one column at a time (a BLAS (N,3)@(3,3) is ~10x slower here)
        for k in range(3):
            rays[:, 3 + k] = du * R[k, 0] + dv * R[k, 1] + R[k, 2]
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        z = ans["t_hit"].numpy()  # direction has camera z = 1 -> t_hit is the z-depth
        hit = np.isfinite(z)
        tri = np.where(hit, ans["primitive_ids"].numpy().astype(np.int64), -1)
        n = ans["primitive_normals"].numpy()
        dn = np.einsum("ij,ij->i", n, rays[:, 3:])
        n *= np.where(dn > 0, -1.0, 1.0).astype(np.float32)[:, None]  # two-sided: normal faces the camera
        cos = np.where(hit, np.abs(dn) / d_norm, 0.0)
        shape = (height, width)
        return RayHits(
            z=z.reshape(shape),
            triangle=tri.reshape(shape),
            bary=ans["primitive_uvs"].numpy().reshape(height, width, 2),
            normal=n.reshape(height, width, 3),
            cos_incidence=cos.reshape(shape),
            world_dirs=rays[:, 3:].reshape(height, width, 3),
        )

    def shade_hits(self, hits: RayHits, T_world_from_cam: np.ndarray, K: np.ndarray, exposure: float) -> np.ndarray:
        """(H, W, 3) float32 sRGB in [0, 1] from ray hits (noise-free)."""
        H, W = hits.z.shape
        tri_all = hits.triangle.reshape(-1)
        hit = tri_all >= 0
        tri = np.where(hit, tri_all, 0)
        ab = hits.bary.reshape(-1, 2)
        mesh = self.layout.mesh
        t6 = self._uv_table[tri]  # (N, 6)
        uv = t6[:, 0:2] + t6[:, 2:4] * ab[:, :1] + t6[:, 4:6] * ab[:, 1:]
        z = np.where(hit, hits.z.reshape(-1), 1.0).astype(np.float32)
        cos = np.maximum(hits.cos_incidence.reshape(-1), 0.25)
        mpp = z / (np.float32(K[0, 0]) * cos)  # metres per pixel on the surface
        albedo = self.atlas.lookup(mesh.material[tri], uv, mpp)
        pts = hits.world_dirs.reshape(-1, 3) * z[:, None] + T_world_from_cam[:3, 3].astype(np.float32)
        nrm = hits.normal.reshape(-1, 3)
        visible = self._visibility(pts, nrm, H, W) if self.shadows else None
        rad = shade(albedo, pts, nrm, self.layout.lighting, visible)
        img = tone_map(rad, exposure)
        img[~hit] = BACKGROUND
        return img.reshape(H, W, 3)

    def _visibility(self, pts: np.ndarray, nrm: np.ndarray, H: int, W: int) -> np.ndarray | None:
        """(L, H*W) float32 light visibility from shadow rays cast at every 2nd pixel, upsampled bilinearly."""
        lights = self.layout.lighting.lights
        if not lights:
            return None
        s = self.shadow_stride
        p = pts.reshape(H, W, 3)[::s, ::s].reshape(-1, 3)
        origin = p + 2e-3 * nrm.reshape(H, W, 3)[::s, ::s].reshape(-1, 3)
        h, w = (H + s - 1) // s, (W + s - 1) // s
        vis = np.empty((len(lights), H * W), np.float32)
        r = np.empty((len(origin), 6), np.float32)
        r[:, :3] = origin
        for i, light in enumerate(lights):
            r[:, 3:] = light.position.astype(np.float32) - origin
            occ = self.scene.test_occlusions(
                o3d.core.Tensor.from_numpy(r), tnear=1e-4, tfar=1.0 - 1e-4, nthreads=self.nthreads
            )
            v = (~occ.numpy()).astype(np.float32).reshape(h, w)
            if s > 1:
                v = cv2.resize(v, (w * s, h * s), interpolation=cv2.INTER_LINEAR)[:H, :W]
            vis[i] = v.reshape(-1)
        return vis

    def render(
        self,
        T_world_from_cam: np.ndarray,
        K: np.ndarray,
        height: int,
        width: int,
        rng: np.random.Generator,
        depth_cfg: DepthSensorConfig = DepthSensorConfig(),
        colour_cfg: ColourSensorConfig = ColourSensorConfig(),
        color: bool = True,
    ) -> Frame:
        """Render a frame: sensor depth (mm) and, if ``color``, the colour image.

        The random draws happen in a fixed order (depth first, then colour) so a frame
        is reproducible from its generator's seed whether or not colour is rendered.
        """
        hits = self.cast(T_world_from_cam, K, height, width)
        depth = simulate_depth(hits.z, hits.cos_incidence, rng, depth_cfg)
        rgb = None
        if color:
            exposure = (
                self.layout.lighting.exposure * float(np.exp(rng.normal(0.0, colour_cfg.exposure_jitter)))
                if colour_cfg.exposure_jitter > 0
                else self.layout.lighting.exposure
            )
            rgb = simulate_colour(self.shade_hits(hits, T_world_from_cam, K, exposure), rng, colour_cfg)
        return Frame(color=rgb, depth_mm=depth, hits=hits)
