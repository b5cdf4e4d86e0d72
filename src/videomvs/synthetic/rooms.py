"""The ``rooms`` world: furnished rooms built from real furniture models and photo textures.

:func:`generate_rooms` draws, from one ``numpy`` generator, a room and everything in it, as a
:class:`~videomvs.synthetic.meshworld.MeshWorld` of triangle meshes that
:class:`~videomvs.synthetic.raycast.MeshRenderer` ray-casts:

* **Floor plan**: a rectangle (3–7 m sides) or an L shape (a rectangle less one corner), ceiling 2.4–3.0 m.
* **Architecture**: floor, ceiling and walls as textured quads at physical scale (the Sweet Home 3D floor and wall
  textures, whose catalog gives the metric size of one tile, or plain paint), cut by openings for doors and windows
  (catalog door/window models set into the wall, with reveals as deep as the wall), a short corridor behind each
  door, and an outside box with photos (``plasma-workspace-wallpapers``, ``gnome-backgrounds``) seen through the
  windows, a sky above and ground below.
* **Furniture** by room type (living room, bedroom, kitchen-dining, office), each piece scaled to its catalog size:
  backs against walls facing the room (beds, wardrobes, sofas, shelves, dressers, kitchen runs with upper cabinets
  above them), free-standing (tables with chairs around them, armchairs, coffee tables, plants, lamps), rugs, ceiling
  lamps. Footprints never overlap (a 5 cm occupancy grid), nothing blocks a door, nothing taller than a window's sill
  stands in front of it, and a connected free region stays open for the camera.
* **Small objects** on tables, desks, shelves, dressers and kitchen units, at the catalog's ``dropOnTopElevation``,
  and **pictures** (framed photos) on free wall spans.
* **Lights**: ambient, the ceiling lamps, some of the floor and table lamps, and light from each window.

Every asset used is recorded in :attr:`MeshWorld.credits` (author, licence, installed source) for attribution.
World frame as elsewhere: metres, z up, floor ``z = 0``; the floor plan lies in ``[0, Lx] × [0, Ly]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from videomvs.synthetic import assets as assets_mod
from videomvs.synthetic.clutter import free_spot
from videomvs.synthetic.meshes import quad_part, rotation_z
from videomvs.synthetic.meshworld import AssetCredit, MeshPart, MeshWorld, SurfaceMaterial
from videomvs.synthetic.procedural import FreeSpace, PointLight, clearance_map, largest_free_area, rect_xy

#: Horizontal side range (m) of the bounding rectangle and height range (m) of the ceiling.
SIDE_RANGE = (3.0, 7.0)
HEIGHT_RANGE = (2.4, 3.0)
#: Probability of an L-shaped floor plan.
L_SHAPE_P = 0.35
#: Wall thickness range (m): the depth of the reveals around doors and windows.
WALL_THICKNESS = (0.12, 0.25)
#: Clearance (m) the generator keeps free for the camera (a connected region of at least this clearance).
FREE_CLEARANCE = 0.6
#: Occupancy grid cell (m).
CELL = 0.05
#: Lowest point (m) a ceiling lamp may hang down to (the camera flies at most 1.8 m high).
LAMP_LOWEST = 2.05
#: The room types and what they hold: (kind, (min, max) count, placement). Placements: "wall" (back against a
#: wall, facing the room), "corner" (the same, at a wall's end), "free" (anywhere), "table" (a table with chairs).
PROGRAMS: dict[str, list[tuple[str, tuple[int, int], str]]] = {
    "living": [("rug", (0, 1), "rug"), ("sofa", (1, 2), "wall"), ("shelf", (1, 3), "wall"),
               ("dresser", (0, 2), "wall"), ("coffee_table", (1, 1), "free"), ("armchair", (0, 2), "free"),
               ("table", (0, 1), "table"), ("lamp", (0, 2), "corner"), ("plant", (1, 3), "corner"),
               ("wall_decor", (0, 1), "wall")],
    "bedroom": [("rug", (0, 1), "rug"), ("bed", (1, 1), "wall"), ("wardrobe", (1, 2), "wall"),
                ("dresser", (1, 3), "wall"), ("desk", (0, 1), "desk"), ("shelf", (0, 2), "wall"),
                ("armchair", (0, 1), "free"), ("lamp", (0, 1), "corner"), ("plant", (0, 2), "corner")],
    "kitchen": [("kitchen", (1, 1), "kitchen"), ("kitchen_tall", (0, 2), "wall"), ("table", (1, 1), "table"),
                ("shelf", (0, 1), "wall"), ("dresser", (0, 1), "wall"), ("plant", (0, 2), "corner")],
    "office": [("rug", (0, 1), "rug"), ("desk", (1, 3), "desk"), ("shelf", (2, 4), "wall"),
               ("dresser", (0, 2), "wall"), ("table", (0, 1), "table"), ("armchair", (0, 1), "free"),
               ("plant", (1, 2), "corner"), ("lamp", (0, 1), "corner")],
}
#: What fills a room after its program: (kind, placement).
FILL: list[tuple[str, str]] = [("shelf", "wall"), ("dresser", "wall"), ("plant", "corner"), ("plant", "free"),
                               ("armchair", "free"), ("chair", "wall"), ("wall_decor", "wall"), ("lamp", "corner"),
                               ("coffee_table", "free"), ("wardrobe", "wall")]
#: Tallest small object (m) put on a shelf inside a piece (bookcases: the shelf above is not modelled).
SHELF_GAP = 0.22
#: Kinds whose tops carry small objects.
SUPPORTS = ("table", "coffee_table", "desk", "dresser", "shelf", "kitchen_lower")


@dataclass
class _Wall:
    """One wall: from ``a`` to ``b`` (2,), the room on its left; openings and spans already used."""

    a: np.ndarray
    b: np.ndarray
    exterior: bool  # on the bounding rectangle: openings may look outside
    s_offset: float  # perimeter coordinate of ``a`` (textures continue around corners)
    openings: list[tuple[float, float, float, float, str]] = field(default_factory=list)  # s0, s1, z0, z1, kind
    used: list[tuple[float, float, float, float]] = field(default_factory=list)  # s0, s1, z0, z1 of furniture

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.b - self.a))

    @property
    def along(self) -> np.ndarray:
        return (self.b - self.a) / self.length

    @property
    def inward(self) -> np.ndarray:
        u = self.along
        return np.array([-u[1], u[0]])

    def point(self, s: float, z: float, depth: float = 0.0) -> np.ndarray:
        """World point at ``s`` along the wall, height ``z``, ``depth`` into the room (negative: into the wall)."""
        xy = self.a + s * self.along + depth * self.inward
        return np.array([xy[0], xy[1], z])

    def free_span(self, s0: float, s1: float, z0: float, z1: float, gap: float = 0.05) -> bool:
        """Whether ``[s0, s1] × [z0, z1]`` keeps ``gap`` from the wall's ends, openings and furniture."""
        if s0 < gap or s1 > self.length - gap:
            return False
        boxes = [o[:4] for o in self.openings] + self.used
        return all(s1 + gap <= b0 or s0 - gap >= b1 or z1 <= c0 or z0 >= c1 for b0, b1, c0, c1 in boxes)


def _yaw_facing(direction_xy: np.ndarray) -> float:
    """Yaw that turns a model's front (−y in its frame) towards ``direction_xy``."""
    return math.atan2(float(direction_xy[0]), float(-direction_xy[1]))


class _Builder:
    """Mutable state of one generation."""

    def __init__(self, rng: np.random.Generator, index, max_texture_side: int) -> None:
        self.rng = rng
        self.index = index
        self.max_texture_side = max_texture_side
        self.parts: list[MeshPart] = []
        self.materials: list[SurfaceMaterial] = []
        self._material_ids: dict[SurfaceMaterial, int] = {}
        self.textures: list[np.ndarray] = []
        self._texture_ids: dict[str, int] = {}
        self.credits: list[AssetCredit] = []
        self._credited: set[tuple[str, str]] = set()
        self.objects: list[dict] = []
        self.lights: list[PointLight] = []
        self.light_hosts: list[int] = []  # per light: the object id of its lamp, 0 = none
        self.targets: list[np.ndarray] = []
        self._models: dict[str, object] = {}
        #: object id -> (model, centre (2,), base z, yaw, kind) of every placed model
        self.placements: dict[int, tuple] = {}

    # assets -------------------------------------------------------------------------------------------------
    def credit(self, asset) -> None:
        c = assets_mod.credit(asset)
        if (c.kind, c.source) not in self._credited:
            self._credited.add((c.kind, c.source))
            self.credits.append(c)

    def texture(self, asset) -> int:
        """Slot of an index texture or photo (loaded once)."""
        if asset.key not in self._texture_ids:
            self._texture_ids[asset.key] = len(self.textures)
            self.textures.append(assets_mod.load_texture(asset, max_side=self.max_texture_side))
            self.credit(asset)
        return self._texture_ids[asset.key]

    def image_texture(self, key: str, image: np.ndarray) -> int:
        if key not in self._texture_ids:
            self._texture_ids[key] = len(self.textures)
            self.textures.append(np.ascontiguousarray(image))
        return self._texture_ids[key]

    def material(self, color, texture: int = -1, emissive: bool = False) -> int:
        m = SurfaceMaterial(tuple(float(np.clip(c, 0.0, 1.0)) for c in color), int(texture), bool(emissive))
        if m not in self._material_ids:
            self._material_ids[m] = len(self.materials)
            self.materials.append(m)
        return self._material_ids[m]

    def model(self, model):
        if model.key not in self._models:
            self._models[model.key] = assets_mod.load_model(model)
        return self._models[model.key]

    # meshes -------------------------------------------------------------------------------------------------
    def add_quad(self, corner, edge_u, edge_v, material: int, *, tile=None, uv_offset=(0.0, 0.0),
                 object_id: int = 0) -> None:
        """The rectangle ``corner + a·edge_u + b·edge_v`` (a, b ∈ [0, 1]); UVs as :func:`meshes.quad_part` gives
        them (one texture over it, or metric with ``tile`` metres per repeat, ``u`` along ``edge_u``)."""
        c, u, v = (np.asarray(x, dtype=np.float64) for x in (corner, edge_u, edge_v))
        self.parts.append(quad_part(np.stack([c, c + u, c + u + v, c + v]), material, tile_size=tile,
                                    uv_offset=uv_offset, object_id=object_id))

    def add_light(self, light: PointLight, host: int = 0) -> None:
        self.lights.append(light)
        self.light_hosts.append(int(host))

    def add_model(self, model, center_xy: np.ndarray, z: float, yaw: float, kind: str, scale: float = 1.0) -> int:
        """Place ``model`` (its frame: footprint centred at the origin, base at z = 0, front −y) at ``center_xy``,
        base height ``z``, turned by ``yaw``, ``scale`` times its catalog size; returns the new object id."""
        loaded = self.model(model)
        object_id = len(self.objects) + 1
        rot = rotation_z(yaw)
        t = np.array([center_xy[0], center_xy[1], z])
        for k, part in enumerate(loaded.parts):
            if part.opacity < 0.5:  # glass: see-through, as for a depth sensor
                continue
            tex = -1
            if part.texture is not None:
                tex = self.image_texture(f"{model.key}#{k}", part.texture)
            # nothing is perfectly black (gloss-black paint still reflects a little)
            mat = self.material(np.maximum(part.color, 0.03), tex, part.emissive)
            v = ((part.vertices if scale == 1.0 else part.vertices * scale) @ rot.T + t).astype(np.float32)
            n = None if part.normals is None else (part.normals @ rot.T).astype(np.float32)
            uv = part.uv if tex >= 0 else None
            self.parts.append(MeshPart(v, part.triangles.astype(np.int32), uv, n, mat, object_id))
        self.objects.append({"name": model.name, "kind": kind, "key": model.key})
        self.placements[object_id] = (model, np.asarray(center_xy, float).copy(), float(z), float(yaw), kind)
        self.credit(model)
        # worth looking at: its middle, and its top where things stand on it (counted twice: people scanning a
        # room look at furniture more than at bare walls)
        self.targets.append(np.array([center_xy[0], center_xy[1], z + 0.5 * model.height]))
        if model.drop_on_top is not None and kind not in ("small", "door", "window"):
            self.targets += [np.array([center_xy[0], center_xy[1], z + model.drop_on_top])] * 2
        return object_id


class _Plan:
    """Floor plan: polygon, walls, occupancy grid and the reserved areas (door swings)."""

    def __init__(self, rng: np.random.Generator) -> None:
        lx, ly = (float(rng.uniform(*SIDE_RANGE)) for _ in range(2))
        self.size = (lx, ly)
        if rng.uniform() < L_SHAPE_P and min(lx, ly) >= 4.0:
            a, b = float(rng.uniform(0.3, 0.5) * lx), float(rng.uniform(0.3, 0.5) * ly)
            self.polygon = np.array([(0, 0), (lx, 0), (lx, ly - b), (lx - a, ly - b), (lx - a, ly), (0, ly)], float)
            self.floor_rects = [(0.0, 0.0, lx, ly - b), (0.0, ly - b, lx - a, ly)]
        else:
            self.polygon = np.array([(0, 0), (lx, 0), (lx, ly), (0, ly)], float)
            self.floor_rects = [(0.0, 0.0, lx, ly)]
        self.walls: list[_Wall] = []
        s = 0.0
        n = len(self.polygon)
        for i in range(n):
            a, b = self.polygon[i], self.polygon[(i + 1) % n]
            mid = 0.5 * (a + b)
            exterior = bool(min(mid[0], lx - mid[0], mid[1], ly - mid[1]) < 1e-9)
            self.walls.append(_Wall(a, b, exterior, s))
            s += float(np.linalg.norm(b - a))
        self.nx, self.ny = int(math.ceil(lx / CELL)), int(math.ceil(ly / CELL))
        self.inside = self.mask(self.polygon, margin=0.0)
        self.occupied = 1 - self.inside  # furniture footprints and everything outside the plan
        self.reserved = np.zeros_like(self.occupied)  # kept free of furniture, open to the camera

    @property
    def area(self) -> float:
        return float(sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in self.floor_rects))

    def mask(self, polygon_xy: np.ndarray, margin: float = 0.03) -> np.ndarray:
        out = np.zeros((self.ny, self.nx), dtype=np.uint8)
        pts = np.round((np.asarray(polygon_xy) / CELL - 0.5) * 16).astype(np.int32)
        cv2.fillPoly(out, [pts], 1, lineType=cv2.LINE_8, shift=4)
        if margin > 0:
            k = 2 * int(math.ceil(margin / CELL)) + 1
            out = cv2.dilate(out, np.ones((k, k), np.uint8))
        return out

    def enough_free(self, occupied: np.ndarray) -> bool:
        """Whether ``occupied`` leaves a connected region of :data:`FREE_CLEARANCE` big enough for the camera."""
        largest = largest_free_area(occupied, CELL, FREE_CLEARANCE)
        return largest > 0 and largest >= min(max(1.5, 0.2 * self.area), 0.35 * self.area)

    def try_occupy(self, corners_42: np.ndarray, *, keep_free: bool = True) -> bool:
        """Occupy the footprint unless it collides, leaves the plan or closes the camera's free space."""
        m = self.mask(corners_42, margin=0.02)
        if (m & (self.occupied | self.reserved)).any():
            return False
        candidate = self.occupied | m
        if keep_free and not self.enough_free(candidate):
            return False
        self.occupied = candidate
        return True


def _pick(rng: np.random.Generator, models: list, *, max_height: float | None = None,
          max_footprint: float | None = None):
    ok = [m for m in models if (max_height is None or m.height <= max_height)
          and (max_footprint is None or max(m.width, m.depth) <= max_footprint)]
    return ok[int(rng.integers(len(ok)))] if ok else None


def _architecture(b: _Builder, plan: _Plan, height: float) -> None:
    """Floor, ceiling, walls with openings and reveals, corridors behind doors, the outside box and the lights
    from windows."""
    rng = b.rng
    floors = [t for t in b.index.textures if t.category == "floor" and t.name.lower() not in
              ("grass", "pebbles", "paving stone")]
    walls = [t for t in b.index.textures if t.category == "wall" and t.name.lower() != "box tree"]
    grounds = [t for t in b.index.textures if t.name.lower() in ("grass", "paving stone", "pebbles")]
    skies = [t for t in b.index.textures if t.category == "sky"]

    def tiled(assets_list, p_plain: float, plain_range):
        """(material, tile width, tile height): a catalog texture at its metric size, or plain paint."""
        if assets_list and rng.uniform() >= p_plain:
            t = assets_list[int(rng.integers(len(assets_list)))]
            tint = np.clip(1.0 + rng.uniform(-0.08, 0.08, 3), 0.0, 1.0) * rng.uniform(0.8, 1.0)
            return b.material(tint, b.texture(t)), t.width, t.height
        base = rng.uniform(*plain_range)
        color = np.clip(base * (1.0 + rng.uniform(-0.12, 0.12, 3)), 0.0, 1.0)
        return b.material(color), 1.0, 1.0

    floor_mat, fw, fh = tiled(floors, 0.1, (0.3, 0.6))
    ceil_mat, cw, ch = tiled([], 1.0, (0.75, 0.92))
    wall_mat, ww, wh = tiled(walls, 0.55, (0.55, 0.9))
    for x0, y0, x1, y1 in plan.floor_rects:
        b.add_quad((x0, y0, 0.0), (x1 - x0, 0, 0), (0, y1 - y0, 0), floor_mat, tile=(fw, fh),
                   uv_offset=(x0 / fw, y0 / fh))
        b.add_quad((x0, y0, height), (x1 - x0, 0, 0), (0, y1 - y0, 0), ceil_mat, tile=(cw, ch),
                   uv_offset=(x0 / cw, y0 / ch))

    thickness = float(rng.uniform(*WALL_THICKNESS))
    _openings(b, plan, height, thickness)
    for wall in plan.walls:
        _wall_mesh(b, wall, height, thickness, wall_mat, ww, wh)

    # outside: photos on the four sides, ground, sky; all emissive (daylight)
    photos = list(b.index.photos)
    margin = float(rng.uniform(4.0, 10.0))
    lx, ly = plan.size
    lo = np.array([-margin, -margin])
    hi = np.array([lx + margin, ly + margin])
    top = height + float(rng.uniform(3.0, 6.0))
    gain = float(rng.uniform(0.45, 0.8))  # daylight outside, seen through windows (the exposure is the room's)
    corners = [np.array([lo[0], lo[1]]), np.array([hi[0], lo[1]]), np.array([hi[0], hi[1]]), np.array([lo[0], hi[1]])]
    for i in range(4):
        a, c = corners[i], corners[(i + 1) % 4]
        if photos:
            mat = b.material((gain, gain, gain), b.texture(photos[int(rng.integers(len(photos)))]), emissive=True)
        else:
            mat = b.material(rng.uniform(0.4, 0.9, 3), emissive=True)
        b.add_quad((a[0], a[1], -0.05), (c[0] - a[0], c[1] - a[1], 0.0), (0, 0, top + 0.05), mat)
    g_mat, gw, gh = tiled(grounds, 0.0, (0.3, 0.5))
    g_mat = b.material(b.materials[g_mat].color, b.materials[g_mat].texture, emissive=True)
    b.add_quad((lo[0], lo[1], -0.05), (hi[0] - lo[0], 0, 0), (0, hi[1] - lo[1], 0), g_mat, tile=(gw, gh))
    if skies:
        s_mat = b.material((gain, gain, gain), b.texture(skies[int(rng.integers(len(skies)))]), emissive=True)
    else:
        s_mat = b.material((0.6 * gain, 0.75 * gain, 0.95 * gain), emissive=True)
    # sky images have no physical size: three repeats across the box
    b.add_quad((lo[0], lo[1], top), (hi[0] - lo[0], 0, 0), (0, hi[1] - lo[1], 0), s_mat,
               tile=((hi[0] - lo[0]) / 3.0, (hi[1] - lo[1]) / 3.0))


def _rectangular(model) -> bool:
    """Doors and windows whose hole is their bounding rectangle (the wall is cut by rectangles only)."""
    name = model.name.lower()
    return not any(word in name for word in ("arched", "round", "triangle", "open door"))


def _openings(b: _Builder, plan: _Plan, height: float, thickness: float) -> None:
    """Doors (1–2) and windows (0–3) on exterior walls: the models set into the wall, reserved door swings,
    corridors behind doors, window lights."""
    rng = b.rng
    doors = [m for m in b.index.by_kind("door") if _rectangular(m) and 0.6 <= m.width <= 1.8
             and 1.9 <= m.height <= min(2.3, height - 0.1)]
    windows = [m for m in b.index.by_kind("window") if _rectangular(m) and 0.4 <= m.width <= 2.5
               and m.height <= height - 0.3]
    exterior = [w for w in plan.walls if w.exterior and w.length >= 1.4]
    plan_wall = lambda: exterior[int(rng.choice(len(exterior), p=np.array([w.length for w in exterior]) /
                                                 sum(w.length for w in exterior)))]
    n_doors = 1 if rng.uniform() < 0.75 else 2
    n_windows = int(rng.integers(0, 4)) if rng.uniform() < 0.9 else 0
    for kind, count, candidates in (("door", n_doors, doors), ("window", n_windows, windows)):
        for _ in range(count):
            for _attempt in range(20):
                if not candidates or not exterior:
                    break
                model = candidates[int(rng.integers(len(candidates)))]
                wall = plan_wall()
                z0 = 0.0 if kind == "door" else (model.elevation if model.elevation > 0.3 else
                                                 float(rng.uniform(0.8, 1.0)))
                z0 = min(z0, height - 0.15 - model.height)
                if z0 < 0:
                    continue
                s0 = float(rng.uniform(0.15, wall.length - model.width - 0.15)) if wall.length > model.width + 0.3 \
                    else -1.0
                if s0 < 0 or not wall.free_span(s0, s0 + model.width, 0.0, height, gap=0.25):
                    continue
                _set_opening(b, plan, wall, model, kind, s0, z0, height, thickness)
                break


def _set_opening(b: _Builder, plan: _Plan, wall: _Wall, model, kind: str, s0: float, z0: float, height: float,
                 thickness: float) -> None:
    rng = b.rng
    s1, z1 = s0 + model.width, z0 + model.height
    wall.openings.append((s0, s1, z0, z1, kind))
    # the model's own wall (``wall_y_range`` in its frame, front −y towards the room) meets the wall's inner face
    centre = wall.point(0.5 * (s0 + s1), 0.0, model.wall_y_range[0])
    b.add_model(model, centre[:2], z0, _yaw_facing(wall.inward), kind)
    b.targets.append(wall.point(0.5 * (s0 + s1), 0.5 * (z0 + z1), 0.0))
    if kind == "door":
        swing = [wall.point(s0 - 0.1, 0, 0)[:2], wall.point(s1 + 0.1, 0, 0)[:2], wall.point(s1 + 0.1, 0, 1.0)[:2],
                 wall.point(s0 - 0.1, 0, 1.0)[:2]]
        plan.reserved |= plan.mask(np.array(swing), margin=0.0)
        _corridor(b, wall, s0, s1, z1, thickness)
    else:
        tint = np.clip(np.array([0.92, 0.97, 1.05]) + rng.uniform(-0.04, 0.04, 3), 0.0, None)
        p = wall.point(0.5 * (s0 + s1), 0.5 * (z0 + z1), 0.4)
        b.add_light(PointLight(tuple(float(v) for v in p), float(rng.uniform(0.5, 1.1) * model.width),
                               tuple(float(v) for v in tint), float(rng.uniform(2.0, 3.5))))


def _corridor(b: _Builder, wall: _Wall, s0: float, s1: float, z1: float, thickness: float) -> None:
    """A short dim corridor behind a door: floor, ceiling, two sides and an end wall."""
    rng = b.rng
    depth = float(rng.uniform(1.0, 2.0))
    colour = rng.uniform(0.35, 0.7) * (1.0 + rng.uniform(-0.1, 0.1, 3))
    mat = b.material(colour)
    floor = b.material(rng.uniform(0.2, 0.45) * (1.0 + rng.uniform(-0.1, 0.1, 3)))
    width = s1 - s0 + 1.0
    top = z1 + 0.3
    o = wall.point(s0 - 0.5, 0.0, -thickness)  # corner on the far side of the wall
    u = np.append(wall.along, 0.0) * width
    d = np.append(-wall.inward, 0.0) * depth
    up = np.array([0.0, 0.0, top])
    b.add_quad(o, u, d, floor)
    b.add_quad(o + up, u, d, mat)
    b.add_quad(o, d, up, mat)
    b.add_quad(o + u, d, up, mat)
    b.add_quad(o + d, u, up, mat)


def _wall_mesh(b: _Builder, wall: _Wall, height: float, thickness: float, mat: int, tile_w: float,
               tile_h: float) -> None:
    """The wall as rectangles around its openings, plus the reveals (jambs, sill, head) of each opening."""
    cuts = sorted({0.0, wall.length, *[o[0] for o in wall.openings], *[o[1] for o in wall.openings]})
    u3 = np.append(wall.along, 0.0)
    for s_a, s_c in zip(cuts[:-1], cuts[1:]):
        mid = 0.5 * (s_a + s_c)
        gap = next(((o[2], o[3]) for o in wall.openings if o[0] <= mid <= o[1]), None)
        spans = [(0.0, height)] if gap is None else [(0.0, gap[0]), (gap[1], height)]
        for z_a, z_c in spans:
            if z_c - z_a < 1e-6:
                continue
            b.add_quad(wall.point(s_a, z_a), u3 * (s_c - s_a), (0, 0, z_c - z_a), mat, tile=(tile_w, tile_h),
                       uv_offset=((wall.s_offset + s_a) / tile_w, z_a / tile_h))
    out = np.append(-wall.inward, 0.0) * thickness
    for s0, s1, z0, z1, _ in wall.openings:
        for s in (s0, s1):
            b.add_quad(wall.point(s, z0), out, (0, 0, z1 - z0), mat)
        for z in ((z0,) if z0 > 0 else ()) + (z1,):
            b.add_quad(wall.point(s0, z), u3 * (s1 - s0), out, mat)


# ---------------------------------------------------------------------------------------------------------------
# furniture


def _against_wall(b: _Builder, plan: _Plan, model, kind: str, *, corner: bool = False, z: float | None = None,
                  wall: _Wall | None = None, s0: float | None = None, keep_free: bool = True) -> int | None:
    """Try to put ``model`` with its back against a wall, facing the room; returns its object id or None."""
    rng = b.rng
    z = model.elevation if z is None else z
    for _ in range(1 if wall is not None else 12):
        w = wall if wall is not None else plan.walls[int(rng.integers(len(plan.walls)))]
        if w.length < model.width + 0.1:
            continue
        if s0 is not None:
            s = s0
        elif corner:
            s = 0.02 if rng.uniform() < 0.5 else w.length - model.width - 0.02
        else:
            s = float(rng.uniform(0.02, w.length - model.width - 0.02))
        if not w.free_span(s, s + model.width, z, z + model.height, gap=0.01):
            continue
        centre = w.a + (s + 0.5 * model.width) * w.along + (0.5 * model.depth + 0.01) * w.inward
        yaw = _yaw_facing(w.inward)
        corners = rect_xy(centre[0], centre[1], 0.5 * model.width, 0.5 * model.depth, yaw)
        if z >= 1.2:  # wall-mounted high up (upper cabinets, frames): no footprint on the floor
            ok = not (plan.mask(corners, margin=0.0) & (1 - plan.inside)).any()
        else:
            ok = plan.try_occupy(corners, keep_free=keep_free)
        if not ok:
            continue
        w.used.append((s, s + model.width, z, z + model.height))
        return b.add_model(model, centre, z, yaw, kind)
    return None


def _free_standing(b: _Builder, plan: _Plan, model, kind: str, *, axis_p: float = 0.6) -> tuple | None:
    """Try to put ``model`` anywhere on the floor; returns ``(object id, centre, yaw)`` or None."""
    rng = b.rng
    lx, ly = plan.size
    for _ in range(25):
        centre = np.array([rng.uniform(0.3, lx - 0.3), rng.uniform(0.3, ly - 0.3)])
        yaw = float(rng.integers(4)) * math.pi / 2 if rng.uniform() < axis_p else float(rng.uniform(-math.pi, math.pi))
        yaw += float(rng.normal(0.0, 0.05))
        corners = rect_xy(centre[0], centre[1], 0.5 * model.width, 0.5 * model.depth, yaw)
        if plan.try_occupy(corners):
            return b.add_model(model, centre, model.elevation, yaw, kind), centre, yaw
    return None


def _table_with_chairs(b: _Builder, plan: _Plan, table, chairs: list, kind: str = "table") -> list[int]:
    """A table with chairs on its sides, each facing the table (chairs may tuck under the table top)."""
    rng = b.rng
    placed = _free_standing(b, plan, table, kind, axis_p=0.8)
    if placed is None:
        return []
    ids = [placed[0]]
    _, centre, yaw = placed
    chair = _pick(rng, chairs, max_footprint=0.7)
    if chair is None:
        return ids
    rot = rotation_z(yaw)[:2, :2]
    seats = []
    for side, half, other in ((1, table.depth, table.width), (-1, table.depth, table.width),
                              (2, table.width, table.depth), (-2, table.width, table.depth)):
        n_side = max(1, int(other // max(chair.width + 0.1, 0.5)))
        for k in range(n_side):
            along = (k + 0.5) / n_side * other - 0.5 * other
            dist = 0.5 * half + 0.5 * chair.depth - 0.15
            local = np.array([along, side / abs(side) * dist]) if abs(side) == 1 else \
                np.array([side / abs(side) * dist, along])
            seats.append(local)
    order = rng.permutation(len(seats))
    n_chairs = int(rng.integers(2, max(3, len(seats) + 1)))
    table_mask = plan.mask(rect_xy(centre[0], centre[1], 0.5 * table.width, 0.5 * table.depth, yaw), margin=0.02)
    for j in order[:n_chairs]:
        pos = centre + rot @ seats[j]
        facing = centre - pos
        chair_yaw = _yaw_facing(facing / (np.linalg.norm(facing) + 1e-9)) + float(rng.normal(0.0, 0.15))
        oid = _tucked_chair(b, plan, chair, pos, chair_yaw, table_mask)
        if oid is not None:
            ids.append(oid)
    return ids


def _tucked_chair(b: _Builder, plan: _Plan, chair, pos: np.ndarray, yaw: float, host_mask: np.ndarray) -> int | None:
    """Place ``chair`` at ``pos`` turned by ``yaw`` unless it collides with anything but its table or desk
    (``host_mask``: it may tuck under it), a reserved area, or closes the camera's free space; its object id."""
    m = plan.mask(rect_xy(pos[0], pos[1], 0.5 * chair.width, 0.5 * chair.depth, yaw), margin=0.0)
    if (m & plan.occupied & (1 - host_mask)).any() or (m & plan.reserved).any() or \
            not plan.enough_free(plan.occupied | m):
        return None
    plan.occupied = plan.occupied | m
    return b.add_model(chair, pos, chair.elevation, yaw, "chair")


def _kitchen_run(b: _Builder, plan: _Plan, height: float) -> list[int]:
    """Lower kitchen units side by side along one wall, upper cabinets above some of them."""
    rng = b.rng
    lowers = [m for m in b.index.by_kind("kitchen_lower") if m.height <= 1.1 and m.width <= 1.3]
    uppers = [m for m in b.index.by_kind("kitchen_upper") if m.depth <= 0.5]
    if not lowers:
        return []
    ids: list[int] = []
    for _ in range(6):
        wall = max(plan.walls, key=lambda w: w.length + rng.uniform(0, 2))
        s = float(rng.uniform(0.02, 0.6))
        placed = 0
        while s < wall.length - 0.3 and placed < 7:
            unit = lowers[int(rng.integers(len(lowers)))]
            oid = _against_wall(b, plan, unit, "kitchen_lower", wall=wall, s0=s)
            if oid is None:
                s += 0.3
                continue
            ids.append(oid)
            if uppers and rng.uniform() < 0.6:
                up = uppers[int(rng.integers(len(uppers)))]
                z = max(up.elevation, 1.4) if up.elevation > 1.0 else 1.45
                if z + up.height <= height - 0.05 and up.width <= unit.width + 0.05:
                    _against_wall(b, plan, up, "kitchen_upper", wall=wall, s0=s, z=z)
            s += unit.width + 0.002
            placed += 1
        if ids:
            break
    return ids


def _small_objects(b: _Builder, supports: list[tuple[object, np.ndarray, float, float, str]], budget: int) -> None:
    """Put up to ``budget`` small objects on ``supports`` (model, centre, base z, yaw, kind), resting at the
    support's ``dropOnTopElevation``: on its top, or on the shelf at that height inside it (then only items lower
    than :data:`SHELF_GAP` fit); each item turned at random and kept inside the support's footprint. Desks and
    dressers sometimes get a table lamp first."""
    rng = b.rng
    smalls = [m for m in b.index.by_kind("small") if max(m.width, m.depth) <= 0.5 and m.height <= 0.45]
    lamps = [m for m in b.index.by_kind("table_lamp") if max(m.width, m.depth) <= 0.5 and m.height <= 0.8]
    if not smalls:
        return
    for model, centre, z, yaw, kind in supports:
        if budget <= 0:
            break
        top = model.drop_on_top
        if top is None or top <= 0.05:
            continue
        inside = top < model.height - 0.05  # a shelf inside the piece, not its top
        placed: list[tuple[np.ndarray, float]] = []
        for k in range(int(rng.integers(1, 5))):
            lamp = k == 0 and not inside and lamps and kind in ("desk", "dresser") and rng.uniform() < 0.35
            item = lamps[int(rng.integers(len(lamps)))] if lamp else smalls[int(rng.integers(len(smalls)))]
            local = free_spot(model, item, 1.0, inside, placed, rng)
            if local is None:
                continue
            pos = centre + rotation_z(yaw)[:2, :2] @ local
            b.add_model(item, pos, z + top, yaw + float(rng.uniform(-math.pi, math.pi)),
                        "table_lamp" if lamp else "small")
            budget -= 1


def _pictures(b: _Builder, plan: _Plan, height: float, count: int) -> None:
    """Framed photos on free wall spans."""
    rng = b.rng
    photos = list(b.index.photos)
    if not photos:
        return
    frame = b.material(rng.uniform(0.05, 0.5) * (1.0 + rng.uniform(-0.1, 0.1, 3)))
    for _ in range(count):
        for _attempt in range(10):
            photo = photos[int(rng.integers(len(photos)))]
            slot = b.texture(photo)
            h_img, w_img = b.textures[slot].shape[:2]
            width = float(rng.uniform(0.3, 1.1))
            pic_h = width * h_img / w_img
            wall = plan.walls[int(rng.integers(len(plan.walls)))]
            if wall.length < width + 0.4:
                continue
            s = float(rng.uniform(0.2, wall.length - width - 0.2))
            zc = float(rng.uniform(1.3, 1.7))
            z0, z1 = zc - 0.5 * pic_h, zc + 0.5 * pic_h
            if z0 < 0.9 or z1 > height - 0.15 or not wall.free_span(s, s + width, 0.0, height, gap=0.1):
                continue
            wall.used.append((s, s + width, z0, z1))
            u3 = np.append(wall.along, 0.0)
            b.add_quad(wall.point(s, z0, 0.01), u3 * width, (0, 0, pic_h), frame, object_id=len(b.objects) + 1)
            border = 0.04 * width
            b.add_quad(wall.point(s + border, z0 + border, 0.02), u3 * (width - 2 * border),
                       (0, 0, pic_h - 2 * border), b.material((1.0, 1.0, 1.0), slot), object_id=len(b.objects) + 1)
            b.objects.append({"name": f"picture ({photo.name})", "kind": "picture", "key": photo.key})
            b.targets.append(wall.point(s + 0.5 * width, zc, 0.0))
            break


def _ceiling_lamps(b: _Builder, plan: _Plan, height: float) -> None:
    rng = b.rng
    lamps = [m for m in b.index.by_kind("ceiling_lamp") if height - m.height >= LAMP_LOWEST and m.width <= 1.2]
    n = 1 if plan.area < 20 else 2
    for i in range(n):
        x0, y0, x1, y1 = plan.floor_rects[i % len(plan.floor_rects)]
        pos = np.array([rng.uniform(0.35, 0.65) * (x1 - x0) + x0, rng.uniform(0.35, 0.65) * (y1 - y0) + y0])
        z_light, host = height - 0.3, 0
        if lamps:
            lamp = lamps[int(rng.integers(len(lamps)))]
            yaw = float(rng.uniform(-math.pi, math.pi))
            host = b.add_model(lamp, pos, height - lamp.height, yaw, "ceiling_lamp")
            z_light = height - lamp.height - 0.05
            if lamp.light_sources:  # the catalog's bulb, in the lamp's frame
                bulb = rotation_z(yaw) @ np.asarray(lamp.light_sources[0].position)
                pos, z_light = pos + bulb[:2], float(height - lamp.height + bulb[2])
        warm = np.array([1.0, 0.95, 0.85]) + rng.uniform(-0.04, 0.04, 3)
        b.add_light(PointLight((float(pos[0]), float(pos[1]), float(z_light)), float(rng.uniform(0.9, 1.5) / n),
                               tuple(float(v) for v in warm), float(rng.uniform(2.0, 3.5))), host)


def _place(b: _Builder, plan: _Plan, height: float, kind: str, how: str, chairs: list) -> int:
    """Place one piece of ``kind`` the ``how`` way (see :data:`PROGRAMS`); returns how many objects it added."""
    rng = b.rng
    if how == "kitchen":
        return len(_kitchen_run(b, plan, height))
    models = b.index.by_kind(kind)
    model = _pick(rng, models, max_height=height - 0.1, max_footprint=min(plan.size) - 0.8)
    if model is None:
        return 0
    if how == "rug":
        return int(_free_standing_flat(b, plan, model))
    if how == "desk":
        oid = _against_wall(b, plan, model, kind)
        if oid is None:
            return 0
        return 1 + _chair_at_desk(b, plan, model, _pick(rng, chairs, max_footprint=0.7))
    if how == "table":
        return len(_table_with_chairs(b, plan, model, chairs))
    if how in ("wall", "corner"):
        return int(_against_wall(b, plan, model, kind, corner=how == "corner") is not None)
    return int(_free_standing(b, plan, model, kind) is not None)


def _furnish(b: _Builder, plan: _Plan, height: float, n_objects: int | None) -> str:
    """The room type's program, then pieces of :data:`FILL` until the budget or the free floor runs out, then
    small objects on the supports; returns the room type."""
    rng = b.rng
    room_type = list(PROGRAMS)[int(rng.integers(len(PROGRAMS)))]
    budget = n_objects if n_objects is not None else int(np.clip(round(plan.area * rng.uniform(0.6, 1.1)), 8, 40))
    chairs = b.index.by_kind("chair")
    placed = 0
    for kind, (lo, hi), how in PROGRAMS[room_type]:
        for _ in range(int(rng.integers(lo, hi + 1))):
            if placed < budget:
                placed += _place(b, plan, height, kind, how, chairs)
    failures = 0
    while placed < budget and failures < 12:
        kind, how = FILL[int(rng.integers(len(FILL)))]
        added = _place(b, plan, height, kind, how, chairs)
        placed += added
        failures += added == 0
    supports = [p for p in b.placements.values() if p[4] in SUPPORTS]
    _small_objects(b, supports, int(rng.integers(8, 26)) if n_objects is None else max(n_objects // 2, 0))
    return room_type


def _free_standing_flat(b: _Builder, plan: _Plan, model) -> bool:
    """A rug: on the floor anywhere inside the plan, no footprint (furniture may stand on it)."""
    rng = b.rng
    lx, ly = plan.size
    for _ in range(20):
        centre = np.array([rng.uniform(0.5, lx - 0.5), rng.uniform(0.5, ly - 0.5)])
        yaw = float(rng.integers(4)) * math.pi / 2
        corners = rect_xy(centre[0], centre[1], 0.5 * model.width, 0.5 * model.depth, yaw)
        if not (plan.mask(corners, margin=0.05) & (1 - plan.inside)).any():
            b.add_model(model, centre, 0.002, yaw, "rug")
            return True
    return False


def _chair_at_desk(b: _Builder, plan: _Plan, desk, chair) -> int:
    """A chair in front of the desk just placed, facing it; returns 1 if it fits, else 0."""
    if chair is None:
        return 0
    _, centre, _, yaw, _ = b.placements[len(b.objects)]
    front = rotation_z(yaw)[:2, :2] @ np.array([0.0, -1.0])
    pos = centre + front * (0.5 * desk.depth + 0.5 * chair.depth - 0.2)
    chair_yaw = _yaw_facing(-front) + float(b.rng.normal(0.0, 0.2))
    desk_mask = plan.mask(rect_xy(centre[0], centre[1], 0.5 * desk.width, 0.5 * desk.depth, yaw), margin=0.02)
    return int(_tucked_chair(b, plan, chair, pos, chair_yaw, desk_mask) is not None)


def generate_rooms(rng: np.random.Generator, index=None, *, n_objects: int | None = None,
                   max_texture_side: int = 256, options=None) -> MeshWorld:
    """A random furnished room of the ``rooms`` world.

    Args:
        rng: random generator (all randomness of the scene comes from it).
        index: the :class:`~videomvs.synthetic.assets.AssetIndex` (default:
            :func:`~videomvs.synthetic.assets.load_index`).
        n_objects: furniture pieces to place (tables, chairs, beds …; small objects come on top), or None for a
            number that grows with the floor area (8–40).
        max_texture_side: longest side of the textures and photos, in texels.
        options: the world options of :class:`~videomvs.synthetic.roomopts.RoomOptions` (clutter, photographic
            surfaces, gloss, lighting; each with its own random stream), applied to the finished room; None = none.
    Returns:
        The :class:`~videomvs.synthetic.meshworld.MeshWorld`.
    Raises:
        AssetsMissing: the furniture packages are not installed.
    """
    index = assets_mod.load_index() if index is None else index
    b = _Builder(rng, index, max_texture_side)
    plan = _Plan(rng)
    height = float(rng.uniform(*HEIGHT_RANGE))
    _architecture(b, plan, height)
    _ceiling_lamps(b, plan, height)
    room_type = _furnish(b, plan, height, n_objects)
    _pictures(b, plan, height, int(rng.integers(0, 4)))
    _lamp_lights(b)
    ambient_level = float(rng.uniform(0.15, 0.35))
    ambient = tuple(float(ambient_level * v) for v in np.clip(1.0 + rng.uniform(-0.05, 0.05, 3), 0.0, None))

    # points worth looking at: objects (already in), walls, corners, the floor
    lx, ly = plan.size
    for _ in range(6):
        w = plan.walls[int(rng.integers(len(plan.walls)))]
        b.targets.append(w.point(float(rng.uniform(0.1, w.length - 0.1)), float(rng.uniform(0.3, height - 0.3)), 0.0))
    for p in plan.polygon:
        b.targets.append(np.array([p[0], p[1], float(rng.uniform(0.2, height - 0.2))]))
    for _ in range(4):
        x0, y0, x1, y1 = plan.floor_rects[int(rng.integers(len(plan.floor_rects)))]
        b.targets.append(np.array([rng.uniform(x0 + 0.3, x1 - 0.3), rng.uniform(y0 + 0.3, y1 - 0.3), 0.0]))
    if options is not None:
        ambient = options.apply(b, plan, height, ambient)
    free = FreeSpace(clearance_map(plan.occupied, CELL), CELL)
    return MeshWorld(b.parts, b.materials, b.textures, b.lights, ambient, free, np.array(b.targets, float),
                     np.array([0.0, 0.0, 0.0]), np.array([lx, ly, height]), b.credits, b.objects,
                     {"room_type": room_type, "shape": "L" if len(plan.polygon) == 6 else "rectangle",
                      "size_m": [lx, ly, height], "floor_polygon_m": plan.polygon.tolist(),
                      "n_furniture": sum(o["kind"] not in ("small", "picture", "door", "window") for o in b.objects),
                      "n_small": sum(o["kind"] == "small" for o in b.objects),
                      "n_triangles": int(sum(len(p.triangles_t3) for p in b.parts))}, b.light_hosts)


def _lamp_lights(b: _Builder) -> None:
    """Half of the floor and table lamps are switched on: a warm light just below their top."""
    rng = b.rng
    for oid, (model, centre, z, _yaw, kind) in list(b.placements.items()):
        if kind in ("lamp", "table_lamp") and rng.uniform() < 0.5:
            p = (float(centre[0]), float(centre[1]), float(z + 0.85 * model.height))
            b.add_light(PointLight(p, float(rng.uniform(0.2, 0.5)), (1.0, 0.9, 0.75), float(rng.uniform(1.0, 2.0))),
                        oid)
