"""Random indoor scene layouts built from primitives.

A scene is a room shell (floor, four walls, ceiling; sometimes a doorway or a
window opening with something behind it), furniture along the walls and in
the middle (tables, shelves, chairs, cabinets, sofas, boxes, lamps), smaller
objects on the furniture's surfaces (boxes, cans, mugs, balls), pictures on the
walls and a rug. World frame: z up, the floor at z = 0, the room spanning
[0, W] x [0, D] x [0, H] (m).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from m23d.data.synth.geometry import MeshBuilder, SceneMesh, box, cylinder, sphere, wall_with_opening, yaw_matrix
from m23d.data.synth.shading import Lighting, PointLight
from m23d.data.synth.textures import PROCEDURAL, Material, PhotoBank


@dataclass(frozen=True)
class Footprint:
    """Axis-aligned floor rectangle (m) of an item, for collision and camera paths."""

    x0: float
    y0: float
    x1: float
    y1: float
    height: float

    def contains(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        xy = np.atleast_2d(xy)
        return (
            (xy[:, 0] > self.x0 - margin)
            & (xy[:, 0] < self.x1 + margin)
            & (xy[:, 1] > self.y0 - margin)
            & (xy[:, 1] < self.y1 + margin)
        )

    def overlaps(self, other: "Footprint", margin: float = 0.0) -> bool:
        return not (
            self.x1 + margin <= other.x0
            or other.x1 + margin <= self.x0
            or self.y1 + margin <= other.y0
            or other.y1 + margin <= self.y0
        )


@dataclass
class SceneLayout:
    """Everything the renderer and the trajectory generator need about one scene.

    Attributes:
        mesh: the triangle soup (world frame).
        materials: material list (indices used by ``mesh.material``).
        lighting: lights, ambient term and exposure.
        room: (W, D, H) room size (m).
        footprints: floor rectangles of the furniture (camera paths avoid them).
        targets: (K, 3) points of interest the hand-held camera looks at (m).
        description: list of item names (for the scene's json).
    """

    mesh: SceneMesh
    materials: list[Material]
    lighting: Lighting
    room: tuple[float, float, float]
    footprints: list[Footprint]
    targets: np.ndarray
    description: list[str] = field(default_factory=list)


class _Scene:
    """Mutable state while a layout is generated."""

    def __init__(self, rng: np.random.Generator, photos: PhotoBank | None) -> None:
        self.rng = rng
        self.photos = photos
        self.materials: list[Material] = []
        self.mesh = MeshBuilder()
        self.footprints: list[Footprint] = []
        self.targets: list[np.ndarray] = []
        self.surfaces: list[tuple] = []  # (x0, y0, x1, y1, z, clearance) support rectangles (m)
        self.items: list[str] = []

    # ---- materials
    def material(self, kind: str, tile: float | tuple[float, float] | None = None) -> int:
        """Add a material of a procedural ``kind`` (or "photo-tile") and return its id."""
        rng = self.rng
        if kind == "photo-tile" and self.photos is None:
            kind = "fabric"
        if kind == "photo-tile":
            tex, name = self.photos.tile(rng)
        else:
            tex, name = PROCEDURAL[kind](rng), kind
        if tile is None:
            tile = float(rng.uniform(0.4, 1.6))
        if np.isscalar(tile):
            tile = (float(tile), float(tile))
        self.materials.append(Material(tex.astype(np.float32), (float(tile[0]), float(tile[1])), name))
        return len(self.materials) - 1

    def poster_material(self, w: float, h: float) -> int:
        if self.photos is not None and self.rng.random() < 0.8:
            tex, name = self.photos.poster(self.rng)
        else:
            kind = str(self.rng.choice(["stripes", "checker", "tiles", "fabric"]))
            tex, name = PROCEDURAL[kind](self.rng), kind
        self.materials.append(Material(tex.astype(np.float32), (w, h), name))
        return len(self.materials) - 1

    def object_material(self) -> int:
        kind = str(self.rng.choice(["stripes", "checker", "fabric", "paint", "wood", "tiles", "photo-tile"]))
        return self.material(kind, tile=float(self.rng.uniform(0.1, 0.5)))

    def uv0(self) -> tuple[float, float]:
        return (float(self.rng.uniform(0, 3)), float(self.rng.uniform(0, 3)))

    # ---- placement
    def place(self, part: MeshBuilder, x: float, y: float, z: float, yaw: float) -> None:
        self.mesh.extend(part.transformed(yaw_matrix(yaw), np.array([x, y, z])))


def _footprint(x: float, y: float, sx: float, sy: float, yaw: float, h: float) -> Footprint:
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    hx, hy = (c * sx + s * sy) / 2, (s * sx + c * sy) / 2
    return Footprint(x - hx, y - hy, x + hx, y + hy, h)


# --------------------------------------------------------------------------- furniture
# (local frame: centred, bottom z=0, front = -y)
def _table(sc: _Scene, sx, sy, h) -> tuple[MeshBuilder, list]:
    top_m, leg_m = sc.material("wood"), sc.material(str(sc.rng.choice(["wood", "paint"])))
    b = MeshBuilder()
    t = 0.03
    top = box((sx, sy, t), top_m, sc.uv0())
    b.extend(top.transformed(np.eye(3), (0, 0, h - t)))
    lw = 0.05
    for dx in (-1, 1):
        for dy in (-1, 1):
            b.extend(box((lw, lw, h - t), leg_m).transformed(np.eye(3), (dx * (sx / 2 - lw), dy * (sy / 2 - lw), 0)))
    return b, [(-sx / 2, -sy / 2, sx / 2, sy / 2, h, 0.4)]


def _shelf(sc: _Scene, sx, sy, h) -> tuple[MeshBuilder, list]:
    m = sc.material(str(sc.rng.choice(["wood", "paint"])))
    back = sc.material(str(sc.rng.choice(["paint", "wood"])))
    b = MeshBuilder()
    t = 0.025
    n = int(sc.rng.integers(3, 6))
    b.extend(box((t, sy, h), m).transformed(np.eye(3), (-sx / 2 + t / 2, 0, 0)))
    b.extend(box((t, sy, h), m).transformed(np.eye(3), (sx / 2 - t / 2, 0, 0)))
    b.extend(box((sx, t, h), back).transformed(np.eye(3), (0, sy / 2 - t / 2, 0)))
    surfaces = []
    for i in range(n + 1):
        z = i * (h - t) / n
        b.extend(box((sx - 2 * t, sy - t, t), m, sc.uv0()).transformed(np.eye(3), (0, -t / 2, z)))
        surfaces.append((-sx / 2 + t, -sy / 2, sx / 2 - t, sy / 2 - t, z + t, (h - t) / n - t - 0.01))
    top = surfaces[-1][:5] + (0.4,)
    return b, surfaces[:-1] + ([top] if h < 1.6 else [])


def _cabinet(sc: _Scene, sx, sy, h) -> tuple[MeshBuilder, list]:
    body = sc.material(str(sc.rng.choice(["wood", "paint", "tiles"])))
    front = sc.material(str(sc.rng.choice(["wood", "paint", "stripes", "checker"])), tile=(sx, h))
    b = box((sx, sy, h), body, sc.uv0(), face_materials={"-y": front})
    return b, [(-sx / 2, -sy / 2, sx / 2, sy / 2, h, 0.4)]


def _chair(sc: _Scene, sx, sy, h) -> tuple[MeshBuilder, list]:
    m = sc.material(str(sc.rng.choice(["wood", "fabric", "paint"])))
    seat_h = 0.45
    b = MeshBuilder()
    b.extend(box((sx, sy, 0.04), m).transformed(np.eye(3), (0, 0, seat_h - 0.04)))
    for dx in (-1, 1):
        for dy in (-1, 1):
            b.extend(
                box((0.04, 0.04, seat_h - 0.04), m).transformed(
                    np.eye(3), (dx * (sx / 2 - 0.03), dy * (sy / 2 - 0.03), 0)
                )
            )
    b.extend(box((sx, 0.04, h - seat_h), m).transformed(np.eye(3), (0, sy / 2 - 0.02, seat_h)))
    return b, []


def _sofa(sc: _Scene, sx, sy, h) -> tuple[MeshBuilder, list]:
    m = sc.material(str(sc.rng.choice(["fabric", "photo-tile", "stripes"])), tile=float(sc.rng.uniform(0.3, 0.8)))
    b = MeshBuilder()
    seat = 0.42
    b.extend(box((sx, sy, seat), m, sc.uv0()))
    b.extend(box((sx, 0.2, h - seat), m).transformed(np.eye(3), (0, sy / 2 - 0.1, seat)))
    for dx in (-1, 1):
        b.extend(box((0.18, sy, 0.2), m).transformed(np.eye(3), (dx * (sx / 2 - 0.09), 0, seat)))
    return b, []


def _lamp(sc: _Scene, sx, sy, h) -> tuple[MeshBuilder, list]:
    pole = sc.material("paint")
    shade = sc.material(str(sc.rng.choice(["fabric", "paint", "stripes"])), tile=0.3)
    b = cylinder(0.15, 0.03, pole)
    b.extend(cylinder(0.015, h - 0.3, pole, segments=8, caps=False))
    b.extend(cylinder(0.18, 0.3, shade).transformed(np.eye(3), (0, 0, h - 0.3)))
    return b, []


_FURNITURE = {
    # name: (builder, size ranges (sx, sy, h), goes against a wall)
    "table": (_table, ((0.8, 1.8), (0.6, 1.0), (0.7, 0.8))),
    "desk": (_table, ((1.0, 1.6), (0.5, 0.8), (0.72, 0.78))),
    "shelf": (_shelf, ((0.6, 1.4), (0.3, 0.45), (0.9, 2.0))),
    "cabinet": (_cabinet, ((0.5, 1.4), (0.4, 0.6), (0.5, 1.2))),
    "chair": (_chair, ((0.42, 0.5), (0.42, 0.5), (0.85, 1.0))),
    "sofa": (_sofa, ((1.4, 2.2), (0.8, 0.95), (0.8, 0.95))),
    "lamp": (_lamp, ((0.36, 0.36), (0.36, 0.36), (1.4, 1.8))),
    "crate": (_cabinet, ((0.3, 0.7), (0.3, 0.7), (0.3, 0.7))),
}


def _small_object(sc: _Scene, surface) -> None:
    x0, y0, x1, y1, z, clearance = surface
    rng = sc.rng
    if clearance < 0.06:
        return
    kind = str(rng.choice(["box", "box", "can", "mug", "ball", "book"]))
    m = sc.object_material()
    if kind in ("box", "book"):
        s = (
            (rng.uniform(0.08, 0.35), rng.uniform(0.06, 0.3), rng.uniform(0.05, 0.3))
            if kind == "box"
            else (rng.uniform(0.03, 0.06), rng.uniform(0.15, 0.25), rng.uniform(0.18, 0.3))
        )
        s = (s[0], s[1], min(s[2], clearance - 0.01))
        part, r = box(s, m, sc.uv0()), max(s[0], s[1]) / 2
    elif kind in ("can", "mug"):
        r = rng.uniform(0.03, 0.06)
        ch = rng.uniform(0.08, 0.2) if kind == "can" else rng.uniform(0.08, 0.11)
        part = cylinder(r, min(ch, clearance - 0.01), m, segments=12)
    else:
        r = min(rng.uniform(0.05, 0.13), (clearance - 0.01) / 2)
        part = sphere(r, m)
    if x1 - x0 < 2 * r + 0.02 or y1 - y0 < 2 * r + 0.02:
        return
    x = rng.uniform(x0 + r, x1 - r)
    y = rng.uniform(y0 + r, y1 - r)
    sc.place(part, x, y, z, float(rng.uniform(0, 2 * np.pi)))
    sc.targets.append(np.array([x, y, z + 0.05]))
    sc.items.append(kind)


def _transform_surface(surf, x, y, yaw):
    """Local support rectangle -> world axis-aligned rectangle (the inscribed one for 90 deg yaws)."""
    x0, y0, x1, y1, z, clearance = surf
    R = yaw_matrix(yaw)[:2, :2]
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) @ R.T + (x, y)
    lo, hi = corners.min(0), corners.max(0)
    return (lo[0], lo[1], hi[0], hi[1], z, clearance)


# --------------------------------------------------------------------------- the room
def generate_layout(rng: np.random.Generator, photos: PhotoBank | None = None) -> SceneLayout:
    """A random room with furniture, objects, lights; deterministic given ``rng``'s state."""
    sc = _Scene(rng, photos)
    W, D, H = rng.uniform(3.5, 7.0), rng.uniform(3.5, 7.0), rng.uniform(2.4, 3.0)

    floor_m = sc.material(
        str(rng.choice(["wood", "tiles", "photo-tile", "checker"])), tile=float(rng.uniform(0.5, 2.0))
    )
    ceil_m = sc.material("paint", tile=3.0)
    wall_kinds = ["paint", "stripes", "tiles", "photo-tile", "photo-tile", "wood", "fabric"]
    wall_m = [sc.material(str(rng.choice(wall_kinds)), tile=float(rng.uniform(0.6, 2.5))) for _ in range(2)]

    Z = np.array([0, 0, 1.0])
    X, Y = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    sc.mesh.add_quad((0, 0, 0), X, Y, W, D, floor_m, sc.uv0())
    sc.mesh.add_quad((0, D, H), X, -Y, W, D, ceil_m)
    # walls: (origin, axis, length, inward normal)
    walls = [((0, 0, 0), X, W), ((W, 0, 0), Y, D), ((W, D, 0), -X, W), ((0, D, 0), -Y, D)]
    opening_wall = int(rng.integers(0, 4)) if rng.random() < 0.7 else -1
    openings = {}
    for i, (o, ax, length) in enumerate(walls):
        opening = None
        if i == opening_wall:
            if rng.random() < 0.5:  # doorway
                w = rng.uniform(0.8, 1.0)
                u0 = rng.uniform(0.3, length - w - 0.3)
                opening = (u0, u0 + w, 0.0, min(2.05, H - 0.2))
            else:  # window
                w = rng.uniform(0.8, min(2.0, length - 0.8))
                u0 = rng.uniform(0.3, length - w - 0.3)
                opening = (u0, u0 + w, 0.9, min(0.9 + rng.uniform(0.9, 1.3), H - 0.2))
            openings[i] = opening
        sc.mesh.extend(wall_with_opening(o, ax, length, H, wall_m[i % 2], opening, sc.uv0()))
        # skirting board
        if rng.random() < 0.5:
            sk = sc.material("paint", tile=1.0)
            inward = np.cross(Z, ax)
            segs = [(0.0, length)] if opening is None or opening[2] > 0 else [(0.0, opening[0]), (opening[1], length)]
            for a, bb in segs:
                if bb - a > 0.05:
                    sc.mesh.add_quad(np.asarray(o) + ax * a + inward * 0.012, ax, Z, bb - a, 0.08, sk)
    # what lies behind an opening: a corridor box (doorway) or a far backdrop (window, beyond the depth range)
    for i, (u0, u1, z0, z1) in openings.items():
        o, ax, length = walls[i]
        outward = -np.cross(Z, ax)
        depth = 1.2 if z0 == 0 else 9.0
        m = sc.material(str(rng.choice(["paint", "photo-tile"])), tile=float(rng.uniform(1.0, 3.0)))
        base = np.asarray(o, float) + ax * u0
        w, zt = u1 - u0, z1
        back = base + outward * depth
        if z0 == 0:  # corridor: side walls, floor, ceiling, back wall
            sc.mesh.add_quad(back, ax, Z, w, zt, m)
            sc.mesh.add_quad(base, outward, Z, depth, zt, m)
            sc.mesh.add_quad(base + ax * w, outward, Z, depth, zt, m)
            sc.mesh.add_quad(base, ax, outward, w, depth, floor_m)
            sc.mesh.add_quad(base + Z * zt, ax, outward, w, depth, ceil_m)
        else:
            sc.mesh.add_quad(back + ax * (-3) + Z * (-1), ax, Z, w + 6, zt + 3, m)

    # furniture along the walls
    n_wall = int(rng.integers(3, 7))
    wall_choices = ["shelf", "shelf", "cabinet", "cabinet", "sofa", "desk", "table", "lamp", "crate"]
    for _ in range(n_wall * 4):
        if len([f for f in sc.footprints]) >= n_wall:
            break
        name = str(rng.choice(wall_choices))
        fn, (rx, ry, rh) = _FURNITURE[name]
        sx, sy, h = rng.uniform(*rx), rng.uniform(*ry), rng.uniform(*rh)
        wi = int(rng.integers(0, 4))
        o, ax, length = walls[wi]
        if length < sx + 0.2:
            continue
        a = rng.uniform(sx / 2 + 0.05, length - sx / 2 - 0.05)
        if wi in openings and openings[wi][0] - sx / 2 - 0.1 < a < openings[wi][1] + sx / 2 + 0.1:
            continue
        inward = np.cross(Z, ax)
        c = np.asarray(o, float) + ax * a + inward * (sy / 2 + 0.02)
        yaw = float(np.arctan2(ax[1], ax[0]) + np.pi)  # local +y (the back) against the wall
        fp = _footprint(c[0], c[1], sx, sy, yaw, h)
        if any(fp.overlaps(f, 0.1) for f in sc.footprints):
            continue
        part, surfaces = fn(sc, sx, sy, h)
        sc.place(part, c[0], c[1], 0.0, yaw)
        sc.footprints.append(fp)
        sc.targets.append(np.array([c[0], c[1], h * 0.6]))
        sc.surfaces += [_transform_surface(s, c[0], c[1], yaw) for s in surfaces]
        sc.items.append(name)

    # a central group: a table with chairs, or a coffee table, or crates
    cx, cy = rng.uniform(W * 0.35, W * 0.65), rng.uniform(D * 0.35, D * 0.65)
    if rng.random() < 0.85:
        name = str(rng.choice(["table", "table", "crate", "cabinet"]))
        fn, (rx, ry, rh) = _FURNITURE[name]
        sx, sy, h = rng.uniform(*rx), rng.uniform(*ry), rng.uniform(*rh)
        if name == "cabinet":
            h = min(h, 0.6)
        yaw = float(rng.choice([0.0, np.pi / 2]) + rng.normal(0, 0.15))
        fp = _footprint(cx, cy, sx, sy, yaw, h)
        if not any(fp.overlaps(f, 0.3) for f in sc.footprints):
            part, surfaces = fn(sc, sx, sy, h)
            sc.place(part, cx, cy, 0.0, yaw)
            sc.footprints.append(fp)
            sc.targets.append(np.array([cx, cy, h]))
            # inscribed support rectangle of a rotated table: shrink to be safe
            for s in surfaces:
                x0, y0, x1, y1, z, cl = _transform_surface(s, cx, cy, yaw)
                k = 0.15 * min(x1 - x0, y1 - y0)
                sc.surfaces.append((x0 + k, y0 + k, x1 - k, y1 - k, z, cl))
            sc.items.append(name)
            if name == "table":  # chairs around it, backs turned away from the table
                R = yaw_matrix(yaw)[:2, :2]
                sides = [(0.0, -1.0), (0.0, 1.0), (-1.0, 0.0), (1.0, 0.0)]
                for k in rng.permutation(4)[: int(rng.integers(0, 4))]:
                    d_local = np.array(sides[k])
                    off = (sy / 2 + 0.25) if d_local[0] == 0 else (sx / 2 + 0.25)
                    d = R @ d_local
                    px, py = cx + d[0] * off, cy + d[1] * off
                    ang = float(np.arctan2(-d[0], d[1]))
                    cfp = _footprint(px, py, 0.45, 0.45, ang, 0.9)
                    if any(cfp.overlaps(f, 0.02) for f in sc.footprints) or not (
                        0.3 < px < W - 0.3 and 0.3 < py < D - 0.3
                    ):
                        continue
                    part, _ = _chair(sc, 0.45, 0.45, rng.uniform(0.85, 1.0))
                    sc.place(part, px, py, 0.0, ang)
                    sc.footprints.append(cfp)
                    sc.items.append("chair")

    # small objects on the support surfaces
    for s in sc.surfaces:
        for _ in range(int(rng.integers(0, 4))):
            _small_object(sc, s)

    # pictures on the walls and a rug
    for _ in range(int(rng.integers(2, 7))):
        wi = int(rng.integers(0, 4))
        o, ax, length = walls[wi]
        w, h = rng.uniform(0.3, 1.2), rng.uniform(0.3, 0.9)
        if length < w + 0.4:
            continue
        a = rng.uniform(0.2, length - w - 0.2)
        z = rng.uniform(1.0, max(1.05, H - h - 0.2))
        inward = np.cross(Z, ax)
        m = sc.poster_material(w, h)
        sc.mesh.add_quad(np.asarray(o, float) + ax * a + inward * 0.015 + Z * z, ax, Z, w, h, m)
        sc.targets.append(np.asarray(o, float) + ax * (a + w / 2) + Z * (z + h / 2))
        sc.items.append("picture")
    if rng.random() < 0.6:
        rw, rd = rng.uniform(1.0, 2.5), rng.uniform(0.8, 2.0)
        rx, ry = rng.uniform(0.3, max(0.31, W - rw - 0.3)), rng.uniform(0.3, max(0.31, D - rd - 0.3))
        m = sc.material(
            str(rng.choice(["stripes", "fabric", "checker", "photo-tile"])),
            tile=(rw, rd) if rng.random() < 0.5 else None,
        )
        sc.mesh.add_quad((rx, ry, 0.004), X, Y, rw, rd, m)
        sc.items.append("rug")

    # lights: one or two point lights under the ceiling, ambient, exposure
    n_lights = int(rng.integers(1, 3))
    lights = []
    for _ in range(n_lights):
        p = np.array([rng.uniform(0.8, W - 0.8), rng.uniform(0.8, D - 0.8), H - rng.uniform(0.15, 0.4)])
        warm = rng.uniform(-0.12, 0.12)
        colour = np.array([1.0 + warm, 1.0, 1.0 - warm])
        lights.append(PointLight(p, colour, float(rng.uniform(2.0, 5.0))))
    ambient = np.full(3, rng.uniform(0.12, 0.3)) * np.array([1.0, 1.0, rng.uniform(0.95, 1.08)])
    lighting = Lighting(lights=tuple(lights), ambient=ambient, exposure=float(rng.uniform(0.9, 1.6)))

    return SceneLayout(
        mesh=sc.mesh.build(),
        materials=sc.materials,
        lighting=lighting,
        room=(float(W), float(D), float(H)),
        footprints=sc.footprints,
        targets=np.array(sc.targets),
        description=sc.items,
    )
