"""Scene description (room, primitives, lights, textures) and the random indoor-room generator.

World frame: metres, **z up**, the floor is ``z = 0`` and the room is the box ``[0, Lx] × [0, Ly] × [0, Lz]``.
Primitives are plain frozen dataclasses of floats (the renderer in :mod:`videomvs.synthetic.render` ray-casts
them): boxes rotated about the vertical (``yaw``), spheres, vertical capped cylinders and two-sided rectangles
in any orientation (slanted planes, posters, rugs). Every surface has a :class:`Material`: a texture slot and
the metric size of one texel, so texture scale is physical.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Union

import cv2
import numpy as np

from videomvs.synthetic.textures import make_texture

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Material:
    """Texture of a surface: slot ``texture`` of :attr:`SceneGeometry.textures`, ``texel_size`` metres per texel."""

    texture: int
    texel_size: float


@dataclass(frozen=True)
class Room:
    """The room box ``[0, size]``, seen from inside.

    ``materials`` are, in order: floor (z=0), ceiling (z=Lz), walls x=0, x=Lx, y=0, y=Ly.
    """

    size: Vec3
    materials: tuple[Material, Material, Material, Material, Material, Material]


@dataclass(frozen=True)
class Box:
    """A box of half extents ``half_size`` centred at ``center``, rotated by ``yaw`` radians about world z."""

    center: Vec3
    half_size: Vec3
    yaw: float
    material: Material

    def corners(self) -> np.ndarray:
        """(8, 3) world corners."""
        local = _aabb_corners(np.zeros(3), np.asarray(self.half_size))
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return local @ rot.T + np.asarray(self.center)


@dataclass(frozen=True)
class Sphere:
    """A sphere."""

    center: Vec3
    radius: float
    material: Material

    def corners(self) -> np.ndarray:
        """(8, 3) corners of the bounding cube."""
        return _aabb_corners(np.asarray(self.center), np.full(3, self.radius))


@dataclass(frozen=True)
class Cylinder:
    """A capped cylinder with a vertical axis: ``|z − center_z| ≤ half_height``, radial distance ≤ ``radius``."""

    center: Vec3
    radius: float
    half_height: float
    material: Material

    def corners(self) -> np.ndarray:
        """(8, 3) corners of the bounding box."""
        return _aabb_corners(np.asarray(self.center), np.array([self.radius, self.radius, self.half_height]))


@dataclass(frozen=True)
class Quad:
    """A two-sided rectangle ``center + a·axis_u + b·axis_v`` with ``|a| ≤ half_u``, ``|b| ≤ half_v``.

    ``axis_u`` and ``axis_v`` are orthonormal; the normal is ``axis_u × axis_v``.
    """

    center: Vec3
    axis_u: Vec3
    axis_v: Vec3
    half_u: float
    half_v: float
    material: Material

    @property
    def normal(self) -> np.ndarray:
        """(3,) unit normal ``axis_u × axis_v``."""
        return np.cross(np.asarray(self.axis_u), np.asarray(self.axis_v))

    def corners(self) -> np.ndarray:
        """(8, 3): the 4 corners, each twice (a flat bounding box)."""
        c, u, v = np.asarray(self.center), np.asarray(self.axis_u), np.asarray(self.axis_v)
        four = np.stack([c + su * self.half_u * u + sv * self.half_v * v for su in (-1, 1) for sv in (-1, 1)])
        return np.concatenate([four, four])


Primitive = Union[Box, Sphere, Cylinder, Quad]


@dataclass(frozen=True)
class PointLight:
    """Isotropic light; irradiance ``intensity / (1 + (distance / falloff)²)``."""

    position: Vec3
    intensity: float
    color: Vec3 = (1.0, 1.0, 1.0)
    falloff: float = 2.5


@dataclass(frozen=True)
class DirectionalLight:
    """Distant light; ``direction`` is the unit vector from the surface **towards** the light."""

    direction: Vec3
    intensity: float
    color: Vec3 = (1.0, 1.0, 1.0)


Light = Union[PointLight, DirectionalLight]


@dataclass(frozen=True)
class AlbedoField:
    """Smooth world-space albedo modulation ``1 + Σ_j amplitude[j, c] · sin(wave[j] · p + phase[j])``.

    It breaks the periodicity of tiled textures over large surfaces; being a function of the world point it is
    the same from every view (Lambertian albedo).
    """

    wave: tuple[Vec3, ...] = ()
    phase: tuple[float, ...] = ()
    amplitude: tuple[Vec3, ...] = ()


@dataclass
class SceneGeometry:
    """Everything the renderer needs besides the camera: room, objects, lights, ambient light and textures."""

    room: Room
    objects: list[Primitive]
    lights: list[Light]
    ambient: Vec3
    textures: list[np.ndarray]  # each (T, T, 3) float32 RGB in [0, 1], all the same T
    albedo_field: AlbedoField = field(default_factory=AlbedoField)


@dataclass
class FreeSpace:
    """Horizontal clearance map of the room: distance (m) from each grid cell centre to the nearest wall or
    object footprint. Cell ``(iy, ix)`` has its centre at ``((ix + 0.5)·cell, (iy + 0.5)·cell)``."""

    clearance: np.ndarray  # (ny, nx) float32 metres
    cell: float

    def at(self, xy_n2: np.ndarray) -> np.ndarray:
        """Clearance (n,) at world points ``xy_n2`` (n, 2) (nearest cell; 0 outside the room)."""
        xy_n2 = np.atleast_2d(np.asarray(xy_n2, dtype=np.float64))
        ix = np.floor(xy_n2[:, 0] / self.cell).astype(np.int64)
        iy = np.floor(xy_n2[:, 1] / self.cell).astype(np.int64)
        ny, nx = self.clearance.shape
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        out = np.zeros(len(xy_n2), dtype=np.float32)
        out[inside] = self.clearance[iy[inside], ix[inside]]
        return out


@dataclass
class GeneratedScene:
    """Output of :func:`generate_scene`: geometry, free space for the camera, and points worth looking at."""

    geometry: SceneGeometry
    free_space: FreeSpace
    targets: np.ndarray  # (M, 3) world points (object centres, points on walls and floor)


def _aabb_corners(center: np.ndarray, half: np.ndarray) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    return center + signs * half


# --------------------------------------------------------------------------------------------------------------
# random generator

#: Room horizontal side range (m) and height range (m).
ROOM_SIDE_RANGE = (3.0, 8.0)
ROOM_HEIGHT_RANGE = (2.4, 3.2)
#: Camera clearance: the generator keeps a connected region of at least this clearance free of objects.
FREE_CLEARANCE = 0.6
_CELL = 0.05

_KINDS = ("box_wall", "box_free", "box_stack", "sphere", "cylinder", "quad_leaning", "quad_poster", "quad_rug",
          "quad_slanted")
_KIND_P = np.array([0.22, 0.12, 0.12, 0.12, 0.14, 0.07, 0.09, 0.04, 0.08])


def clearance_map(occupied: np.ndarray, cell: float) -> np.ndarray:
    """Distance (m) from each cell centre of an occupancy grid to the nearest occupied cell or the grid's border
    (the walls); 0 on occupied cells.

    Args:
        occupied: (ny, nx) uint8, 1 = occupied.
        cell: side of a cell in metres.
    Returns:
        (ny, nx) float32 metres, as :class:`FreeSpace` holds it.
    """
    free = np.pad(1 - occupied, 1)  # the padding (value 0) is the walls
    dist = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    return (np.maximum(dist - 0.5, 0.0) * cell).astype(np.float32)


def largest_free_area(occupied: np.ndarray, cell: float, clearance: float) -> float:
    """Area (m²) of the largest 4-connected region whose cells keep at least ``clearance`` (m) from everything
    occupied (see :func:`clearance_map`); 0 when there is none."""
    region = (clearance_map(occupied, cell) >= clearance).astype(np.uint8)
    n, _, stats, _ = cv2.connectedComponentsWithStats(region, connectivity=4)
    return 0.0 if n <= 1 else float(stats[1:, cv2.CC_STAT_AREA].max() * cell * cell)


class _Builder:
    """Mutable state of one generation: textures, occupancy grid, placed objects."""

    def __init__(self, rng: np.random.Generator, size: Vec3, texture_size: int) -> None:
        self.rng = rng
        self.size = size
        self.texture_size = texture_size
        self.textures: list[np.ndarray] = []
        self.nx = int(math.ceil(size[0] / _CELL))
        self.ny = int(math.ceil(size[1] / _CELL))
        self.occupied = np.zeros((self.ny, self.nx), dtype=np.uint8)
        self.objects: list[Primitive] = []
        self.stackable: list[Box] = []

    def material(self, weak_p: float, texel_range: tuple[float, float] = (0.004, 0.014)) -> Material:
        weak = bool(self.rng.uniform() < weak_p)
        self.textures.append(make_texture(self.rng, self.texture_size, weak=weak))
        return Material(len(self.textures) - 1, float(self.rng.uniform(*texel_range)))

    # occupancy --------------------------------------------------------------------------------------------
    def footprint_mask(self, polygon_xy: np.ndarray | None = None, circle: tuple[float, float, float] | None = None,
                       margin: float = 0.03) -> np.ndarray:
        mask = np.zeros_like(self.occupied)
        if polygon_xy is not None:
            pts = np.round((np.asarray(polygon_xy) / _CELL - 0.5) * 16).astype(np.int32)
            cv2.fillConvexPoly(mask, pts, 1, lineType=cv2.LINE_8, shift=4)
        if circle is not None:
            cx, cy, r = circle
            cv2.circle(mask, (int(round((cx / _CELL - 0.5) * 16)), int(round((cy / _CELL - 0.5) * 16))),
                       int(round(r / _CELL * 16)), 1, thickness=-1, shift=4)
        if margin > 0:
            k = 2 * int(math.ceil(margin / _CELL)) + 1
            mask = cv2.dilate(mask, np.ones((k, k), np.uint8))
        return mask

    def clearance(self, occupied: np.ndarray) -> np.ndarray:
        return clearance_map(occupied, _CELL)

    def enough_free(self, occupied: np.ndarray) -> bool:
        largest = largest_free_area(occupied, _CELL, FREE_CLEARANCE)
        area = self.size[0] * self.size[1]
        return largest > 0 and largest >= min(max(1.5, 0.2 * area), 0.5 * (self.size[0] - 1.2) * (self.size[1] - 1.2))

    def try_place(self, obj: Primitive, mask: np.ndarray | None) -> Primitive | None:
        """Add ``obj`` (giving it a texture) unless it leaves the room, its footprint collides with another one
        or it takes the camera's free space."""
        corners = obj.corners()
        if corners.min() < 0.0 or (corners > np.asarray(self.size)).any():
            return None
        if mask is not None:
            if (mask & self.occupied).any():
                return None
            candidate = self.occupied | mask
            if not self.enough_free(candidate):
                return None
            self.occupied = candidate
        assert isinstance(obj.material, _PendingMaterial)
        obj = dataclasses.replace(obj, material=self.material(obj.material.weak_p))
        self.objects.append(obj)
        return obj


def rect_xy(cx: float, cy: float, hx: float, hy: float, yaw: float) -> np.ndarray:
    """(4, 2) corners of the rectangle of half extents ``(hx, hy)`` centred at ``(cx, cy)``, turned by ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return local @ np.array([[c, s], [-s, c]]) + (cx, cy)


def _wall_frame(rng: np.random.Generator, size: Vec3) -> tuple[int, float, np.ndarray, np.ndarray, float]:
    """A random wall: (index 0..3 for x=0, x=Lx, y=0, y=Ly), its length, inward normal (2,), along axis (2,),
    yaw of a box whose local x runs along the wall."""
    wall = int(rng.integers(4))
    if wall == 0:
        return wall, size[1], np.array([1.0, 0.0]), np.array([0.0, 1.0]), math.pi / 2
    if wall == 1:
        return wall, size[1], np.array([-1.0, 0.0]), np.array([0.0, 1.0]), math.pi / 2
    if wall == 2:
        return wall, size[0], np.array([0.0, 1.0]), np.array([1.0, 0.0]), 0.0
    return wall, size[0], np.array([0.0, -1.0]), np.array([1.0, 0.0]), 0.0


def _wall_origin(wall: int, size: Vec3) -> np.ndarray:
    return np.array([[0.0, 0.0], [size[0], 0.0], [0.0, 0.0], [0.0, size[1]]][wall])


@dataclass(frozen=True)
class _PendingMaterial(Material):
    """Placeholder material of a proposed object: its texture is made only once the object is accepted."""

    weak_p: float = 0.0  # probability that the texture will be weak


def _pending(weak_p: float) -> Material:
    return _PendingMaterial(-1, 0.0, weak_p)


def _propose(b: _Builder, kind: str) -> tuple[Primitive, np.ndarray | None] | None:
    """One random object of ``kind`` (with a :func:`_pending` material) and its floor footprint mask (None = does
    not block the camera); None when the draw does not fit."""
    rng = b.rng
    if kind == "box_wall":
        return _propose_box_wall(b)
    if kind == "box_free":
        return _propose_box_free(b)
    if kind in ("box_stack", "sphere", "cylinder") and b.stackable and (kind == "box_stack" or rng.uniform() < 0.35):
        return _propose_stacked(b, kind)
    if kind == "box_stack":
        return None
    if kind in ("sphere", "cylinder"):
        return _propose_round(b, kind)
    if kind in ("quad_leaning", "quad_poster"):
        return _propose_wall_quad(b, kind)
    if kind == "quad_rug":
        return _propose_rug(b)
    return _propose_slanted(b)


def _propose_box_wall(b: _Builder) -> tuple[Primitive, np.ndarray | None] | None:
    """A box against a wall (cupboard, shelf), sometimes slightly turned."""
    rng = b.rng
    wall, length, inward, along, yaw = _wall_frame(rng, b.size)
    w, d, h = rng.uniform(0.4, 1.8), rng.uniform(0.3, 0.7), rng.uniform(0.4, 2.1)
    if w > length - 0.2:
        return None
    pos = _wall_origin(wall, b.size) + along * rng.uniform(w / 2 + 0.05, length - w / 2 - 0.05) \
        + inward * (d / 2 + rng.uniform(0.0, 0.06))
    if rng.uniform() < 0.2:
        yaw += rng.uniform(-0.17, 0.17)
    box = Box((pos[0], pos[1], h / 2), (w / 2, d / 2, h / 2), yaw, _pending(0.12))
    return box, b.footprint_mask(rect_xy(pos[0], pos[1], w / 2, d / 2, yaw))


def _propose_box_free(b: _Builder) -> tuple[Primitive, np.ndarray | None] | None:
    """A free-standing box on the floor (table, crate), often turned."""
    rng, (lx, ly, _) = b.rng, b.size
    w, d, h = rng.uniform(0.3, 1.2), rng.uniform(0.3, 1.0), rng.uniform(0.3, 1.1)
    yaw = rng.uniform(-math.pi, math.pi) if rng.uniform() < 0.6 else 0.0
    x, y = rng.uniform(0.3, lx - 0.3), rng.uniform(0.3, ly - 0.3)
    rect = rect_xy(x, y, w / 2, d / 2, yaw)
    if rect.min() < 0.02 or (rect[:, 0] > lx - 0.02).any() or (rect[:, 1] > ly - 0.02).any():
        return None
    box = Box((x, y, h / 2), (w / 2, d / 2, h / 2), yaw, _pending(0.12))
    return box, b.footprint_mask(rect)


def _propose_stacked(b: _Builder, kind: str) -> tuple[Primitive, np.ndarray | None] | None:
    """A small box, sphere or cylinder on top of a stackable box (it does not block the camera)."""
    rng = b.rng
    base = b.stackable[int(rng.integers(len(b.stackable)))]
    top = base.center[2] + base.half_size[2]
    room_h = min(base.half_size[0], base.half_size[1])
    # a point on the base's top face, away from its edges
    a, c = rng.uniform(-0.6, 0.6, size=2) * np.array(base.half_size[:2])
    cy_, sy_ = math.cos(base.yaw), math.sin(base.yaw)
    x, y = base.center[0] + cy_ * a - sy_ * c, base.center[1] + sy_ * a + cy_ * c
    if kind == "box_stack":
        hx, hy = rng.uniform(0.05, 0.25), rng.uniform(0.05, 0.25)
        hz = rng.uniform(0.03, 0.2)
        if max(hx, hy) > 1.2 * room_h:
            return None
        return Box((x, y, top + hz), (hx, hy, hz), base.yaw + rng.uniform(-0.6, 0.6), _pending(0.2)), None
    if kind == "sphere":
        r = rng.uniform(0.05, min(0.2, room_h))
        return Sphere((x, y, top + r), r, _pending(0.2)), None
    r, hz = rng.uniform(0.04, min(0.15, room_h)), rng.uniform(0.05, 0.25)
    return Cylinder((x, y, top + hz), r, hz, _pending(0.2)), None


def _propose_round(b: _Builder, kind: str) -> tuple[Primitive, np.ndarray | None]:
    """A sphere or a cylinder standing on the floor."""
    rng, (lx, ly, _) = b.rng, b.size
    if kind == "sphere":
        r = rng.uniform(0.08, 0.4)
        x, y = rng.uniform(r + 0.02, lx - r - 0.02), rng.uniform(r + 0.02, ly - r - 0.02)
        return Sphere((x, y, r), r, _pending(0.12)), b.footprint_mask(circle=(x, y, r))
    r, hz = rng.uniform(0.05, 0.35), rng.uniform(0.05, 0.65)
    x, y = rng.uniform(r + 0.02, lx - r - 0.02), rng.uniform(r + 0.02, ly - r - 0.02)
    return Cylinder((x, y, hz), r, hz, _pending(0.12)), b.footprint_mask(circle=(x, y, r))


def _propose_wall_quad(b: _Builder, kind: str) -> tuple[Primitive, np.ndarray | None] | None:
    """A poster on a wall, or a panel leaning against it."""
    rng, lz = b.rng, b.size[2]
    wall, length, inward, along, _ = _wall_frame(rng, b.size)
    w = rng.uniform(0.3, 1.2)
    if w > length - 0.2:
        return None
    base = _wall_origin(wall, b.size) + along * rng.uniform(w / 2 + 0.05, length - w / 2 - 0.05)
    axis_u = (along[0], along[1], 0.0)
    if kind == "quad_poster":
        h = rng.uniform(0.3, min(1.2, lz - 0.6))
        zc = rng.uniform(0.3 + h / 2, lz - 0.2 - h / 2)
        pos = base + inward * 0.01
        quad = Quad((pos[0], pos[1], zc), axis_u, (0.0, 0.0, 1.0), w / 2, h / 2, _pending(0.1))
        return quad, None
    length_v = rng.uniform(0.6, min(1.8, lz - 0.3))
    tilt = rng.uniform(math.radians(8), math.radians(35))  # from vertical
    foot = length_v * math.sin(tilt)
    centre_xy = base + inward * (0.02 + foot / 2)
    axis_v = (-inward[0] * math.sin(tilt), -inward[1] * math.sin(tilt), math.cos(tilt))  # bottom -> top
    quad = Quad((centre_xy[0], centre_xy[1], length_v * math.cos(tilt) / 2), axis_u, axis_v, w / 2,
                length_v / 2, _pending(0.12))
    return quad, b.footprint_mask(_quad_footprint(quad))


def _propose_rug(b: _Builder) -> tuple[Primitive, np.ndarray | None] | None:
    """A rug: a rectangle just above the floor (it does not block the camera)."""
    rng, (lx, ly, _) = b.rng, b.size
    hu, hv, yaw = rng.uniform(0.4, 1.2), rng.uniform(0.3, 1.0), rng.uniform(-math.pi, math.pi)
    x, y = rng.uniform(0.5, lx - 0.5), rng.uniform(0.5, ly - 0.5)
    rect = rect_xy(x, y, hu, hv, yaw)
    if rect.min() < 0.01 or (rect[:, 0] > lx - 0.01).any() or (rect[:, 1] > ly - 0.01).any():
        return None
    c, s = math.cos(yaw), math.sin(yaw)
    return Quad((x, y, 0.004), (c, s, 0.0), (-s, c, 0.0), hu, hv, _pending(0.1)), None


def _propose_slanted(b: _Builder) -> tuple[Primitive, np.ndarray | None] | None:
    """A free-standing tilted panel (ramp, easel, tilted table top)."""
    rng, (lx, ly, _) = b.rng, b.size
    hu, hv = rng.uniform(0.2, 0.7), rng.uniform(0.2, 0.6)
    yaw, tilt = rng.uniform(-math.pi, math.pi), rng.uniform(math.radians(15), math.radians(75))  # from horizontal
    c, s = math.cos(yaw), math.sin(yaw)
    axis_u = (c, s, 0.0)
    axis_v = (-s * math.cos(tilt), c * math.cos(tilt), math.sin(tilt))
    zc = hv * math.sin(tilt) + rng.uniform(0.0, 0.8)
    x, y = rng.uniform(0.5, lx - 0.5), rng.uniform(0.5, ly - 0.5)
    quad = Quad((x, y, zc), axis_u, axis_v, hu, hv, _pending(0.12))
    fp = _quad_footprint(quad)
    if fp.min() < 0.02 or (fp[:, 0] > lx - 0.02).any() or (fp[:, 1] > ly - 0.02).any():
        return None
    return quad, b.footprint_mask(fp)


def _quad_footprint(quad: Quad) -> np.ndarray:
    corners = quad.corners()[:4, :2]
    hull = cv2.convexHull(corners.astype(np.float32)).reshape(-1, 2)
    return hull.astype(np.float64)


def _lights(rng: np.random.Generator, size: Vec3) -> tuple[list[Light], Vec3]:
    lights: list[Light] = []
    n = 1 if rng.uniform() < 0.5 else 2
    for _ in range(n):
        color = tuple(float(v) for v in np.clip(1.0 + rng.uniform(-0.08, 0.08, 3), 0.0, None))
        if rng.uniform() < 0.65:
            pos = (rng.uniform(0.2, 0.8) * size[0], rng.uniform(0.2, 0.8) * size[1], size[2] - rng.uniform(0.1, 0.4))
            lights.append(PointLight(pos, float(rng.uniform(0.9, 1.5) / n), color, float(rng.uniform(2.0, 3.5))))
        else:
            az, el = rng.uniform(-math.pi, math.pi), rng.uniform(math.radians(25), math.radians(70))
            direction = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
            lights.append(DirectionalLight(direction, float(rng.uniform(0.5, 0.8) / n), color))
    ambient_level = rng.uniform(0.25, 0.45)
    ambient = tuple(float(ambient_level * v) for v in np.clip(1.0 + rng.uniform(-0.05, 0.05, 3), 0.0, None))
    return lights, ambient


def generate_scene(rng: np.random.Generator, *, n_objects: int | None = None,
                   texture_size: int = 256) -> GeneratedScene:
    """A random furnished room.

    Room sides are drawn in :data:`ROOM_SIDE_RANGE`, height in :data:`ROOM_HEIGHT_RANGE`. Objects: furniture
    boxes against walls or free-standing (axis-aligned or rotated about z), small boxes, spheres and cylinders
    standing on furniture, spheres and cylinders on the floor, boards leaning on walls, posters, rugs and tilted
    panels. Objects standing on the floor never overlap and always leave a connected free region with
    :data:`FREE_CLEARANCE` for the camera.

    Args:
        rng: random generator (all randomness of the scene comes from it).
        n_objects: number of objects (0–60), or None for 10–40 depending on the floor area.
        texture_size: texture side in texels (power of two).
    Returns:
        :class:`GeneratedScene`.
    """
    size = (float(rng.uniform(*ROOM_SIDE_RANGE)), float(rng.uniform(*ROOM_SIDE_RANGE)),
            float(rng.uniform(*ROOM_HEIGHT_RANGE)))
    if n_objects is None:
        n_objects = int(np.clip(round(size[0] * size[1] * rng.uniform(0.45, 0.9)), 10, 40))
    b = _Builder(rng, size, texture_size)
    floor = b.material(0.1, (0.005, 0.014))
    ceiling = b.material(0.7, (0.006, 0.014))
    if rng.uniform() < 0.5:
        wall = b.material(0.25, (0.006, 0.014))
        walls = [wall] * 4
    else:
        walls = [b.material(0.2, (0.006, 0.014)) for _ in range(4)]
    room = Room(size, (floor, ceiling, walls[0], walls[1], walls[2], walls[3]))

    attempts = 0
    while len(b.objects) < n_objects and attempts < 60 * max(n_objects, 1):
        attempts += 1
        kind = _KINDS[int(rng.choice(len(_KINDS), p=_KIND_P))]
        proposal = _propose(b, kind)
        obj = None if proposal is None else b.try_place(*proposal)
        if obj is None:
            continue
        if isinstance(obj, Box) and obj.center[2] - obj.half_size[2] < 0.01 and obj.half_size[2] * 2 < 1.3:
            b.stackable.append(obj)

    lights, ambient = _lights(rng, size)
    waves = tuple(tuple(float(v) for v in rng.normal(0.0, 1.2, 3)) for _ in range(3))
    phases = tuple(float(v) for v in rng.uniform(0, 2 * math.pi, 3))
    amplitude = tuple(tuple(float(v) for v in rng.uniform(0.02, 0.07, 3)) for _ in range(3))
    geometry = SceneGeometry(room, b.objects, lights, ambient, b.textures, AlbedoField(waves, phases, amplitude))

    # points worth looking at: object centres, points on the walls and on the floor
    wall_pts = []
    for _ in range(24):
        w, length, inward, along, _ = _wall_frame(rng, size)
        xy = _wall_origin(w, size) + along * rng.uniform(0.2, length - 0.2)
        wall_pts.append((xy[0], xy[1], rng.uniform(0.3, min(2.2, size[2] - 0.2))))
    floor_pts = [(rng.uniform(0.3, size[0] - 0.3), rng.uniform(0.3, size[1] - 0.3), 0.0) for _ in range(8)]
    centres = [o.center for o in b.objects]
    targets = np.array(centres + wall_pts + floor_pts, dtype=np.float64)
    return GeneratedScene(geometry, FreeSpace(b.clearance(b.occupied), _CELL), targets)
