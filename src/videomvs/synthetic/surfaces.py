"""Photographic surfaces and glossy materials (the ``photo_surfaces`` and ``glossy`` options of the rooms world).

**Photographic textures** come from the Debian package ``ufoai-textures`` (UFO: Alien Invasion's texture archive,
``/usr/share/games/ufoai/base/0textures.pk3``, read in place; licences per file from the package's copyright file:
GPL-2+ by default, some CC-BY 3.0 / CC-BY-SA 3.0 / public domain; every texture used is credited with its
stanza's authors and licence). The categories used: floor (floorNNN, tileNNN), wood (woodNNN, s_woodNNN), wall
(wallNNN, wallpaperNNN), concrete, carpet, fabric (textilNNN), metal (metalNNN, metallNNN).

:func:`photo_surfaces` gives the floor and the walls a photographic texture (85 % / 60 % of rooms) at a random
metric scale (0.6–1.6× the category's nominal tile), gives 40 % of the untextured furniture materials a wood,
fabric or metal photo by the piece's kind (box-projected UVs, metric), and then randomises hue (±0.04), saturation
(×0.7–1.3), brightness (×0.75–1.25) and tint (±10 % per channel) of **every** non-emissive material.

:func:`glossy_materials` gives part of the materials a specular (Blinn-Phong) highlight — half of the floors,
30 % of the furniture materials, 10 % of the walls — that :class:`~videomvs.synthetic.raycast.MeshRenderer`
adds for every light (a cheap approximation: highlights, no mirror reflections; shadowed pixels lose theirs).
"""

from __future__ import annotations

import colorsys
import functools
import math
import re
import zipfile
from pathlib import Path

import numpy as np

from videomvs.synthetic import assets as assets_mod
from videomvs.synthetic.meshworld import MeshPart, SurfaceMaterial

#: The package, its archive and its copyright file (under the asset root, /usr/share).
UFOAI_PACKAGE = "ufoai-textures"
UFOAI_ARCHIVE = "games/ufoai/base/0textures.pk3"
UFOAI_COPYRIGHT = "doc/ufoai-textures/copyright"
#: category -> (member pattern, nominal metres per texture repeat)
CATEGORIES: dict[str, tuple[str, float]] = {
    "floor": (r"^textures/tex_buildings/(floor|tile)\d+\.(png|jpg)$", 1.0),
    "wood": (r"^textures/tex_material/(s_)?wood\d+\.(png|jpg)$", 0.8),
    "wall": (r"^textures/tex_buildings/(wall|wallpaper)\d+\.(png|jpg)$", 1.5),
    "concrete": (r"^textures/tex_buildings/concrete\d+\.(png|jpg)$", 1.5),
    "carpet": (r"^textures/tex_buildings/carpet\d+\.(png|jpg)$", 1.2),
    "fabric": (r"^textures/tex_furniture/textil\d+\.(png|jpg)$", 0.5),
    "metal": (r"^textures/tex_material/metall?\d+\.(png|jpg)$", 0.6),
}
#: Photo categories for furniture by kind (others: any of wood, fabric, metal).
FURNITURE_CATEGORIES = {"sofa": ("fabric", "carpet"), "armchair": ("fabric",), "bed": ("fabric", "wood"),
                        "chair": ("wood", "fabric", "metal"), "table": ("wood", "metal"), "desk": ("wood", "metal"),
                        "dresser": ("wood",), "shelf": ("wood", "metal"), "wardrobe": ("wood",),
                        "kitchen_lower": ("wood", "metal"), "kitchen_upper": ("wood",), "coffee_table": ("wood",)}


def _parse_copyright(text: str) -> tuple[tuple[str, str], dict[str, tuple[str, str]]]:
    """(default (author, licence), {file path: (author, licence)}) of a machine-readable Debian copyright file."""
    default = ("The UFO:AI Team", "GPL-2+")
    per_file: dict[str, tuple[str, str]] = {}
    for stanza in re.split(r"\n\s*\n", text):
        fields: dict[str, list[str]] = {}
        key = None
        for line in stanza.splitlines():
            m = re.match(r"^([A-Za-z-]+):\s*(.*)$", line)
            if m:
                key = m.group(1)
                fields[key] = [m.group(2).strip()] if m.group(2).strip() else []
            elif key is not None and line.startswith(" "):
                fields[key].append(line.strip())
        if "Files" not in fields or "License" not in fields:
            continue
        author = "; ".join(x for x in fields.get("Copyright", []) if x and x != ".") or default[0]
        licence = fields["License"][0] if fields["License"] else default[1]
        for path in fields["Files"]:
            if path == "*":
                default = (author, licence)
            else:
                per_file[path] = (author, licence)
    return default, per_file


@functools.lru_cache(maxsize=4)
def _photo_index(root: str) -> dict[str, tuple]:
    archive, copyright_file = Path(root) / UFOAI_ARCHIVE, Path(root) / UFOAI_COPYRIGHT
    if not archive.is_file():
        raise assets_mod.AssetsMissing(
            f"photo_surfaces needs the Debian package {UFOAI_PACKAGE} ({archive} is missing): "
            f"`sudo apt-get install {UFOAI_PACKAGE}` (make venv does it), or set VIDEOMVS_ASSET_ROOT")
    text = copyright_file.read_text(encoding="utf-8", errors="replace") if copyright_file.is_file() else ""
    default, per_file = _parse_copyright(text)
    with zipfile.ZipFile(archive) as zf:
        names = sorted(zf.namelist())
    out: dict[str, tuple] = {}
    for category, (pattern, tile) in CATEGORIES.items():
        found = []
        for member in (n for n in names if re.match(pattern, n)):
            author, licence = per_file.get(f"base/{member}", default)
            found.append(assets_mod.TextureAsset(
                key=f"{UFOAI_PACKAGE}/{member}", name=Path(member).stem, category=category, library=UFOAI_PACKAGE,
                path=str(archive), member=member, width=tile, height=tile, pixel_size=None, creator=author,
                licence=licence))
        out[category] = tuple(found)
    return out


def photo_textures() -> dict[str, tuple]:
    """The photographic textures by category (:data:`CATEGORIES`), as
    :class:`~videomvs.synthetic.assets.TextureAsset` (``width``/``height``: nominal metres per repeat).

    Raises:
        AssetsMissing: ``ufoai-textures`` is not installed.
    """
    return _photo_index(str(assets_mod.asset_root()))


def _surface_class(part: MeshPart, height: float) -> str | None:
    """"floor", "wall" or None (ceiling, slanted or tiny) for a part of the room itself."""
    v = np.asarray(part.vertices_v3, np.float64)
    span = v.max(axis=0) - v.min(axis=0)
    if span[2] < 1e-6:
        return "floor" if abs(v[0, 2]) < 1e-3 else None
    if min(span[0], span[1]) < 1e-6 and span[2] > 0.05:
        return "wall"
    return None


def _planar_uv(part: MeshPart, kind: str, tile: float) -> np.ndarray:
    """Metric UVs of a floor (x, y) or wall (along the wall, z) part, ``tile`` metres per repeat."""
    v = np.asarray(part.vertices_v3, np.float64)
    if kind == "floor":
        return (v[:, :2] / tile).astype(np.float32)
    span = v.max(axis=0) - v.min(axis=0)
    along = np.array([1.0, 0.0]) if span[0] >= span[1] else np.array([0.0, 1.0])
    return np.stack([v[:, :2] @ along, v[:, 2]], axis=1).astype(np.float32) / np.float32(tile)


def box_uv_part(part: MeshPart, material: int, tile: float) -> MeshPart:
    """The part with box-projected metric UVs (each triangle projected along its dominant normal axis; vertices
    duplicated per triangle), ``tile`` metres per repeat, and material ``material``."""
    v = np.asarray(part.vertices_v3, np.float64)[np.asarray(part.triangles_t3).reshape(-1)]
    tri = v.reshape(-1, 3, 3)
    axis = np.abs(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])).argmax(axis=1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # (T, 2) the two other axes
    uv = np.take_along_axis(tri, np.repeat(keep[:, None, :], 3, axis=1), axis=2).reshape(-1, 2) / tile
    normals = None
    if part.normals_v3 is not None:
        normals = np.asarray(part.normals_v3, np.float32)[np.asarray(part.triangles_t3).reshape(-1)]
    triangles = np.arange(len(v), dtype=np.int32).reshape(-1, 3)
    return MeshPart(v.astype(np.float32), triangles, uv.astype(np.float32), normals, material, part.object_id)


def _jitter_material(rng: np.random.Generator, m: SurfaceMaterial) -> SurfaceMaterial:
    """Random hue, saturation, brightness and tint of one material (emissive ones unchanged)."""
    if m.emissive:
        return m
    h, s, v = colorsys.rgb_to_hsv(*m.color)
    h = (h + rng.normal(0.0, 0.04)) % 1.0
    s = min(s * rng.uniform(0.7, 1.3), 1.0)
    v = v * rng.uniform(0.75, 1.25)
    rgb = np.array(colorsys.hsv_to_rgb(h, s, v)) * (1.0 + rng.uniform(-0.1, 0.1, 3))
    return SurfaceMaterial(tuple(float(c) for c in np.clip(rgb, 0.02, 1.0)), m.texture, m.emissive, m.specular,
                           m.shininess)


def _photo_material(b, rng: np.random.Generator, category: str) -> tuple[int, float]:
    """(material index, metres per repeat) of a random photo of ``category`` at a random scale."""
    choices = photo_textures()[category]
    asset = choices[int(rng.integers(len(choices)))]
    tint = np.clip(1.0 + rng.uniform(-0.08, 0.08, 3), 0.0, 1.0) * rng.uniform(0.7, 1.0)
    return b.material(tint, b.texture(asset)), float(asset.width * rng.uniform(0.6, 1.6))


def photo_surfaces(b, height: float, rng: np.random.Generator) -> None:
    """Photographic floor, walls and furniture, then every material's colour randomised (module docstring).

    Args:
        b: the rooms generator's builder.
        height: ceiling height (m).
        rng: the option's own random stream.
    Raises:
        AssetsMissing: ``ufoai-textures`` is not installed.
    """
    room = {"floor": (0.85, ("floor", "wood", "carpet")), "wall": (0.6, ("wall", "concrete"))}
    chosen = {}
    for kind, (p, cats) in room.items():
        if rng.uniform() < p:
            chosen[kind] = _photo_material(b, rng, cats[int(rng.integers(len(cats)))])
    retextured: dict[tuple[int, int], tuple[int, float] | None] = {}
    for k, part in enumerate(b.parts):
        mat = b.materials[part.material]
        if mat.emissive:
            continue
        if part.object_id == 0:
            kind = _surface_class(part, height)
            if kind in chosen:
                material, tile = chosen[kind]
                b.parts[k] = MeshPart(part.vertices_v3, part.triangles_t3, _planar_uv(part, kind, tile),
                                      part.normals_v3, material, 0)
            continue
        if mat.texture >= 0:
            continue
        key = (part.object_id, part.material)
        if key not in retextured:
            retextured[key] = None
            if rng.uniform() < 0.4:
                obj_kind = b.objects[part.object_id - 1]["kind"]
                cats = FURNITURE_CATEGORIES.get(obj_kind, ("wood", "fabric", "metal"))
                retextured[key] = _photo_material(b, rng, cats[int(rng.integers(len(cats)))])
        if retextured[key] is not None:
            material, tile = retextured[key]
            b.parts[k] = box_uv_part(part, material, tile)
    b.materials[:] = [_jitter_material(rng, m) for m in b.materials]


def glossy_materials(b, height: float, rng: np.random.Generator) -> None:
    """Give part of the materials a specular highlight (module docstring).

    Args:
        b: the rooms generator's builder.
        height: ceiling height (m).
        rng: the option's own random stream.
    """
    role: dict[int, str] = {}
    for part in b.parts:
        kind = _surface_class(part, height) if part.object_id == 0 else "furniture"
        role.setdefault(part.material, kind or "other")
    odds = {"floor": (0.5, (0.15, 0.5), (30.0, 150.0)), "furniture": (0.3, (0.1, 0.6), (10.0, 200.0)),
            "wall": (0.1, (0.05, 0.15), (5.0, 20.0))}
    for i, m in enumerate(b.materials):
        p, strength, shininess = odds.get(role.get(i, "other"), (0.0, (0.0, 0.0), (1.0, 1.0)))
        if m.emissive or rng.uniform() >= p:
            continue
        b.materials[i] = SurfaceMaterial(m.color, m.texture, m.emissive, float(rng.uniform(*strength)),
                                         float(math.exp(rng.uniform(*np.log(shininess)))))
