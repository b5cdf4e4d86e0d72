"""Small triangle-mesh builders for :class:`~videomvs.synthetic.meshworld.MeshPart` (tests, simple layouts).

Every builder returns world-space parts with float32 vertices, int32 triangles and, where a texture needs them,
per-vertex UVs in the OBJ convention (``v`` up; the texture repeats outside [0, 1]). Surfaces are two-sided for
:class:`~videomvs.synthetic.raycast.MeshRenderer`, so the winding does not matter.

* :func:`quad_part`: a planar quadrilateral (2 triangles), UVs per unit square or at a metric tile size.
* :func:`box_parts`: the six faces of a box (one part per face, so faces can differ in material), rotated about
  world z; seen from inside it is a closed room.
* :func:`uv_sphere_part`: a latitude/longitude sphere with smooth vertex normals.
* :func:`transformed`: a part moved by a rigid transform (normals rotated with it).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from videomvs.synthetic.meshworld import MeshPart

TileSize = float | tuple[float, float] | None

#: Face order of :func:`box_parts` (as :class:`videomvs.synthetic.procedural.Room`): floor (−z), ceiling (+z), −x, +x,
#: −y, +y.
BOX_FACES: tuple[str, ...] = ("-z", "+z", "-x", "+x", "-y", "+y")


def _tile(tile_size: TileSize) -> tuple[float, float] | None:
    if tile_size is None:
        return None
    if isinstance(tile_size, (int, float)):
        tile_size = (float(tile_size), float(tile_size))
    tw, th = (float(v) for v in tile_size)
    if tw <= 0 or th <= 0:
        raise ValueError(f"tile_size must be positive, got {tile_size}")
    return tw, th


def quad_part(corners_43: np.ndarray, material: int, *, tile_size: TileSize = None,
              uv_offset: tuple[float, float] = (0.0, 0.0), object_id: int = 0) -> MeshPart:
    """A planar quadrilateral ``c0 c1 c2 c3`` (in order around it) as the triangles ``(0, 1, 2), (0, 2, 3)``.

    UVs: with ``tile_size=None`` the corners get ``(0, 0), (1, 0), (1, 1), (0, 1)`` (one texture over the quad);
    with a tile size (metres per texture repeat, one number or (width, height)) the mapping is metric: ``u`` runs
    along ``c0 → c1``, ``v`` along the part of ``c0 → c3`` orthogonal to it, ``uv = distance / tile``. Either
    way ``uv_offset`` is added. For the texture to appear upright, pass ``c0`` bottom-left, ``c1`` bottom-right,
    ``c3`` top-left as seen from the front.

    Args:
        corners_43: (4, 3) world corners.
        material: material index.
        tile_size: None or metres per texture repeat.
        uv_offset: added to every UV.
        object_id: the part's object id.
    Returns:
        the part (no vertex normals: flat shading).
    """
    c = np.asarray(corners_43, dtype=np.float64)
    if c.shape != (4, 3):
        raise ValueError(f"corners_43 must be (4, 3), got {c.shape}")
    tile = _tile(tile_size)
    if tile is None:
        uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    else:
        eu = c[1] - c[0]
        eu /= np.linalg.norm(eu)
        ev = (c[3] - c[0]) - np.dot(c[3] - c[0], eu) * eu
        ev /= np.linalg.norm(ev)
        rel = c - c[0]
        uv = np.stack([rel @ eu / tile[0], rel @ ev / tile[1]], axis=1)
    uv = uv + np.asarray(uv_offset, dtype=np.float64)
    return MeshPart(c.astype(np.float32), np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32),
                    uv.astype(np.float32), None, int(material), int(object_id))


def box_parts(center: Sequence[float], half_size: Sequence[float], materials: int | Sequence[int], *,
              yaw: float = 0.0, tile_size: TileSize = None, object_id: int = 0) -> list[MeshPart]:
    """The six faces of a box of half extents ``half_size`` centred at ``center``, turned by ``yaw`` about z.

    Every face has its texture upright as seen from outside the box: side faces ``u`` horizontal and ``v`` up
    (+z); the top face ``u`` along the box's x axis and ``v`` along its y axis, the bottom face ``u`` along x and
    ``v`` along −y. UVs as in :func:`quad_part`. The box seen from inside is a closed room (surfaces are two-sided).

    Args:
        center: (3,) world centre.
        half_size: (3,) half extents along the box's own axes.
        materials: one material index or six, in :data:`BOX_FACES` order (−z, +z, −x, +x, −y, +y).
        yaw: rotation about world z (radians).
        tile_size: None (one texture per face) or metres per texture repeat.
        object_id: object id of all six parts.
    Returns:
        six parts (12 triangles).
    """
    mats = [int(materials)] * 6 if isinstance(materials, (int, np.integer)) else [int(m) for m in materials]
    if len(mats) != 6:
        raise ValueError(f"box_parts needs 1 or 6 materials, got {len(mats)}")
    hx, hy, hz = (float(v) for v in half_size)
    if min(hx, hy, hz) <= 0:
        raise ValueError(f"half_size must be positive, got {half_size}")

    def corners(x, y, z):  # local corners, counter-clockwise as seen from outside, bottom-left first
        return np.array([x, y, z], dtype=np.float64).T

    faces = [  # (4, 3) local corners per face in BOX_FACES order
        corners([-hx, hx, hx, -hx], [hy, hy, -hy, -hy], [-hz] * 4),  # bottom, seen from below
        corners([-hx, hx, hx, -hx], [-hy, -hy, hy, hy], [hz] * 4),  # top
        corners([-hx] * 4, [hy, -hy, -hy, hy], [-hz, -hz, hz, hz]),  # −x
        corners([hx] * 4, [-hy, hy, hy, -hy], [-hz, -hz, hz, hz]),  # +x
        corners([-hx, hx, hx, -hx], [-hy] * 4, [-hz, -hz, hz, hz]),  # −y
        corners([hx, -hx, -hx, hx], [hy] * 4, [-hz, -hz, hz, hz]),  # +y
    ]
    rot = rotation_z(yaw)
    centre = np.asarray(center, dtype=np.float64)
    return [quad_part(f @ rot.T + centre, m, tile_size=tile_size, object_id=object_id)
            for f, m in zip(faces, mats)]


def uv_sphere_part(center: Sequence[float], radius: float, material: int, *, n_lon: int = 32, n_lat: int = 16,
                   tile_size: TileSize = None, object_id: int = 0) -> MeshPart:
    """A latitude/longitude sphere with unit outward vertex normals (smooth shading).

    The seam (longitude 0 = 2π) has duplicated vertices so UVs are continuous: ``u = longitude / 2π``,
    ``v = (latitude + π/2) / π`` with ``tile_size=None``, else arc lengths ``(r·longitude, r·latitude) / tile``.

    Args:
        center: (3,) world centre.
        radius: metres.
        material: material index.
        n_lon, n_lat: segments around and from pole to pole (``2·n_lon·(n_lat − 1)`` triangles).
        tile_size: None or metres per texture repeat.
        object_id: the part's object id.
    Returns:
        the part.
    """
    if n_lon < 3 or n_lat < 2 or radius <= 0:
        raise ValueError(f"need n_lon ≥ 3, n_lat ≥ 2, radius > 0; got {n_lon}, {n_lat}, {radius}")
    lon = np.linspace(0.0, 2.0 * math.pi, n_lon + 1)
    lat = np.linspace(-0.5 * math.pi, 0.5 * math.pi, n_lat + 1)
    la, lo = np.meshgrid(lat, lon, indexing="ij")  # (n_lat + 1, n_lon + 1)
    normals = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], axis=-1).reshape(-1, 3)
    tile = _tile(tile_size)
    if tile is None:
        uv = np.stack([lo / (2.0 * math.pi), (la + 0.5 * math.pi) / math.pi], axis=-1).reshape(-1, 2)
    else:
        uv = np.stack([radius * lo / tile[0], radius * la / tile[1]], axis=-1).reshape(-1, 2)
    idx = np.arange((n_lat + 1) * (n_lon + 1)).reshape(n_lat + 1, n_lon + 1)
    a, b = idx[:-1, :-1], idx[:-1, 1:]  # ring i
    c, d = idx[1:, :-1], idx[1:, 1:]  # ring i + 1
    lower = np.stack([a, b, d], axis=-1)[1:]  # the triangles touching the south pole collapse: drop them
    upper = np.stack([a, d, c], axis=-1)[:-1]  # likewise at the north pole
    tris = np.concatenate([lower.reshape(-1, 3), upper.reshape(-1, 3)]).astype(np.int32)
    verts = np.asarray(center, dtype=np.float64) + radius * normals
    return MeshPart(verts.astype(np.float32), tris, uv.astype(np.float32), normals.astype(np.float32),
                    int(material), int(object_id))


def transformed(part: MeshPart, world_T_obj: np.ndarray) -> MeshPart:
    """``part`` moved by the rigid (4, 4) transform ``world_T_obj`` (vertex normals rotated with it)."""
    T = np.asarray(world_T_obj, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"world_T_obj must be (4, 4), got {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    v = (np.asarray(part.vertices_v3, dtype=np.float64) @ R.T + t).astype(np.float32)
    n = None if part.normals_v3 is None else (np.asarray(part.normals_v3, np.float64) @ R.T).astype(np.float32)
    return MeshPart(v, np.asarray(part.triangles_t3, dtype=np.int32).copy(), part.uv_v2, n, part.material,
                    part.object_id)


def rotation_z(yaw: float) -> np.ndarray:
    """(3, 3) rotation by ``yaw`` radians about the world's z (up) axis."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
