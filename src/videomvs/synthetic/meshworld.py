"""Triangle-mesh scene description of the ``rooms`` world (what :mod:`videomvs.synthetic.rooms` builds and
:class:`videomvs.synthetic.raycast.MeshRenderer` ray-casts).

World frame as in the procedural world: metres, **z up**, floor at ``z = 0``. Everything is plain numpy data, so a
scene is cheap to build, compare and serialise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from videomvs.synthetic.procedural import FreeSpace, PointLight

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class SurfaceMaterial:
    """A diffuse material: ``albedo = color · texture(uv)``.

    Attributes:
        color: linear RGB multiplier in [0, 1] (the MTL ``Kd``; white for a plain photo texture).
        texture: index into :attr:`MeshWorld.textures`, or -1 for a plain colour.
        emissive: shown as is, without lighting (views outside windows, lamp shades, screens).
        specular: strength of a Blinn-Phong highlight added for every light (0 = matte, the default; the
            ``glossy`` world option sets it, :mod:`videomvs.synthetic.surfaces`).
        shininess: the highlight's exponent (larger = smaller, sharper highlights).
    """

    color: Vec3
    texture: int = -1
    emissive: bool = False
    specular: float = 0.0
    shininess: float = 40.0


@dataclass
class MeshPart:
    """Triangles that share one material, in world coordinates.

    Attributes:
        vertices_v3: (V, 3) float32 world points (metres).
        triangles_t3: (T, 3) int32 vertex indices (either winding: surfaces are two-sided).
        uv_v2: (V, 2) float32 texture coordinates (OBJ convention: v up, the texture repeats outside [0, 1]),
            or None when the material has no texture.
        normals_v3: (V, 3) float32 unit shading normals, or None for the faces' own normals.
        material: index into :attr:`MeshWorld.materials`.
        object_id: the placed object the part belongs to (0 = the room itself: floor, walls, ceiling).
    """

    vertices_v3: np.ndarray
    triangles_t3: np.ndarray
    uv_v2: np.ndarray | None
    normals_v3: np.ndarray | None
    material: int
    object_id: int = 0

    def __post_init__(self) -> None:
        v, t = np.asarray(self.vertices_v3), np.asarray(self.triangles_t3)
        if v.ndim != 2 or v.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 3:
            raise ValueError(f"MeshPart needs (V, 3) vertices and (T, 3) triangles, got {v.shape}, {t.shape}")
        for name in ("uv_v2", "normals_v3"):
            a = getattr(self, name)
            if a is not None and len(a) != len(v):
                raise ValueError(f"MeshPart.{name} has {len(a)} rows for {len(v)} vertices")


@dataclass(frozen=True)
class AssetCredit:
    """One asset a scene uses, for attribution (CC-BY) and provenance."""

    kind: str  # "model" | "texture" | "photo"
    name: str
    library: str
    author: str
    licence: str
    source: str  # the installed file (and the member inside an archive) it was read from


@dataclass
class MeshWorld:
    """Everything the mesh renderer needs besides the camera, plus what trajectories and credits need.

    Attributes:
        parts: the meshes.
        materials: the materials the parts index.
        textures: (H, W, 3) uint8 sRGB images the materials index (any size).
        lights: point lights (ceiling lamps, lamps, window light).
        ambient: ambient irradiance (linear RGB).
        free_space: horizontal clearance map for the camera (0 outside the floor plan).
        targets: (M, 3) world points worth looking at.
        bounds_min, bounds_max: (3,) the axis-aligned box the camera must stay in.
        credits: the assets used.
        objects: one description per object id ≥ 1 (``{"name", "kind", "key"}``), for inspection.
        info: a JSON-able summary (room type, floor plan, size) written beside generated scenes.
        light_hosts: per light, the object id of the lamp it sits in (0 = none); a lamp casts no shadow of its
            own light (its shade and arms would otherwise darken the room around it).
    """

    parts: list[MeshPart]
    materials: list[SurfaceMaterial]
    textures: list[np.ndarray]
    lights: list[PointLight]
    ambient: Vec3
    free_space: FreeSpace
    targets: np.ndarray
    bounds_min: np.ndarray
    bounds_max: np.ndarray
    credits: list[AssetCredit] = field(default_factory=list)
    objects: list[dict] = field(default_factory=list)
    info: dict = field(default_factory=dict)
    light_hosts: list[int] = field(default_factory=list)

    @property
    def n_triangles(self) -> int:
        """Total number of triangles."""
        return int(sum(len(p.triangles_t3) for p in self.parts))
