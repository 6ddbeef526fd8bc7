"""Triangle-soup primitives with texture coordinates and material ids.

Every primitive adds triangles whose three corners carry their own position and
texture coordinate (no shared vertices): boxes, quads, cylinders and spheres are
cheap (a scene has a few thousand triangles) and the renderer only needs, per
triangle, its corners, its corner uvs and its material.

Frames and units: world frame z-up, metres. Texture coordinates are in metres
along the surface (the material decides how many metres one texture repeat
covers), so a texture keeps its physical scale whatever the primitive's size.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SceneMesh:
    """A triangle soup ready for ray casting.

    Attributes:
        vertices: (T*3, 3) float32 world positions (m); triangle t uses rows 3t..3t+2.
        triangles: (T, 3) uint32 vertex indices (always ``arange(3T).reshape(T, 3)``).
        corner_uv: (T, 3, 2) float32 texture coordinates (m) of each triangle corner.
        material: (T,) int32 material index of each triangle.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    corner_uv: np.ndarray
    material: np.ndarray

    @property
    def num_triangles(self) -> int:
        return len(self.triangles)

    def corners(self) -> np.ndarray:
        """(T, 3, 3) float32 triangle corners."""
        return self.vertices.reshape(-1, 3, 3)


@dataclass
class MeshBuilder:
    """Collects triangles; ``build()`` returns the :class:`SceneMesh`."""

    _corners: list = field(default_factory=list)
    _uvs: list = field(default_factory=list)
    _mats: list = field(default_factory=list)

    def add_triangles(self, corners: np.ndarray, uvs: np.ndarray, material: int | np.ndarray) -> None:
        """Add triangles: corners (T,3,3) world (m), uvs (T,3,2) (m), material id(s)."""
        corners = np.asarray(corners, np.float64).reshape(-1, 3, 3)
        uvs = np.asarray(uvs, np.float64).reshape(-1, 3, 2)
        self._corners.append(corners)
        self._uvs.append(uvs)
        self._mats.append(np.broadcast_to(np.asarray(material, np.int32), (len(corners),)).copy())

    def add_quad(
        self, origin, axis_u, axis_v, size_u: float, size_v: float, material: int, uv_offset=(0.0, 0.0)
    ) -> None:
        """A rectangle ``origin + a*axis_u + b*axis_v`` for a in [0, size_u], b in [0, size_v].

        ``axis_u``/``axis_v`` are unit vectors; the texture's u runs along axis_u and its
        v along axis_v (v is "up" in the texture image).
        """
        o = np.asarray(origin, np.float64)
        eu = np.asarray(axis_u, np.float64) * size_u
        ev = np.asarray(axis_v, np.float64) * size_v
        p = np.stack([o, o + eu, o + eu + ev, o + ev])
        du, dv = uv_offset
        uv = np.array([[0, 0], [size_u, 0], [size_u, size_v], [0, size_v]], np.float64) + (du, dv)
        self.add_triangles(p[[[0, 1, 2], [0, 2, 3]]], uv[[[0, 1, 2], [0, 2, 3]]], material)

    def extend(self, other: "MeshBuilder") -> None:
        self._corners += other._corners
        self._uvs += other._uvs
        self._mats += other._mats

    def transformed(self, R: np.ndarray, t: np.ndarray) -> "MeshBuilder":
        """A copy with every corner mapped by ``x -> R x + t`` (uvs unchanged)."""
        out = MeshBuilder()
        out._corners = [c @ np.asarray(R).T + np.asarray(t) for c in self._corners]
        out._uvs = list(self._uvs)
        out._mats = list(self._mats)
        return out

    def build(self) -> SceneMesh:
        if not self._corners:
            raise ValueError("empty mesh")
        corners = np.concatenate(self._corners).astype(np.float32)
        t = len(corners)
        return SceneMesh(
            vertices=corners.reshape(-1, 3),
            triangles=np.arange(3 * t, dtype=np.uint32).reshape(t, 3),
            corner_uv=np.concatenate(self._uvs).astype(np.float32),
            material=np.concatenate(self._mats),
        )


def yaw_matrix(yaw: float) -> np.ndarray:
    """Rotation about the world z axis by ``yaw`` radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box(size, material, uv_offset=(0.0, 0.0), face_materials: dict | None = None) -> MeshBuilder:
    """An axis-aligned box centred on x, y = 0 with its bottom at z = 0.

    Args:
        size: (sx, sy, sz) edge lengths (m).
        material: material id of every face ...
        face_materials: ... unless overridden here, keys in {"+x","-x","+y","-y","+z","-z"}.
    """
    sx, sy, sz = (float(s) for s in size)
    fm = face_materials or {}
    b = MeshBuilder()
    x0, y0 = -sx / 2, -sy / 2
    X, Y, Z = np.eye(3)
    # side faces: texture "up" is +z
    b.add_quad((x0, y0, 0), X, Z, sx, sz, fm.get("-y", material), uv_offset)
    b.add_quad((-x0, -y0, 0), -X, Z, sx, sz, fm.get("+y", material), uv_offset)
    b.add_quad((-x0, y0, 0), Y, Z, sy, sz, fm.get("+x", material), uv_offset)
    b.add_quad((x0, -y0, 0), -Y, Z, sy, sz, fm.get("-x", material), uv_offset)
    b.add_quad((x0, y0, sz), X, Y, sx, sy, fm.get("+z", material), uv_offset)
    b.add_quad((x0, -y0, 0), X, -Y, sx, sy, fm.get("-z", material), uv_offset)
    return b


def cylinder(
    radius: float, height: float, material, segments: int = 16, caps: bool = True, cap_material=None
) -> MeshBuilder:
    """A vertical cylinder around the z axis, bottom at z = 0."""
    b = MeshBuilder()
    a = np.linspace(0.0, 2 * np.pi, segments + 1)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    arc = radius * a
    for i in range(segments):
        p0, p1 = ring[i], ring[i + 1]
        q = np.array([[p0[0], p0[1], 0], [p1[0], p1[1], 0], [p1[0], p1[1], height], [p0[0], p0[1], height]])
        uv = np.array([[arc[i], 0], [arc[i + 1], 0], [arc[i + 1], height], [arc[i], height]])
        b.add_triangles(q[[[0, 1, 2], [0, 2, 3]]], uv[[[0, 1, 2], [0, 2, 3]]], material)
    if caps:
        cm = material if cap_material is None else cap_material
        for z, order in ((height, 1), (0.0, -1)):
            c = np.zeros((segments, 3, 3))
            c[:, 0] = (0, 0, z)
            c[:, 1, :2] = ring[:-1] if order > 0 else ring[1:]
            c[:, 2, :2] = ring[1:] if order > 0 else ring[:-1]
            c[:, 1:, 2] = z
            b.add_triangles(c, c[:, :, :2] + radius, cm)
    return b


def sphere(radius: float, material, segments: int = 12, rings: int = 8) -> MeshBuilder:
    """A UV sphere centred at (0, 0, radius) (resting on z = 0)."""
    b = MeshBuilder()
    lon = np.linspace(0, 2 * np.pi, segments + 1)
    lat = np.linspace(-np.pi / 2, np.pi / 2, rings + 1)
    LON, LAT = np.meshgrid(lon, lat)
    P = np.stack([np.cos(LAT) * np.cos(LON), np.cos(LAT) * np.sin(LON), np.sin(LAT)], -1) * radius
    P[..., 2] += radius
    UV = np.stack([LON * radius, (LAT + np.pi / 2) * radius], -1)
    tri, uvs = [], []
    for i in range(rings):
        for j in range(segments):
            q = [P[i, j], P[i, j + 1], P[i + 1, j + 1], P[i + 1, j]]
            w = [UV[i, j], UV[i, j + 1], UV[i + 1, j + 1], UV[i + 1, j]]
            tri += [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]
            uvs += [[w[0], w[1], w[2]], [w[0], w[2], w[3]]]
    b.add_triangles(np.array(tri), np.array(uvs), material)
    return b


def wall_with_opening(
    origin, axis_u, length: float, height: float, material, opening=None, uv_offset=(0.0, 0.0)
) -> MeshBuilder:
    """A vertical wall quad (texture up = +z) with an optional rectangular hole.

    Args:
        origin: bottom-left corner (m); the wall spans ``origin + a*axis_u + b*z``.
        opening: None or (u0, u1, z0, z1) in wall coordinates (m), 0 < u0 < u1 < length, 0 <= z0 < z1 < height.
    """
    Z = np.array([0.0, 0.0, 1.0])
    o = np.asarray(origin, np.float64)
    eu = np.asarray(axis_u, np.float64)
    b = MeshBuilder()
    du, dv = uv_offset
    if opening is None:
        b.add_quad(o, eu, Z, length, height, material, uv_offset)
        return b
    u0, u1, z0, z1 = opening
    b.add_quad(o, eu, Z, u0, height, material, uv_offset)  # left strip
    b.add_quad(o + eu * u1, eu, Z, length - u1, height, material, (du + u1, dv))  # right strip
    if z0 > 0:
        b.add_quad(o + eu * u0, eu, Z, u1 - u0, z0, material, (du + u0, dv))  # below
    b.add_quad(o + eu * u0 + Z * z1, eu, Z, u1 - u0, height - z1, material, (du + u0, dv + z1))  # above
    return b
