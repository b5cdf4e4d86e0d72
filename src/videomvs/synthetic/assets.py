"""Real 3D furniture and photo assets for the ``rooms`` world, read from Debian packages.

Sources (nothing is downloaded at run time; ``make venv`` installs them where apt is available):

* ``sweethome3d-furniture``: five SweetHome3D furniture libraries ``/usr/share/sweethome3d/furniture/*.sh3f``
  (zip files: ``PluginFurnitureCatalog.properties`` plus one folder of OBJ + MTL + images per model).
  Licences, from ``/usr/share/doc/sweethome3d-furniture/copyright``: ``BlendSwap-CC-0`` CC0,
  ``BlendSwap-CC-BY`` and ``Scopia`` CC-BY-3.0, ``KatorLegaz`` and ``Reallusion`` CC-BY-3.0-USA.
* the ``sweethome3d`` package's jar (not installed as a package: it would pull Java; ``make venv`` extracts it to
  ``<venv>/share/sweethome3d/sweethome3d.jar``). It holds the default catalog (≈100 models by eTeks, GPL-2+ or
  CC-BY-3.0), the floor / wall / sky textures and the Java3D default materials that its OBJ files name.
* ``plasma-workspace-wallpapers`` (``/usr/share/wallpapers``) and ``gnome-backgrounds``
  (``/usr/share/backgrounds/gnome``): photos for pictures on walls and views through windows.

Catalog units. Every length in a catalog is in centimetres; :class:`FurnitureModel` stores metres.
``dropOnTopElevation`` is the height, from the bottom of the piece, where objects dropped on it rest (the mattress
of a bed, the seat of a chair): centimetres, which SweetHome3D divides by the height to keep a ratio (a bed 95.5 cm
high has 65.2, chairs have their seat height). A negative value means "drop nothing on it"; absent means the top.
``doorOrWindowWallThickness`` / ``doorOrWindowWallDistance`` are centimetres too (thickness ≤ depth in all the
data); they are stored as fractions of the depth, as SweetHome3D does internally.

Placement frame of a loaded model (:func:`load_model`): metres, **z up**, ``x ∈ [-width/2, width/2]``,
``y ∈ [-depth/2, depth/2]``, ``z ∈ [0, height]``, the model's **front facing −y** (its back at ``+y``, against a
wall). SweetHome3D models are y-up with their front facing +z; SweetHome3D applies ``modelRotation`` (a row-major
3×3 matrix applied to column vectors), then scales the rotated model's bounding box (of all the vertices its faces
and lines use) to exactly width (x) × height (y) × depth (z). Here the same is done, then
``(x, y, z)_sh3d → (x, −z, y)`` (a proper rotation) maps it into the placement frame. Checked on the data: the
backrests of every chair, armchair and sofa come out at ``+y``, and the models with a ``modelRotation`` about x
(z-up Blender exports, ``1 0 0 0 0 1 0 -1 0``) stand upright, which the transposed reading would turn over.

Kinds. :attr:`FurnitureModel.kind` is this project's classification, for the room layout, from the name, tags,
category, size (``w × d × h``, metres; ``m = max(w, d, h)``) and elevation ``e``; the first matching row wins
(names match whole words). On the installed packages it is right for the large majority (checked by listing every
kind); what the layout cannot use is ``other``.

==============  ===========================================================================================
kind            rule (in order)
==============  ===========================================================================================
other           categories Characters, Vehicles, Staircases, Exterior; tags human / people / car; ``m > 4 m``;
                lights tagged outdoor; sport / game / fitness equipment with ``m > 0.6 m``; electrical
                fittings (sockets, switches) and heating
window          ``doorOrWindow`` or category "Doors and windows", named window (not shutters or blinds)
door            … named door, not a garage or elevator door, ``w ≤ 2 m``; the rest of the category → other
(lights)        category Lights: bare light sources and outdoor lamps → other; wall lights and spotlights →
                wall_decor; ceiling / pendant / hanging / chandelier / fluorescent / track lights or
                ``e ≥ 1.2 m`` → ceiling_lamp; candles, flashlights → small; ``h ≥ 1 m`` → lamp (floor lamps);
                the rest → table_lamp
other           radiators, heaters, fireplaces, hangers, curtains, blinds, railings, pool / football tables,
                ladders, safes, crates, cameras, mannequins … (``_OTHER_NAMES``)
rug             rug, carpet, mat, doormat, bathmat, tatami
bathroom        category Bathroom, or toilet, bath, shower, washbasin, lavatory, urinal, bidet, vanity
                (objects of the category with ``m ≤ 0.3 m`` at floor level → small)
plant           plants, flowers, tulips, lilies, orchids, cactus, yucca, bamboo, ficus, bonsai, trees;
                tags plant / flowers
sofa            sofa, couch, settee, loveseat (an *opened* convertible sofa is a bed)
bed             bed, crib, futon, cradle (bedside tables are dressers)
armchair        armchair, puff, pouf, ottoman, recliner
chair           chair, stool, bench, seat
(kitchen)       category Kitchen or "kitchen" in the name: cooktops and hobs → other; hoods, and cabinets
                named upper or with ``e ≥ 1 m`` → kitchen_upper; fridges and freezers → kitchen_tall when
                ``h ≥ 1.2 m``, else kitchen_lower; cabinets named high / tall or ``h ≥ 1.5 m`` → kitchen_tall;
                cabinets, sinks, islands, cookers, stoves, ovens, dishwashers, washers, dryers, drawers with
                ``0.6 ≤ h ≤ 1.3 m`` and ``d ≥ 0.4 m`` → kitchen_lower; other kitchen things with ``m > 0.6 m``
                (or such appliances with ``m > 0.45 m``) → other; the rest goes on below (→ small)
desk            desk, technical / drafting table
dresser         bedside table, nightstand, changing / dressing table
coffee_table    coffee table, or any table with ``h < 0.6 m``
table           table (not table fans)
shelf           bookcase, bookshelf, shelves, shelf, shelving, glass door cabinet; tags shelves / bookcase / shelf
                with ``h ≥ 1 m``
wardrobe        wardrobe, closet, armoire, cupboard
dresser         chest, dresser, drawer(s), cabinet, sideboard, commode, TV unit / stand, trunk, buffet
wall_decor      frame, picture, painting, poster, mirror, clock, dart game, TV with ``e ≥ 0.5 m`` or named
                wall / cuckoo; wall hangers, cuckoo clocks
small           TVs at floor level (they stand on TV units); anything with ``e < 5 cm``, ``m ≤ 0.6 m`` that is
                not a bin, shoe, broom, basket, umbrella, suitcase, cardboard box … (``_NOT_SMALL``)
other           everything else
==============  ===========================================================================================

Models are read straight from the zip files by a small vectorised OBJ / MTL parser (it gives the same triangles as
``open3d.io.read_triangle_model`` on the models compared, but needs no extraction to disk, knows the jar's default
materials, and keeps open3d optional). A missing texture (20 models name files on their author's disk) falls back to
the folder's only image when there is exactly one, else to the ``Kd`` colour.

Caches (under :func:`cache_dir`, all written atomically): ``assets/index-<hash>.json`` (the index, keyed by a
fingerprint of every source file's path, size and mtime; 0.4 s to build, 20 ms to read),
``assets/models/<library>/<id>-<hash>.npz`` (a loaded model's arrays: parsing takes 25 ms for a typical model,
up to 1.8 s for the largest trees; the ``.npz`` loads in a few ms) and ``assets/photos/*.png`` (photos downscaled:
decoding a 4096² WebP takes 0.4 s).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fnmatch
import functools
import hashlib
import json
import os
import posixpath
import re
import struct
import sys
import threading
import zipfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Iterator, Sequence

import numpy as np

from videomvs.errors import ConfigError
from videomvs.io_utils import atomic_path, write_json_atomic

if TYPE_CHECKING:
    from videomvs.synthetic.meshworld import AssetCredit

INDEX_VERSION = 3
"""Bumped whenever the index format or the classification changes (old cache files are then ignored)."""
MODEL_CACHE_VERSION = 2
"""Bumped whenever :func:`load_model`'s output changes (old ``.npz`` files are then ignored)."""

KINDS: tuple[str, ...] = (
    "bed", "wardrobe", "sofa", "armchair", "table", "coffee_table", "chair", "shelf", "kitchen_lower",
    "kitchen_upper", "kitchen_tall", "desk", "dresser", "lamp", "table_lamp", "ceiling_lamp", "plant", "small",
    "rug", "wall_decor", "door", "window", "bathroom", "other",
)  # fmt: skip
"""Every value :attr:`FurnitureModel.kind` takes."""

FURNITURE_PACKAGE = "sweethome3d-furniture"
PHOTO_PACKAGES = ("plasma-workspace-wallpapers", "gnome-backgrounds")
JAR_LIBRARY = "SweetHome3D"
"""Library name of the jar's default catalog models and textures."""
PLASMA_LIBRARY, GNOME_LIBRARY = PHOTO_PACKAGES

LIBRARY_LICENCES: dict[str, str] = {
    "BlendSwap-CC-0": "CC0",
    "BlendSwap-CC-BY": "CC-BY-3.0",
    "KatorLegaz": "CC-BY-3.0-USA",
    "Reallusion": "CC-BY-3.0-USA",
    "Scopia": "CC-BY-3.0",
    JAR_LIBRARY: "GPL-2+ or CC-BY-3.0",
}
"""Licence of each furniture library (``/usr/share/doc/sweethome3d-furniture/copyright`` and the jar's catalog)."""

_CATALOG = "PluginFurnitureCatalog.properties"
_JAR_FURNITURE = "com/eteks/sweethome3d/io/DefaultFurnitureCatalog.properties"
_JAR_TEXTURES = "com/eteks/sweethome3d/io/DefaultTexturesCatalog.properties"
_JAR_OBJ_LOADER = "com/eteks/sweethome3d/j3d/OBJLoader.class"
_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp")
_GENERIC_CREATORS = {"", "blend swap", "blendswap"}
_DEFAULT_KD = (0.8, 0.8, 0.8)
_MIN_PHOTO_SIDE = 512


class AssetsMissing(ConfigError):
    """The packages the ``rooms`` world reads are not installed; the message names them and how to get them."""


# ----------------------------------------------------------------------------------------------------------------
# Records


@dataclass(frozen=True)
class LightSource:
    """A light source of a lamp, in the model's placement frame (metres) with its colour (linear RGB in [0, 1])."""

    position: tuple[float, float, float]
    color: tuple[float, float, float]
    diameter: float | None


@dataclass(frozen=True)
class FurnitureModel:
    """One catalog entry (a piece of furniture), sizes in metres.

    Attributes:
        key: unique ``"<library>/<catalog id>"``, e.g. ``"Scopia/bed1"``.
        name, category, tags: as in the catalog (English).
        kind: this project's classification (see the module docstring and :data:`KINDS`).
        width, depth, height: the size the model is scaled to (x, y, z of the placement frame).
        elevation: default height of its base above the floor (wall lamps, upper cabinets, windows).
        drop_on_top: height above its base where objects put on it rest; None when nothing should be.
        door_or_window: a door or window that cuts a hole in its wall.
        wall_thickness, wall_distance: for doors and windows, thickness of the wall it fits and distance of that
            wall from the model's back, as fractions of ``depth`` (the wall spans :attr:`wall_y_range`).
        has_cut_out_shape: the catalog gives a ``doorOrWindowCutOutShape`` (the hole is not the whole box).
        model_rotation: the 9 row-major values of the catalog's ``modelRotation``, or None.
        light_sources: a lamp's light sources.
        movable: the catalog's "movable" flag (False for built-in things).
        library: the library (``.sh3f`` file name without suffix, or ``"SweetHome3D"`` for the jar).
        archive: the zip / jar file; model_path: the OBJ member inside it.
        creator: the model's author; licence: its licence.
    """

    key: str
    name: str
    category: str
    tags: tuple[str, ...]
    kind: str
    width: float
    depth: float
    height: float
    elevation: float
    drop_on_top: float | None
    door_or_window: bool
    wall_thickness: float
    wall_distance: float
    has_cut_out_shape: bool
    model_rotation: tuple[float, ...] | None
    light_sources: tuple[LightSource, ...]
    movable: bool
    library: str
    archive: str
    model_path: str
    creator: str
    licence: str

    @property
    def size(self) -> tuple[float, float, float]:
        """``(width, depth, height)`` in metres."""
        return (self.width, self.depth, self.height)

    @property
    def wall_y_range(self) -> tuple[float, float]:
        """``(y0, y1)``: where its wall lies in the placement frame (doors and windows)."""
        y1 = self.depth / 2 - self.wall_distance * self.depth
        return (y1 - self.wall_thickness * self.depth, y1)


@dataclass(frozen=True)
class TextureAsset:
    """A texture (jar catalog: floor, wall, sky) or a photo (wallpaper packages).

    Attributes:
        key: unique ``"<library>/<id>"``.
        name: display name.
        category: ``"floor"``, ``"wall"``, ``"sky"`` … for jar textures, ``"photo"`` for photos.
        library: ``"SweetHome3D"``, ``"plasma-workspace-wallpapers"`` or ``"gnome-backgrounds"``.
        path: the jar, or the image file.
        member: the image inside the jar, or None for a file.
        width, height: physical size of one image tile in metres (jar textures), None for photos.
        pixel_size: ``(width, height)`` in pixels when known.
        creator: author; licence: licence.
    """

    key: str
    name: str
    category: str
    library: str
    path: str
    member: str | None
    width: float | None
    height: float | None
    pixel_size: tuple[int, int] | None
    creator: str
    licence: str


@dataclass(frozen=True)
class AssetIndex:
    """Every installed asset, sorted by key (same packages ⇒ same order).

    Attributes:
        models: furniture models.
        textures: jar textures (floor, wall, sky …).
        photos: wallpapers and backgrounds.
        sources: where they were found.
    """

    models: tuple[FurnitureModel, ...]
    textures: tuple[TextureAsset, ...]
    photos: tuple[TextureAsset, ...]
    sources: "AssetSources"

    def by_kind(self, kind: str) -> list[FurnitureModel]:
        """The models of one kind (:data:`KINDS`), sorted by key.

        Raises:
            ValueError: ``kind`` is not one of :data:`KINDS`.
        """
        if kind not in KINDS:
            raise ValueError(f"unknown furniture kind {kind!r}; expected one of {', '.join(KINDS)}")
        return [m for m in self.models if m.kind == kind]

    def model(self, key: str) -> FurnitureModel:
        """The model with this key.

        Raises:
            KeyError: no such model.
        """
        try:
            return self._by_key[key]
        except KeyError:
            raise KeyError(f"no furniture model {key!r} in the asset index") from None

    @functools.cached_property
    def _by_key(self) -> dict[str, FurnitureModel]:
        return {m.key: m for m in self.models}

    def load(self, model: str | FurnitureModel, **kwargs: Any) -> LoadedModel:
        """:func:`load_model` of a model (or its key) with this index's jar for the default materials.

        Raises:
            KeyError: no model has that key.
        """
        model = self.model(model) if isinstance(model, str) else model
        return load_model(model, jar=self.sources.jar or "", **kwargs)

    def textures_in(self, category: str) -> list[TextureAsset]:
        """The jar textures of a category (``"floor"``, ``"wall"``, ``"sky"`` …), possibly empty."""
        return [t for t in self.textures if t.category == category.lower()]

    def require_textures(self, category: str) -> list[TextureAsset]:
        """Like :meth:`textures_in`, but an empty result is an error.

        Raises:
            AssetsMissing: no texture of that category is installed (the jar is missing).
        """
        found = self.textures_in(category)
        if not found:
            raise AssetsMissing(
                f"no {category.lower()} textures: they come from the sweethome3d package's jar, not found at "
                f"{', '.join(str(p) for p in jar_candidates(self.sources.root))}. {_JAR_HELP}"
            )
        return found

    def require_photos(self) -> list[TextureAsset]:
        """The photos, or an error when there are none.

        Raises:
            AssetsMissing: neither photo package is installed.
        """
        if not self.photos:
            raise AssetsMissing(
                f"no photos: install {' and '.join(PHOTO_PACKAGES)} ({self.sources.wallpapers_dir}, "
                f"{self.sources.backgrounds_dir} are empty). {_APT_HELP}"
            )
        return list(self.photos)


@dataclass(frozen=True, eq=False)
class ModelPart:
    """Triangles of a model that share one material, in the placement frame (metres).

    Attributes:
        vertices: (V, 3) float32.
        triangles: (T, 3) int32 indices into ``vertices``.
        uv: (V, 2) float32 texture coordinates (OBJ convention: v up, repeating), or None without a texture.
        normals: (V, 3) float32 unit shading normals, or None when the OBJ has none (use face normals).
        color: the MTL ``Kd`` (linear RGB); ``albedo = color · texture(uv)``.
        texture: (H, W, 3) uint8 RGB image (longer side ≤ the requested maximum), or None (missing or no image).
        alpha: (H, W) uint8 opacity of ``texture`` when its image has transparent texels (leaves, labels), else None.
        opacity: MTL ``d`` (or ``1 − Tr``), 1 = opaque.
        emissive: a hint that it glows (MTL ``illum 0`` or a bright ``Ke``): lamp bulbs, flames, screens.
        material: the MTL material name.
        texture_name: the texture's member in the archive (to share images between parts), or None.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray | None
    normals: np.ndarray | None
    color: tuple[float, float, float]
    texture: np.ndarray | None
    alpha: np.ndarray | None
    opacity: float
    emissive: bool
    material: str
    texture_name: str | None


@dataclass(frozen=True, eq=False)
class LoadedModel:
    """A model's meshes in its placement frame (see the module docstring).

    Attributes:
        model: the catalog entry.
        parts: one part per material, in order of first use in the OBJ file.
        missing_textures: texture files the MTL names that the archive lacks (those parts use ``color``).
    """

    model: FurnitureModel
    parts: tuple[ModelPart, ...]
    missing_textures: tuple[str, ...] = ()

    @property
    def n_triangles(self) -> int:
        """Total number of triangles."""
        return int(sum(len(p.triangles) for p in self.parts))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(3,) minimum and maximum corners over the vertices the triangles use."""
        used = [p.vertices[np.unique(p.triangles)] for p in self.parts if len(p.triangles)]
        if not used:
            return np.zeros(3), np.zeros(3)
        pts = np.concatenate(used)
        return pts.min(axis=0).astype(np.float64), pts.max(axis=0).astype(np.float64)


# ----------------------------------------------------------------------------------------------------------------
# Where the packages are


_APT_HELP = (
    "`make venv` installs them where apt is available; otherwise run "
    "`sudo apt-get install sweethome3d-furniture plasma-workspace-wallpapers gnome-backgrounds`. "
    "Set VIDEOMVS_ASSET_ROOT if they live under another prefix than /usr/share."
)
_JAR_HELP = (
    "`make venv` puts it at .venv/share/sweethome3d/sweethome3d.jar (it runs `apt-get download sweethome3d` and "
    "extracts the jar with `dpkg-deb -x`); or set VIDEOMVS_SH3D_JAR to a sweethome3d.jar."
)


@dataclass(frozen=True)
class AssetSources:
    """Where the asset packages are (any of them may be missing).

    Attributes:
        root: the prefix that replaces ``/usr/share``.
        furniture_dir: folder of the ``.sh3f`` libraries.
        jar: the sweethome3d jar, or None.
        wallpapers_dir: plasma wallpapers (``NAME/contents/images/*``).
        backgrounds_dir: gnome backgrounds (images).
        gnome_properties_dir: gnome ``*.xml`` background descriptions (names).
        gnome_copyright: gnome-backgrounds' copyright file (authors and licences).
    """

    root: Path
    furniture_dir: Path
    jar: Path | None
    wallpapers_dir: Path
    backgrounds_dir: Path
    gnome_properties_dir: Path
    gnome_copyright: Path


def asset_root() -> Path:
    """``$VIDEOMVS_ASSET_ROOT`` or ``/usr/share``: the prefix the packages are installed under."""
    return Path(os.environ.get("VIDEOMVS_ASSET_ROOT") or "/usr/share")


def jar_candidates(root: Path | None = None) -> list[Path]:
    """Where the sweethome3d jar is looked for, in order.

    Args:
        root: the package prefix (default :func:`asset_root`).

    Returns:
        ``$VIDEOMVS_SH3D_JAR`` (when set), ``<sys.prefix>/share/sweethome3d/sweethome3d.jar`` (where ``make venv``
        puts it) and ``<root>/sweethome3d/sweethome3d.jar`` (the package itself).
    """
    root = asset_root() if root is None else Path(root)
    found = [Path(os.environ["VIDEOMVS_SH3D_JAR"])] if os.environ.get("VIDEOMVS_SH3D_JAR") else []
    return found + [Path(sys.prefix) / "share/sweethome3d/sweethome3d.jar", root / "sweethome3d/sweethome3d.jar"]


def find_sources(root: str | os.PathLike | None = None, jar: str | os.PathLike | None = None) -> AssetSources:
    """Locate the asset packages.

    Args:
        root: the prefix replacing ``/usr/share`` (default ``$VIDEOMVS_ASSET_ROOT`` or ``/usr/share``).
        jar: the sweethome3d jar (default: the first existing of :func:`jar_candidates`).

    Returns:
        The paths; missing ones are kept (the index is then smaller), except ``jar`` which is None when not found.
    """
    root = asset_root() if root is None else Path(root)
    if jar is None:
        jar_path = next((p for p in jar_candidates(root) if p.is_file()), None)
    else:
        jar_path = Path(jar) if Path(jar).is_file() else None
    return AssetSources(
        root=root,
        furniture_dir=root / "sweethome3d/furniture",
        jar=jar_path,
        wallpapers_dir=root / "wallpapers",
        backgrounds_dir=root / "backgrounds/gnome",
        gnome_properties_dir=root / "gnome-background-properties",
        gnome_copyright=root / "doc/gnome-backgrounds/copyright",
    )


def cache_dir() -> Path:
    """The user cache folder: ``$VIDEOMVS_CACHE``, else ``$XDG_CACHE_HOME/videomvs``, else ``~/.cache/videomvs``."""
    if os.environ.get("VIDEOMVS_CACHE"):
        return Path(os.environ["VIDEOMVS_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "videomvs"


_user_cache_dir = cache_dir  # the functions below have a ``cache_dir`` argument


def _libraries(sources: AssetSources) -> list[Path]:
    """The ``.sh3f`` files, sorted."""
    if not sources.furniture_dir.is_dir():
        return []
    return sorted(p for p in sources.furniture_dir.iterdir() if p.suffix == ".sh3f" and p.is_file())


def _missing_furniture_message(sources: AssetSources) -> str:
    return (
        f"--world rooms needs the SweetHome3D furniture libraries of the Debian package {FURNITURE_PACKAGE}: no "
        f"*.sh3f file in {sources.furniture_dir}. {_APT_HELP} Floor and wall textures come from the sweethome3d "
        f"package's jar: {_JAR_HELP} Photos come from {' and '.join(PHOTO_PACKAGES)}."
    )


# ----------------------------------------------------------------------------------------------------------------
# Java properties


_ESCAPES = {"t": "\t", "n": "\n", "r": "\r", "f": "\f"}
_ESCAPE_RE = re.compile(r"\\(u[0-9a-fA-F]{4}|.)", re.S)


def _unescape(text: str) -> str:
    def repl(m: re.Match) -> str:
        s = m.group(1)
        return chr(int(s[1:], 16)) if len(s) == 5 and s[0] == "u" else _ESCAPES.get(s, s)

    return _ESCAPE_RE.sub(repl, text)


def parse_properties(data: bytes) -> dict[str, str]:
    """Parse a Java ``.properties`` file (ISO-8859-1 with ``\\uXXXX`` escapes, ``\\`` line continuations).

    Args:
        data: the file's bytes.

    Returns:
        ``{key: value}`` with escapes resolved.
    """
    out: dict[str, str] = {}
    lines = data.decode("latin-1").splitlines()
    i = 0
    while i < len(lines):
        line = lines[i].lstrip()
        i += 1
        if not line or line[0] in "#!":
            continue
        while _ends_with_continuation(line) and i < len(lines):
            line = line[:-1] + lines[i].lstrip()
            i += 1
        m = re.match(r"((?:\\.|[^\\=:\s])*)\s*[=:\s]?\s*(.*)$", line, re.S)
        if m:
            out[_unescape(m.group(1))] = _unescape(m.group(2))
    return out


def _ends_with_continuation(line: str) -> bool:
    n = len(line) - len(line.rstrip("\\"))
    return n % 2 == 1


# ----------------------------------------------------------------------------------------------------------------
# Catalogs → records


def _float(props: dict[str, str], key: str, default: float | None = None) -> float | None:
    value = props.get(key, "").strip()
    if not value:
        return default
    try:
        return float(value)
    except ValueError:
        return default


def _entry_numbers(props: dict[str, str]) -> list[int]:
    """The entry numbers ``N`` of a catalog's ``name#N`` keys, ascending."""
    return sorted(int(m.group(1)) for k in props if (m := re.fullmatch(r"name#(\d+)", k)))


def _floats(value: str) -> list[float]:
    return [float(v) for v in value.split()] if value.strip() else []


def _light_sources(props: dict[str, str], n: int, w: float, d: float) -> tuple[LightSource, ...]:
    """Light sources of entry ``n`` in the placement frame.

    The catalog gives centimetres from the model's left side, **front** and bottom (checked on the data: with
    ``y`` from the front the sources of the asymmetric desk lamps, track lights and wall lamps sit in their shades;
    from the back they float in the air).
    """
    xs, ys, zs = (_floats(props.get(f"lightSource{c}#{n}", "")) for c in "XYZ")
    colors = props.get(f"lightSourceColor#{n}", "").split()
    diameters = _floats(props.get(f"lightSourceDiameter#{n}", ""))
    out = []
    for i, (x, y, z) in enumerate(zip(xs, ys, zs)):
        rgb = (1.0, 1.0, 1.0)
        if i < len(colors) and re.fullmatch(r"#[0-9a-fA-F]{6}", colors[i]):
            rgb = tuple(int(colors[i][1 + 2 * k : 3 + 2 * k], 16) / 255.0 for k in range(3))  # type: ignore[assignment]
        diameter = diameters[i] / 100 if i < len(diameters) else None
        out.append(LightSource((x / 100 - w / 2, y / 100 - d / 2, z / 100), rgb, diameter))
    return tuple(out)


def _catalog_entry(
    props: dict[str, str], n: int, *, library: str, archive: Path, licence: str
) -> FurnitureModel | None:
    """Entry ``n`` of a furniture catalog (key ``"<library>/<id>"``), or None when its size is unusable."""
    w, d, h = (_float(props, f"{k}#{n}") for k in ("width", "depth", "height"))
    if not w or not d or not h or min(w, d, h) <= 0:
        return None
    w, d, h = w / 100, d / 100, h / 100
    model_path = props.get(f"model#{n}", "").strip().lstrip("/")
    ident = props.get(f"id#{n}", "").split("#")[-1].strip() or posixpath.splitext(posixpath.basename(model_path))[0]
    drop = _float(props, f"dropOnTopElevation#{n}")
    door = props.get(f"doorOrWindow#{n}", "false").strip().lower() == "true"
    thickness = _float(props, f"doorOrWindowWallThickness#{n}")
    rotation = _floats(props.get(f"modelRotation#{n}", ""))
    name = props[f"name#{n}"].strip()
    category = props.get(f"category#{n}", "").strip()
    tags = tuple(t.strip() for t in props.get(f"tags#{n}", "").split(",") if t.strip())
    elevation = (_float(props, f"elevation#{n}", 0.0) or 0.0) / 100
    return FurnitureModel(
        key=f"{library}/{ident}",
        name=name,
        category=category,
        tags=tags,
        kind=classify(name, category, tags, (w, d, h), elevation, door),
        width=w,
        depth=d,
        height=h,
        elevation=elevation,
        drop_on_top=h if drop is None else (None if drop < 0 else drop / 100),
        door_or_window=door,
        wall_thickness=1.0 if thickness is None else thickness / 100 / d,
        wall_distance=(_float(props, f"doorOrWindowWallDistance#{n}", 0.0) or 0.0) / 100 / d,
        has_cut_out_shape=bool(props.get(f"doorOrWindowCutOutShape#{n}", "").strip()),
        model_rotation=tuple(rotation) if len(rotation) == 9 else None,
        light_sources=_light_sources(props, n, w, d),
        movable=props.get(f"movable#{n}", "true").strip().lower() == "true",
        library=library,
        archive=str(archive),
        model_path=model_path,
        creator=props.get(f"creator#{n}", "").strip() or "eTeks",
        licence=licence,
    )


def _catalog_models(
    props: dict[str, str], *, library: str, archive: Path, licence: str, names: set[str]
) -> list[FurnitureModel]:
    """The entries of one furniture catalog.

    Args:
        props: the parsed catalog.
        library: library name (key prefix).
        archive: the zip / jar the models are in.
        licence: licence of the library.
        names: the archive's member names (entries whose model is missing are dropped).

    Returns:
        The models in catalog order; a repeated id gets the model path as key instead.
    """
    models: dict[str, FurnitureModel] = {}
    for n in _entry_numbers(props):
        m = _catalog_entry(props, n, library=library, archive=archive, licence=licence)
        if m is None or m.model_path not in names:
            continue
        if m.key in models:
            m = dataclasses.replace(m, key=f"{library}/{posixpath.splitext(m.model_path)[0].replace('/', '_')}")
        models[m.key] = m
    return list(models.values())


_BLENDSWAP_AUTHOR = re.compile(r'Thank you for downloading ".*?" by (.+)')


def _blendswap_author(zf: zipfile.ZipFile, model_path: str, names: set[str]) -> str | None:
    """The author named in a BlendSwap model folder's ``BLENDSWAP_LICENSE.txt``, or None."""
    member = posixpath.join(posixpath.dirname(model_path), "BLENDSWAP_LICENSE.txt")
    if member not in names:
        return None
    m = _BLENDSWAP_AUTHOR.search(zf.read(member).decode("utf-8", "replace"))
    author = m.group(1).strip() if m else ""
    return author if author and author.lower() != "anonymous" else None


def _library_models(path: Path) -> list[FurnitureModel]:
    """The models of one ``.sh3f`` library (an unreadable file gives none)."""
    library = path.stem
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            if _CATALOG not in names:
                return []
            props = parse_properties(zf.read(_CATALOG))
            licence = LIBRARY_LICENCES.get(library) or props.get("license", "").strip() or "unknown"
            models = _catalog_models(props, library=library, archive=path, licence=licence, names=names)
            for i, m in enumerate(models):
                if m.creator.lower() in _GENERIC_CREATORS:
                    author = _blendswap_author(zf, m.model_path, names)
                    models[i] = dataclasses.replace(m, creator=author or m.creator)
            return models
    except (OSError, zipfile.BadZipFile):
        return []


def _jar_models(jar: Path) -> list[FurnitureModel]:
    """The jar's default catalog models."""
    try:
        with zipfile.ZipFile(jar) as zf:
            names = set(zf.namelist())
            if _JAR_FURNITURE not in names:
                return []
            props = parse_properties(zf.read(_JAR_FURNITURE))
    except (OSError, zipfile.BadZipFile):
        return []
    return _catalog_models(props, library=JAR_LIBRARY, archive=jar, licence=LIBRARY_LICENCES[JAR_LIBRARY], names=names)


def _jar_textures(jar: Path) -> list[TextureAsset]:
    """The jar's texture catalog (floor, wall, sky …)."""
    try:
        with zipfile.ZipFile(jar) as zf:
            names = set(zf.namelist())
            if _JAR_TEXTURES not in names:
                return []
            props = parse_properties(zf.read(_JAR_TEXTURES))
    except (OSError, zipfile.BadZipFile):
        return []
    out: dict[str, TextureAsset] = {}
    for n in _entry_numbers(props):
        member = props.get(f"image#{n}", "").strip().lstrip("/")
        w, h = _float(props, f"width#{n}"), _float(props, f"height#{n}")
        if member not in names or not w or not h:
            continue
        ident = props.get(f"id#{n}", "").split("#")[-1].strip() or posixpath.basename(member)
        key = f"{JAR_LIBRARY}/{ident}"
        out[key] = TextureAsset(
            key=key,
            name=props[f"name#{n}"].strip(),
            category=props.get(f"category#{n}", "").strip().lower(),
            library=JAR_LIBRARY,
            path=str(jar),
            member=member,
            width=w / 100,
            height=h / 100,
            pixel_size=None,
            creator=props.get(f"creator#{n}", "").strip() or "eTeks",
            licence=LIBRARY_LICENCES[JAR_LIBRARY],
        )
    return list(out.values())


# ----------------------------------------------------------------------------------------------------------------
# Classification (the table in the module docstring)


def _has(name: str, *terms: str) -> bool:
    """Whether any term (a word or a phrase) occurs as whole words in ``name`` (lower case)."""
    return any(re.search(rf"(?<![a-z]){re.escape(t)}(?![a-z])", name) for t in terms)


_OTHER_CATEGORIES = {"characters", "vehicles", "staircases", "exterior"}
_OTHER_NAMES = (
    "radiator", "heater", "fireplace", "furnace", "chimney", "hanger", "hanging clothes", "clothes rack",
    "elevator", "escalator", "swimming pool", "jacuzzi", "mannequin", "sliding doors", "curtain", "curtains",
    "blind", "shutter", "railing", "fence", "pool table", "football table", "table tennis", "billiard",
    "wheelchair", "workbench", "safe", "water cooler", "air conditioning", "smoke detector", "intercom",
    "cctv", "surveillance", "emergency sign", "number lock", "sleeping bag", "air mattress", "crate",
    "barrel", "pallet", "shipping container", "stroller", "step ladder", "ladder", "punching ball",
    "white board", "whiteboard", "clothes horse", "mower", "screen",
)  # fmt: skip
_NOT_SMALL = (
    "trash", "trashcan", "dustbin", "bin", "potty", "extinguisher", "umbrella", "broom", "shovel", "basket",
    "cone", "slippers", "sneakers", "shoes", "bootie", "mocassin", "suitcase", "briefcase", "locker",
    "tricycle", "skateboard", "mower", "wood logs", "letters box", "mailbox", "cardboard box", "coathanger",
)  # fmt: skip
_BATHROOM_NAMES = (
    "toilet", "toilets", "bath", "bathtub", "shower", "washbasin", "lavatory", "urinal", "bidet", "vanity",
)  # fmt: skip
_PLANT_NAMES = (
    "plant", "plants", "flower", "flowers", "tulip", "tulips", "lily", "orchid", "orchids", "cactus", "yucca",
    "bamboo", "spathiphyllum", "ficus", "bonsai", "fern", "christmas tree", "tree",
)  # fmt: skip


def classify(
    name: str,
    category: str,
    tags: Sequence[str],
    size: tuple[float, float, float],
    elevation: float,
    door_or_window: bool,
) -> str:
    """This project's kind of a catalog entry (the table in the module docstring).

    Args:
        name: catalog name (English).
        category: catalog category.
        tags: catalog tags.
        size: ``(width, depth, height)`` in metres.
        elevation: default elevation in metres.
        door_or_window: the catalog's ``doorOrWindow`` flag.

    Returns:
        One of :data:`KINDS`.
    """
    n, cat = name.lower(), category.lower()
    tag = {t.lower() for t in tags}
    w, d, h = size
    top = max(size)
    if (
        cat in _OTHER_CATEGORIES
        or tag & {"human", "people", "car"}
        or top > 4.0
        or (cat == "lights" and tag & {"outdoor", "exterior"})
        or (tag & {"sport", "fitness", "game"} and top > 0.6)
        or tag & {"electricity", "electrical", "outlet", "socket", "heating"}
    ):
        return "other"
    if door_or_window or cat == "doors and windows":
        if _has(n, "window") and not _has(n, "shutter", "blind"):
            return "window"
        if _has(n, "door") and not _has(n, "garage", "elevator") and w <= 2.0:
            return "door"
        return "other"
    if cat == "lights":
        return _classify_light(n, tag, h, elevation)
    if _has(n, *_OTHER_NAMES):
        return "other"
    if _has(n, "rug", "carpet", "mat", "doormat", "bathmat", "tatami"):
        return "rug"
    if cat == "bathroom" or _has(n, *_BATHROOM_NAMES):
        return "small" if top <= 0.3 and elevation < 0.05 else "bathroom"
    if _has(n, *_PLANT_NAMES) or tag & {"plant", "flowers"}:
        return "plant"
    if _has(n, "sofa", "couch", "settee", "loveseat") and not _has(n, "opened"):
        return "sofa"
    if _has(n, "bed", "beds", "crib", "futon", "cradle", "convertible sofa"):
        return "bed"
    if _has(n, "armchair", "puff", "pouf", "ottoman", "recliner"):
        return "armchair"
    if _has(n, "chair", "chairs", "stool", "stools", "bench", "seat"):
        return "chair"
    if cat == "kitchen" or _has(n, "kitchen"):
        kind = _classify_kitchen(n, (w, d, h), elevation)
        if kind:
            return kind
    kind = _classify_furniture(n, tag, h)
    if kind:
        return kind
    if _has(n, "frame", "picture", "painting", "poster", "mirror", "clock", "dart game", "tv", "television"):
        if elevation >= 0.5 or _has(n, "wall", "cuckoo"):
            return "wall_decor"
    if _has(n, "wall hanger", "cuckoo"):
        return "wall_decor"
    if elevation < 0.05 and _has(n, "tv", "television"):
        return "small"
    if elevation < 0.05 and top <= 0.6 and not _has(n, *_NOT_SMALL) and not tag & {"shoes", "trash", "security"}:
        return "small"
    return "other"


def _classify_light(n: str, tag: set[str], h: float, elevation: float) -> str:
    if _has(n, "light source", "outdoor"):
        return "other"
    if _has(n, "wall", "spotlight"):
        return "wall_decor"
    if _has(n, "ceiling", "pendant", "hanging", "chandelier", "fluorescent", "track") or tag & {"ceiling"}:
        return "ceiling_lamp"
    if elevation >= 1.2:
        return "ceiling_lamp"
    if _has(n, "candle", "flashlight"):
        return "small"
    return "lamp" if h >= 1.0 else "table_lamp"


def _classify_kitchen(n: str, size: tuple[float, float, float], elevation: float) -> str | None:
    """Kitchen kinds, ``"other"`` for big appliances that fit none, or None to go on with the general rules."""
    w, d, h = size
    cabinet = _has(n, "cabinet", "cupboard", "cabinets")
    if _has(n, "cooktop", "hob", "induction cooker"):
        return "other"
    if _has(n, "hood"):
        return "kitchen_upper"
    if cabinet and (_has(n, "upper") or elevation >= 1.0):
        return "kitchen_upper"
    if _has(n, "fridge", "refrigerator", "freezer"):
        return "kitchen_tall" if h >= 1.2 else "kitchen_lower"
    if cabinet and (_has(n, "high", "tall") or h >= 1.5):
        return "kitchen_tall"
    lower = cabinet or _has(
        n, "sink", "island", "cooker", "stove", "oven", "dishwasher", "washing machine", "washer", "dryer", "drawers"
    )
    if lower and 0.6 <= h <= 1.3 and d >= 0.4:
        return "kitchen_lower"
    if max(size) > 0.6 or (lower and max(size) > 0.45):
        return "other"
    return None


def _classify_furniture(n: str, tag: set[str], h: float) -> str | None:
    """Desks, dressers, tables, shelves, wardrobes, or None."""
    if _has(n, "desk", "technical table", "drafting table"):
        return "desk"
    if _has(n, "bedside", "nightstand", "changing table", "dressing table"):
        return "dresser"
    if _has(n, "coffee table"):
        return "coffee_table"
    if _has(n, "table", "tables") and not _has(n, "fan"):
        return "coffee_table" if h < 0.6 else "table"
    if _has(n, "bookcase", "bookshelf", "bookshelves", "shelves", "shelf", "shelving", "glass door cabinet"):
        return "shelf"
    if tag & {"shelves", "bookcase", "shelf"} and h >= 1.0:
        return "shelf"
    if _has(n, "wardrobe", "closet", "armoire", "cupboard"):
        return "wardrobe"
    if _has(
        n, "chest", "dresser", "drawer", "drawers", "cabinet", "sideboard", "commode", "tv unit", "tv stand",
        "trunk", "trunck", "buffet",
    ):  # fmt: skip
        return "dresser"
    return None


# ----------------------------------------------------------------------------------------------------------------
# Photos


def _image_size(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` read from a PNG / JPEG / WebP header, or None."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(64 * 1024)
    except OSError:
        return None
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24:
        return struct.unpack(">II", head[16:24])
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        chunk = head[12:16]
        if chunk == b"VP8X" and len(head) >= 30:
            return (int.from_bytes(head[24:27], "little") + 1, int.from_bytes(head[27:30], "little") + 1)
        if chunk == b"VP8 " and len(head) >= 30:
            return (struct.unpack("<H", head[26:28])[0] & 0x3FFF, struct.unpack("<H", head[28:30])[0] & 0x3FFF)
        if chunk == b"VP8L" and len(head) >= 25:
            bits = int.from_bytes(head[21:25], "little")
            return ((bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1)
        return None
    if head[:2] == b"\xff\xd8":
        i = 2
        while i + 9 < len(head):
            if head[i] != 0xFF:
                i += 1
                continue
            marker = head[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
                i += 1 if marker == 0xFF else 2
                continue
            length = struct.unpack(">H", head[i + 2 : i + 4])[0]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                hh, ww = struct.unpack(">HH", head[i + 5 : i + 9])
                return (ww, hh)
            i += 2 + length
    return None


def _plasma_metadata(folder: Path) -> tuple[str, str, str]:
    """``(name, author, licence)`` of a plasma wallpaper folder (``metadata.json`` or ``metadata.desktop``)."""
    name, author, licence = folder.name, "KDE", "unknown"
    meta_json, meta_desktop = folder / "metadata.json", folder / "metadata.desktop"
    try:
        if meta_json.is_file():
            plugin = json.loads(meta_json.read_text(encoding="utf-8")).get("KPlugin", {})
            name = plugin.get("Name") or name
            authors = [a.get("Name") for a in plugin.get("Authors", []) if a.get("Name")]
            author = ", ".join(authors) or author
            licence = plugin.get("License") or licence
        elif meta_desktop.is_file():
            for line in meta_desktop.read_text(encoding="utf-8", errors="replace").splitlines():
                key, _, value = line.partition("=")
                if key == "Name":
                    name = value.strip() or name
                elif key == "X-KDE-PluginInfo-Author":
                    author = value.strip() or author
                elif key == "X-KDE-PluginInfo-License":
                    licence = value.strip() or licence
    except (OSError, ValueError):
        pass
    return name, author, licence


def _pick_resolution(images: list[Path]) -> tuple[Path, tuple[int, int] | None]:
    """One image of a wallpaper: the smallest landscape one at least 1024 px wide, else the largest."""
    sized = []
    for p in images:
        m = re.fullmatch(r"(\d+)x(\d+)", p.stem)
        size = (int(m.group(1)), int(m.group(2))) if m else _image_size(p)
        sized.append((p, size))
    landscape = [(p, s) for p, s in sized if s and s[0] >= s[1]] or [(p, s) for p, s in sized if s] or sized
    wide = sorted((s, str(p), p) for p, s in landscape if s and s[0] >= 1024)
    if wide:
        s, _, p = wide[0]
        return p, s
    best = max(landscape, key=lambda ps: ((ps[1] or (0, 0))[0] * (ps[1] or (0, 0))[1], str(ps[0])))
    return best


def _plasma_photos(folder: Path) -> list[TextureAsset]:
    """One photo per plasma wallpaper."""
    if not folder.is_dir():
        return []
    out = []
    for wallpaper in sorted(p for p in folder.iterdir() if p.is_dir()):
        images_dir = wallpaper / "contents/images"
        if not images_dir.is_dir():
            continue
        images = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES and p.is_file())
        if not images:
            continue
        path, size = _pick_resolution(images)
        name, author, licence = _plasma_metadata(wallpaper)
        out.append(_photo(PLASMA_LIBRARY, wallpaper.name, name, path, size, author, licence))
    return out


def _photo(library: str, ident: str, name: str, path: Path, size: tuple[int, int] | None, author: str,
           licence: str) -> TextureAsset:
    """A photo's index entry (no physical size)."""
    return TextureAsset(key=f"{library}/{ident}", name=name, category="photo", library=library, path=str(path),
                        member=None, width=None, height=None, pixel_size=size, creator=author, licence=licence)


def _gnome_credits(copyright_file: Path) -> list[tuple[str, str, str]]:
    """``(file pattern, author, licence)`` from gnome-backgrounds' copyright file (its "Image Authors" list)."""
    try:
        text = copyright_file.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return []
    out: list[tuple[str, str, str]] = []
    pending: list[str] = []
    author = ""
    for line in text.splitlines():
        s = line.strip()
        m = re.match(r"-\s+(\S+?):?$", s)
        if m and not s.startswith("- Jakub Steiner") and ("." in m.group(1) or "*" in m.group(1)):
            if author:
                pending, author = [], ""
            pending.append(m.group(1))
        elif s.startswith("Copyright") and pending:
            author = re.sub(r"^Copyright\s*(©|\(c\))?\s*[\d, -]*", "", s).split("<")[0].strip()
        elif s.startswith("Licensed under") and pending:
            out += [(p, author, _licence_id(s)) for p in pending]
            pending, author = [], ""
    return out


def _licence_id(text: str) -> str:
    """``"Licensed under Creative Commons Attribution-ShareAlike 3.0 License."`` → ``"CC-BY-SA-3.0"``."""
    m = re.search(r"Attribution(-ShareAlike)?\s+([\d.]+)", text)
    if m:
        return f"CC-BY{'-SA' if m.group(1) else ''}-{m.group(2)}"
    return text.replace("Licensed under", "").strip(" .")


def _gnome_names(properties_dir: Path) -> dict[str, str]:
    """``{image file name: display name}`` from the gnome ``*.xml`` descriptions."""
    names: dict[str, str] = {}
    if not properties_dir.is_dir():
        return names
    for xml in sorted(properties_dir.glob("*.xml")):
        try:
            text = xml.read_text(encoding="utf-8", errors="replace")
        except OSError:
            continue
        for block in re.findall(r"<wallpaper.*?</wallpaper>", text, re.S):
            m = re.search(r"<name>(.*?)</name>", block, re.S)
            if not m:
                continue
            for f in re.findall(r"<filename(?:-dark)?>(.*?)</filename(?:-dark)?>", block, re.S):
                names[Path(f.strip()).name] = m.group(1).strip()
    return names


def _gnome_photos(sources: AssetSources) -> list[TextureAsset]:
    """Every raster gnome background (SVGs are skipped)."""
    folder = sources.backgrounds_dir
    if not folder.is_dir():
        return []
    credits = _gnome_credits(sources.gnome_copyright)
    names = _gnome_names(sources.gnome_properties_dir)
    out = []
    for path in sorted(p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES and p.is_file()):
        size = _image_size(path)
        if size is not None and max(size) < _MIN_PHOTO_SIDE:  # pattern tiles, not pictures
            continue
        author, licence = "GNOME backgrounds contributors", f"GPL-2+ (see {sources.gnome_copyright})"
        for pattern, a, lic in credits:
            if fnmatch.fnmatch(path.name, pattern) or fnmatch.fnmatch(path.stem, pattern):
                author, licence = a or author, lic or licence
                break
        variant = {"-l": " (light)", "-d": " (dark)"}.get(path.stem[-2:], "")
        out.append(_photo(GNOME_LIBRARY, path.stem, names.get(path.name, path.stem) + variant, path, size, author,
                          licence))
    return out


# ----------------------------------------------------------------------------------------------------------------
# The index and its cache


def _stat_entry(path: Path) -> list[Any]:
    try:
        st = path.stat()
        return [str(path), st.st_size, st.st_mtime_ns]
    except OSError:
        return [str(path), None, None]


def _photo_files(sources: AssetSources) -> list[Path]:
    files: list[Path] = []
    if sources.wallpapers_dir.is_dir():
        for d in sorted(sources.wallpapers_dir.iterdir()):
            files += sorted(d.glob("metadata.*")) + sorted((d / "contents/images").glob("*"))
    if sources.backgrounds_dir.is_dir():
        files += sorted(sources.backgrounds_dir.iterdir())
    if sources.gnome_properties_dir.is_dir():
        files += sorted(sources.gnome_properties_dir.glob("*.xml"))
    return files + [sources.gnome_copyright]


def fingerprint(sources: AssetSources) -> list[Any]:
    """What the index depends on: the format version and each source file's path, size and mtime."""
    files = _libraries(sources) + ([sources.jar] if sources.jar else []) + _photo_files(sources)
    return [INDEX_VERSION, str(sources.root)] + [_stat_entry(p) for p in files]


def _build_index(sources: AssetSources) -> dict[str, list[dict]]:
    """Parse every catalog and photo folder (the slow path of :func:`load_index`)."""
    models: list[FurnitureModel] = []
    for lib in _libraries(sources):
        models += _library_models(lib)
    textures: list[TextureAsset] = []
    if sources.jar:
        models += _jar_models(sources.jar)
        textures += _jar_textures(sources.jar)
    photos = _plasma_photos(sources.wallpapers_dir) + _gnome_photos(sources)
    return {
        "models": [dataclasses.asdict(m) for m in sorted(models, key=lambda m: m.key)],
        "textures": [dataclasses.asdict(t) for t in sorted(textures, key=lambda t: t.key)],
        "photos": [dataclasses.asdict(p) for p in sorted(photos, key=lambda p: p.key)],
    }


def _model_from_json(d: dict) -> FurnitureModel:
    d = dict(d)
    d["tags"] = tuple(d["tags"])
    d["model_rotation"] = None if d["model_rotation"] is None else tuple(d["model_rotation"])
    d["light_sources"] = tuple(
        LightSource(tuple(s["position"]), tuple(s["color"]), s["diameter"])  # type: ignore[arg-type]
        for s in d["light_sources"]
    )
    return FurnitureModel(**d)


def _texture_from_json(d: dict) -> TextureAsset:
    d = dict(d)
    d["pixel_size"] = None if d["pixel_size"] is None else tuple(d["pixel_size"])
    return TextureAsset(**d)


def _index_from_json(data: dict, sources: AssetSources) -> AssetIndex:
    return AssetIndex(
        models=tuple(_model_from_json(m) for m in data["models"]),
        textures=tuple(_texture_from_json(t) for t in data["textures"]),
        photos=tuple(_texture_from_json(p) for p in data["photos"]),
        sources=sources,
    )


def index_cache_path(sources: AssetSources, cache: Path | None = None, fp: list[Any] | None = None) -> Path:
    """The index cache file for these sources: ``<cache>/assets/index-<hash of the fingerprint>.json``."""
    digest = hashlib.sha1(json.dumps(fingerprint(sources) if fp is None else fp).encode()).hexdigest()[:16]
    return (_user_cache_dir() if cache is None else Path(cache)) / "assets" / f"index-{digest}.json"


def load_index(
    *,
    rebuild: bool = False,
    cache_dir: str | os.PathLike | None = None,
    sources: AssetSources | None = None,
) -> AssetIndex:
    """The index of installed assets, from the cache when the packages have not changed.

    Args:
        rebuild: ignore the cache file and parse everything again.
        cache_dir: the cache folder (default :func:`cache_dir`).
        sources: where the packages are (default :func:`find_sources`).

    Returns:
        The index (models, textures and photos sorted by key).

    Raises:
        AssetsMissing: the furniture package is not installed (no ``.sh3f`` file).
    """
    sources = find_sources() if sources is None else sources
    if not _libraries(sources):
        raise AssetsMissing(_missing_furniture_message(sources))
    fp = fingerprint(sources)
    path = index_cache_path(sources, None if cache_dir is None else Path(cache_dir), fp)
    if not rebuild and path.is_file():
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError, AttributeError):
            data = json.loads(path.read_text(encoding="utf-8"))
            if data["fingerprint"] == fp:
                return _index_from_json(data, sources)
    data = {"fingerprint": fp, **_build_index(sources)}
    with contextlib.suppress(OSError):  # a read-only cache folder only costs speed
        write_json_atomic(path, data)
    return _index_from_json(data, sources)


# ----------------------------------------------------------------------------------------------------------------
# OBJ / MTL


@dataclass
class _Material:
    name: str
    kd: tuple[float, float, float] = _DEFAULT_KD
    opacity: float = 1.0
    illum: int = 2
    ke: tuple[float, float, float] = (0.0, 0.0, 0.0)
    map_kd: str | None = None
    map_d: str | None = None


def _map_file(rest: str) -> str:
    """The file name of an MTL ``map_*`` statement, without its ``-option value…`` prefix."""
    tokens = rest.split()
    i = 0
    while i < len(tokens) and tokens[i].startswith("-") and len(tokens) - i > 1:
        i += 1
        while i < len(tokens) - 1 and re.fullmatch(r"[-+]?[\d.]+(e[-+]?\d+)?|on|off", tokens[i], re.I):
            i += 1
    return " ".join(tokens[i:])


def parse_mtl(text: str, materials: dict[str, _Material] | None = None) -> dict[str, _Material]:
    """Parse MTL text into ``{name: material}`` (``Kd``, ``d`` / ``Tr``, ``illum``, ``Ke``, ``map_Kd``, ``map_d``).

    Args:
        text: the MTL file.
        materials: a dictionary to add to (it is updated and returned).
    """
    materials = {} if materials is None else materials
    cur: _Material | None = None
    for raw in text.splitlines():
        parts = raw.strip().split(None, 1)
        if not parts:
            continue
        key, rest = parts[0], (parts[1] if len(parts) > 1 else "").strip()
        if key == "newmtl":
            cur = materials[rest] = _Material(rest)
        elif cur is None:
            continue
        try:
            if key == "Kd":
                v = [float(x) for x in rest.split()[:3]]
                cur.kd = (v[0], v[0], v[0]) if len(v) == 1 else (v[0], v[1], v[2])
            elif key == "Ke":
                v = [float(x) for x in rest.split()[:3]]
                cur.ke = (v[0], v[0], v[0]) if len(v) == 1 else (v[0], v[1], v[2])
            elif key == "d":
                cur.opacity = min(1.0, max(0.0, float(rest.split()[-1])))
            elif key == "Tr":
                cur.opacity = min(1.0, max(0.0, 1.0 - float(rest.split()[-1])))
            elif key == "illum":
                cur.illum = int(float(rest.split()[0]))
            elif key == "map_Kd":
                cur.map_kd = _map_file(rest) or None
            elif key == "map_d":
                cur.map_d = _map_file(rest) or None
        except (ValueError, IndexError):
            continue
    return materials


_default_materials_lock = threading.Lock()
_default_materials: dict[str, dict[str, _Material]] = {}


def _jar_default_materials(jar: str | None) -> dict[str, _Material]:
    """The Java3D default materials (``white``, ``flblonde`` …) SweetHome3D's OBJ loader knows, read from the jar.

    They are a string constant of ``OBJLoader.class``; the jar's own models name them without an MTL file.
    """
    if not jar:
        return {}
    with _default_materials_lock:
        if jar not in _default_materials:
            found: dict[str, _Material] = {}
            with contextlib.suppress(OSError, KeyError, zipfile.BadZipFile, struct.error):
                with zipfile.ZipFile(jar) as zf:
                    data = zf.read(_JAR_OBJ_LOADER)
                start = data.find(b"newmtl ")
                if start >= 3 and data[start - 3] == 1:  # CONSTANT_Utf8: tag, u2 length, bytes
                    length = struct.unpack(">H", data[start - 2 : start])[0]
                    found = parse_mtl(data[start : start + length].decode("utf-8", "replace"))
            _default_materials[jar] = found
        return _default_materials[jar]


@dataclass
class _ObjData:
    """Raw OBJ arrays: ``corners`` are (N, 3) 0-based (v, vt, vn) indices (-1 = absent), ``faces`` fan-triangulated."""

    v: np.ndarray
    vt: np.ndarray
    vn: np.ndarray
    corners: np.ndarray
    triangles: np.ndarray  # (T, 3) indices into corners
    triangle_material: np.ndarray  # (T,) indices into materials
    materials: list[str]
    mtllibs: list[str]
    line_vertices: np.ndarray  # vertex indices used by "l" statements (they count in SweetHome3D's bounds)


def _parse_floats(lines: list[str], width: int) -> np.ndarray:
    """(N, width) float64 from statement bodies (extra values such as ``w`` or vertex colours are dropped)."""
    if not lines:
        return np.zeros((0, width))
    flat = np.array(" ".join(lines).split(), dtype=np.float64)
    if flat.size == width * len(lines):
        return flat.reshape(-1, width)
    rows = []
    for s in lines:
        vals = [float(x) for x in s.split()[:width]]
        rows.append(vals + [0.0] * (width - len(vals)))
    return np.array(rows, dtype=np.float64)


def _starts(counts: np.ndarray) -> np.ndarray:
    """Exclusive prefix sums: where each run of ``counts`` begins."""
    return np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64) if len(counts) else np.zeros(0, np.int64)


def _face_format(token: str) -> int:
    """0: ``v``, 1: ``v/vt``, 2: ``v/vt/vn``, 3: ``v//vn``."""
    if "//" in token:
        return 3
    return min(token.count("/"), 2)


def _parse_face_tokens(faces: list[str], counts: np.ndarray) -> np.ndarray:
    """(sum(counts), 3) int64 1-based (v, vt, vn) indices of every face token (0 = absent), face order kept."""
    formats = np.array([_face_format(s.split(None, 1)[0]) for s in faces], dtype=np.int8)
    out = np.zeros((int(counts.sum()), 3), dtype=np.int64)
    starts = _starts(counts)
    for fmt, cols in ((0, [0]), (1, [0, 1]), (2, [0, 1, 2]), (3, [0, 2])):
        sel = np.flatnonzero(formats == fmt)
        if not len(sel):
            continue
        text = " ".join(faces[i] for i in sel)
        text = text.replace("//", " ") if fmt == 3 else text.replace("/", " ")
        vals = np.array(text.split(), dtype=np.int64)
        n_tok = counts[sel]
        if vals.size != len(cols) * int(n_tok.sum()):  # mixed formats inside a face: parse it token by token
            vals = np.array([_token_indices(t, cols) for i in sel for t in faces[i].split()], dtype=np.int64)
        vals = vals.reshape(-1, len(cols))
        rows = np.repeat(starts[sel] - _starts(n_tok), n_tok) + np.arange(int(n_tok.sum()))
        out[np.ix_(rows, cols)] = vals
    return out


def _token_indices(token: str, cols: list[int]) -> list[int]:
    parts = token.split("/") + ["", ""]
    return [int(parts[c]) if parts[c] else 0 for c in cols]


@dataclass
class _ObjLines:
    """The statements of an OBJ file, sorted by type, before any number is parsed."""

    v: list[str] = dataclasses.field(default_factory=list)
    vt: list[str] = dataclasses.field(default_factory=list)
    vn: list[str] = dataclasses.field(default_factory=list)
    faces: list[str] = dataclasses.field(default_factory=list)
    face_material: list[int] = dataclasses.field(default_factory=list)
    face_base: list[tuple[int, int, int]] = dataclasses.field(default_factory=list)  # (#v, #vt, #vn) before it
    lines: list[tuple[str, int]] = dataclasses.field(default_factory=list)  # (body, #v before it)
    materials: dict[str, int] = dataclasses.field(default_factory=dict)
    mtllibs: list[str] = dataclasses.field(default_factory=list)


def _scan_obj(text: str) -> _ObjLines:
    """Sort the statements of an OBJ file (one pass of string operations)."""
    text = text.replace("\\\r\n", " ").replace("\\\n", " ").replace("\t", " ")
    out = _ObjLines()
    cur = -1
    for raw in text.splitlines():
        line = raw.strip()
        c = line[:2]
        if c == "v ":
            out.v.append(line[2:])
        elif c == "vt":
            out.vt.append(line[3:])
        elif c == "vn":
            out.vn.append(line[3:])
        elif c == "f ":
            out.faces.append(line[2:].strip())
            if cur < 0:
                cur = out.materials.setdefault("default", len(out.materials))
            out.face_material.append(cur)
            out.face_base.append((len(out.v), len(out.vt), len(out.vn)))
        elif c == "l ":
            out.lines.append((line[2:], len(out.v)))
        elif line.startswith("usemtl"):
            cur = out.materials.setdefault(line[6:].strip() or "default", len(out.materials))
        elif line.startswith("mtllib"):
            out.mtllibs.append(line[6:].strip())
    return out


def _fan_triangles(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan triangulation of polygons of ``counts`` corners stored one after the other.

    Returns:
        (T, 3) corner indices and the (T,) polygon of each triangle.
    """
    n_tri = counts - 2
    face_of_tri = np.repeat(np.arange(len(counts)), n_tri)
    k = np.arange(int(n_tri.sum())) - np.repeat(_starts(n_tri), n_tri) + 1
    first = _starts(counts)[face_of_tri]
    return np.stack([first, first + k, first + k + 1], axis=1).reshape(-1, 3), face_of_tri


def parse_obj(text: str) -> _ObjData:
    """Parse an OBJ file: vertices, texture coordinates, normals, faces (fan-triangulated), materials.

    Faces with fewer than 3 vertices are dropped; negative (relative) indices are resolved; ``\\`` line
    continuations are joined. Lines (``l``) are not rendered but their vertices are returned, as SweetHome3D
    counts them in a model's bounding box.
    """
    scan = _scan_obj(text)
    counts = np.array([len(f.split()) for f in scan.faces], dtype=np.int64)
    keep = counts >= 3
    faces = [f for f, k in zip(scan.faces, keep) if k]
    counts = counts[keep]
    materials = np.asarray(scan.face_material, dtype=np.int64)[keep]
    if faces:
        idx = _parse_face_tokens(faces, counts)
        base = np.repeat(np.asarray(scan.face_base, dtype=np.int64)[keep], counts, axis=0)
        corners = np.where(idx > 0, idx - 1, np.where(idx < 0, base + idx, -1))
    else:
        corners = np.zeros((0, 3), dtype=np.int64)
    triangles, face_of_tri = _fan_triangles(counts)
    line_vertices = []
    for body, nv in scan.lines:
        for tok in body.split():
            with contextlib.suppress(ValueError):
                i = int(tok.split("/")[0])
                line_vertices.append(i - 1 if i > 0 else nv + i)
    return _ObjData(
        v=_parse_floats(scan.v, 3),
        vt=_parse_floats(scan.vt, 2),
        vn=_parse_floats(scan.vn, 3),
        corners=corners,
        triangles=triangles,
        triangle_material=materials[face_of_tri],
        materials=list(scan.materials),
        mtllibs=scan.mtllibs,
        line_vertices=np.asarray(line_vertices, dtype=np.int64),
    )


# ----------------------------------------------------------------------------------------------------------------
# Placement transform

_SH3D_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""``(x, y, z)_sh3d → (x, −z, y)``: y-up, front +z → z-up, front −y."""


def placement_transform(
    points: np.ndarray, size: tuple[float, float, float], rotation: Sequence[float] | None
) -> tuple[np.ndarray, np.ndarray]:
    """The affine map SweetHome3D uses to fit a model to its catalog size, in the placement frame.

    Args:
        points: (N, 3) the model's vertices that define its bounding box (OBJ coordinates).
        size: ``(width, depth, height)`` in metres.
        rotation: the 9 row-major values of ``modelRotation``, or None.

    Returns:
        ``(A, b)``: (3, 3) and (3,) with ``world = A @ p + b``; the box of ``points`` maps onto
        ``[-w/2, w/2] × [-d/2, d/2] × [0, h]``.
    """
    w, d, h = size
    R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    p = points @ R.T if len(points) else np.zeros((1, 3))
    lo, hi = p.min(axis=0), p.max(axis=0)
    extent = np.maximum(hi - lo, 1e-9)
    scale = np.array([w, h, d]) / extent  # SweetHome3D: x → width, y → height, z → depth
    A = _SH3D_TO_WORLD @ np.diag(scale) @ R
    b = _SH3D_TO_WORLD @ (-scale * (lo + hi) / 2) + np.array([0.0, 0.0, h / 2])
    return A, b


# ----------------------------------------------------------------------------------------------------------------
# Images


def _decode_image(data: bytes, max_side: int, reduce: int = 1) -> tuple[np.ndarray, np.ndarray | None] | None:
    """Decode image bytes to ((H, W, 3) uint8 RGB, (H, W) uint8 alpha or None), longer side ≤ ``max_side``."""
    import cv2

    buf = np.frombuffer(data, dtype=np.uint8)
    flag = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}.get(reduce)
    img = cv2.imdecode(buf, flag if flag is not None else cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    if img.dtype != np.uint8:
        img = (img.astype(np.float64) * (255.0 / np.iinfo(img.dtype).max)).round().astype(np.uint8)
    alpha = None
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        alpha = img[:, :, 3].copy()
        img = img[:, :, :3]
        if alpha.min() >= 250:
            alpha = None
    elif img.shape[2] == 2:
        alpha = img[:, :, 1].copy() if img[:, :, 1].min() < 250 else None
        img = np.repeat(img[:, :, :1], 3, axis=2)
    rgb = np.ascontiguousarray(img[:, :, ::-1]) if img.shape[2] == 3 else img
    longest = max(rgb.shape[:2])
    if longest > max_side:
        s = max_side / longest
        new = (max(1, round(rgb.shape[1] * s)), max(1, round(rgb.shape[0] * s)))
        rgb = cv2.resize(rgb, new, interpolation=cv2.INTER_AREA)
        if alpha is not None:
            alpha = cv2.resize(alpha, new, interpolation=cv2.INTER_AREA)
    return rgb, alpha


def load_texture(asset: TextureAsset, max_side: int = 512, *, cache_dir: str | os.PathLike | None = None) -> np.ndarray:
    """A texture or photo as an image.

    Photos (multi-megapixel files, up to 0.4 s to decode) are kept downscaled as PNG in the cache folder.

    Args:
        asset: from :attr:`AssetIndex.textures` or :attr:`AssetIndex.photos`.
        max_side: the longer side is downscaled (area filter) to at most this.
        cache_dir: the cache folder (default :func:`cache_dir`).

    Returns:
        (H, W, 3) uint8 RGB.

    Raises:
        AssetsMissing: the file is gone or unreadable (the packages changed since the index was built).
    """
    if asset.member is not None:
        return _read_texture(asset, max_side)
    import cv2

    from videomvs.io_utils import write_png_atomic

    digest = hashlib.sha1(json.dumps([_stat_entry(Path(asset.path)), max_side]).encode()).hexdigest()[:16]
    cache = _user_cache_dir() if cache_dir is None else Path(cache_dir)
    path = cache / "assets" / "photos" / f"{re.sub(r'[^A-Za-z0-9_.-]+', '_', asset.key)}-{digest}.png"
    if path.is_file():
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is not None:
            return np.ascontiguousarray(img[:, :, ::-1])
    rgb = _read_texture(asset, max_side)
    with contextlib.suppress(OSError):
        write_png_atomic(path, rgb)
    return rgb


def _read_texture(asset: TextureAsset, max_side: int) -> np.ndarray:
    """Decode a texture or photo from its package (the slow path of :func:`load_texture`)."""
    try:
        if asset.member is not None:
            with zipfile.ZipFile(asset.path) as zf:
                data = zf.read(asset.member)
        else:
            data = Path(asset.path).read_bytes()
    except (OSError, KeyError, zipfile.BadZipFile) as exc:
        raise AssetsMissing(f"cannot read {asset.key} from {asset.path}: {exc}; rebuild the asset index") from exc
    reduce = 1
    if asset.pixel_size and Path(asset.member or asset.path).suffix.lower() in (".jpg", ".jpeg"):
        while reduce < 8 and max(asset.pixel_size) / (reduce * 2) >= max_side:
            reduce *= 2
    decoded = _decode_image(data, max_side, reduce)
    if decoded is None:
        raise AssetsMissing(f"cannot decode the image {asset.key} ({asset.path})")
    return decoded[0]


# ----------------------------------------------------------------------------------------------------------------
# Loading a model


class _ZipFolder:
    """Case-insensitive lookup of members of a zip relative to a folder, with fallbacks for broken paths."""

    def __init__(self, zf: zipfile.ZipFile, folder: str) -> None:
        self.zf, self.folder = zf, folder
        self.names = set(zf.namelist())
        self.lower = {n.lower(): n for n in self.names}

    def resolve(self, ref: str) -> str | None:
        """The member a relative reference names (then its base name in the folder), or None."""
        ref = ref.strip().strip('"').replace("\\", "/")
        candidates = [
            posixpath.normpath(posixpath.join(self.folder, ref)),
            posixpath.join(self.folder, ref.split("/")[-1]),
        ]
        for c in candidates:
            if c in self.names:
                return c
            if c.lower() in self.lower:
                return self.lower[c.lower()]
        return None

    def sole_image(self) -> str | None:
        """The only image file of the folder, or None when there are none or several."""
        prefix = self.folder + "/" if self.folder else ""
        images = [
            n for n in self.names
            if n.startswith(prefix) and "/" not in n[len(prefix):] and n.lower().endswith(_IMAGE_SUFFIXES)
        ]  # fmt: skip
        return images[0] if len(images) == 1 else None


def _model_cache_path(model: FurnitureModel, cache: Path, max_texture_side: int, defaults: bool) -> Path:
    archive = _stat_entry(Path(model.archive))
    key = json.dumps(
        [MODEL_CACHE_VERSION, archive, model.model_path, model.size, model.model_rotation, max_texture_side, defaults]
    )
    digest = hashlib.sha1(key.encode()).hexdigest()[:16]
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", model.key.split("/", 1)[-1])[:80]
    return cache / "assets" / "models" / re.sub(r"[^A-Za-z0-9_.-]+", "_", model.library) / f"{stem}-{digest}.npz"


_Decoded = tuple[np.ndarray, np.ndarray | None]


class _ImageCache:
    """Decoded images of one archive folder, each decoded once."""

    def __init__(self, folder: _ZipFolder, max_side: int) -> None:
        self.folder, self.max_side = folder, max_side
        self.images: dict[str, _Decoded | None] = {}

    def get(self, member: str) -> _Decoded | None:
        if member not in self.images:
            self.images[member] = _decode_image(self.folder.zf.read(member), self.max_side)
        return self.images[member]


def _material_texture(mat: _Material, images: _ImageCache, missing: list[str]) -> tuple[_Decoded | None, str | None]:
    """``((rgb, alpha), member)`` of a material's ``map_Kd`` (with ``map_d`` as alpha), or ``(None, None)``.

    References the archive lacks, or that do not decode, are appended to ``missing``.
    """
    if not mat.map_kd:
        return None, None
    member = images.folder.resolve(mat.map_kd)
    decoded = images.get(member) if member is not None else None
    if decoded is None:
        missing.append(mat.map_kd)
        return None, None
    rgb, alpha = decoded
    d_member = images.folder.resolve(mat.map_d) if mat.map_d and alpha is None else None
    d_img = images.get(d_member) if d_member is not None else None
    if d_img is not None:
        import cv2

        a = d_img[1] if d_img[1] is not None else d_img[0].mean(axis=2).astype(np.uint8)
        alpha = cv2.resize(a, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_AREA)
    return (rgb, alpha), member


def _part_geometry(
    obj: _ObjData, tri: np.ndarray, textured: bool, A: np.ndarray, b: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None] | None:
    """Vertices, triangles, uv (when ``textured`` and every corner has one) and normals of some triangles.

    A vertex of the part is one distinct (position, uv, normal) corner; triangles naming a vertex that does not
    exist are dropped (None when none is left).
    """
    c = obj.corners[tri.reshape(-1)]
    c = np.where((c >= 0) & (c < np.array([len(obj.v), len(obj.vt), len(obj.vn)])), c, -1)
    ok = (c[:, 0] >= 0).reshape(-1, 3).all(axis=1)
    if not ok.all():
        c = c.reshape(-1, 3, 3)[ok].reshape(-1, 3)
        if not len(c):
            return None
    has_uv = textured and bool((c[:, 1] >= 0).all())
    has_n = bool((c[:, 2] >= 0).all())
    cols = [0] + ([1] if has_uv else []) + ([2] if has_n else [])
    uniq, inverse = np.unique(c[:, cols], axis=0, return_inverse=True)
    vertices = (obj.v[uniq[:, 0]] @ A.T + b).astype(np.float32)
    uv = obj.vt[uniq[:, 1]].astype(np.float32) if has_uv else None
    normals = None
    if has_n:
        nrm = obj.vn[uniq[:, -1]] @ np.linalg.inv(A)  # normals transform by the inverse transpose
        length = np.linalg.norm(nrm, axis=1, keepdims=True)
        normals = (nrm / np.where(length > 0, length, 1.0)).astype(np.float32)
    return vertices, inverse.reshape(-1, 3).astype(np.int32), uv, normals


def _build_parts(
    obj: _ObjData, model: FurnitureModel, mtl: dict[str, _Material], folder: _ZipFolder, max_side: int
) -> tuple[list[ModelPart], list[str]]:
    """Group triangles by material, transform them to the placement frame, attach colours and textures."""
    used = obj.corners[obj.triangles.reshape(-1), 0]
    box_idx = np.unique(np.concatenate([used, obj.line_vertices]))
    box_idx = box_idx[(box_idx >= 0) & (box_idx < len(obj.v))]
    A, b = placement_transform(obj.v[box_idx], model.size, model.model_rotation)
    images = _ImageCache(folder, max_side)
    missing: list[str] = []
    parts = []
    materials = [mtl.get(name, _Material(name)) for name in obj.materials]
    mapped = [m.map_kd for m in materials if m.map_kd]
    if mapped and not any(folder.resolve(ref) for ref in mapped) and folder.sole_image():
        # Every texture reference is broken (an absolute path on the author's disk) and the folder holds a single
        # image: that is the texture (KatorLegaz's oriental rug).
        materials = [dataclasses.replace(m, map_kd=folder.sole_image()) if m.map_kd else m for m in materials]
    for m_index, (m_name, mat) in enumerate(zip(obj.materials, materials)):
        tri = obj.triangles[obj.triangle_material == m_index]
        if not len(tri):
            continue
        decoded, tex_name = _material_texture(mat, images, missing)
        geometry = _part_geometry(obj, tri, decoded is not None, A, b)
        if geometry is None:
            continue
        vertices, triangles, uv, normals = geometry
        if uv is None:  # a texture without texture coordinates cannot be shown
            decoded, tex_name = None, None
        parts.append(
            ModelPart(
                vertices=vertices,
                triangles=triangles,
                uv=uv,
                normals=normals,
                color=(float(mat.kd[0]), float(mat.kd[1]), float(mat.kd[2])),
                texture=None if decoded is None else decoded[0],
                alpha=None if decoded is None else decoded[1],
                opacity=float(mat.opacity),
                emissive=mat.illum == 0 or max(mat.ke) > 0.3,
                material=m_name,
                texture_name=tex_name,
            )
        )
    return parts, sorted(set(missing))


def _parse_model(model: FurnitureModel, max_side: int, jar: str | None) -> LoadedModel:
    """Read, parse and transform a model from its archive (the slow path of :func:`load_model`)."""
    try:
        with zipfile.ZipFile(model.archive) as zf:
            folder = _ZipFolder(zf, posixpath.dirname(model.model_path))
            obj = parse_obj(zf.read(model.model_path).decode("latin-1"))
            mtl = {k: dataclasses.replace(m) for k, m in _jar_default_materials(jar).items()}
            for lib in obj.mtllibs:
                member = folder.resolve(lib)
                if member is not None:
                    parse_mtl(zf.read(member).decode("latin-1"), mtl)
            parts, missing = _build_parts(obj, model, mtl, folder, max_side)
    except (OSError, KeyError, zipfile.BadZipFile) as exc:
        raise AssetsMissing(f"cannot read the model {model.key} from {model.archive}: {exc}") from exc
    return LoadedModel(model=model, parts=tuple(parts), missing_textures=tuple(missing))


def _save_model_npz(path: Path, loaded: LoadedModel) -> None:
    arrays: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {"parts": [], "missing": list(loaded.missing_textures)}
    for i, p in enumerate(loaded.parts):
        arrays[f"v{i}"], arrays[f"t{i}"] = p.vertices, p.triangles
        for name, arr in (("uv", p.uv), ("n", p.normals), ("tex", p.texture), ("alpha", p.alpha)):
            if arr is not None:
                arrays[f"{name}{i}"] = arr
        meta["parts"].append(
            {
                "color": list(p.color),
                "opacity": p.opacity,
                "emissive": p.emissive,
                "material": p.material,
                "texture_name": p.texture_name,
            }
        )
    arrays["meta"] = np.array(json.dumps(meta))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def _load_model_npz(path: Path, model: FurnitureModel) -> LoadedModel:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        parts = []
        for i, m in enumerate(meta["parts"]):
            get = lambda name: z[f"{name}{i}"] if f"{name}{i}" in z.files else None  # noqa: E731
            parts.append(
                ModelPart(
                    vertices=z[f"v{i}"],
                    triangles=z[f"t{i}"],
                    uv=get("uv"),
                    normals=get("n"),
                    color=tuple(m["color"]),  # type: ignore[arg-type]
                    texture=get("tex"),
                    alpha=get("alpha"),
                    opacity=float(m["opacity"]),
                    emissive=bool(m["emissive"]),
                    material=m["material"],
                    texture_name=m["texture_name"],
                )
            )
    return LoadedModel(model=model, parts=tuple(parts), missing_textures=tuple(meta["missing"]))


def _freeze(loaded: LoadedModel) -> LoadedModel:
    """Make the arrays read-only: a loaded model is shared between the placed copies of it."""
    for p in loaded.parts:
        for arr in (p.vertices, p.triangles, p.uv, p.normals, p.texture, p.alpha):
            if arr is not None:
                arr.setflags(write=False)
    return loaded


_memory_cache: "OrderedDict[str, tuple[LoadedModel, int]]" = OrderedDict()
_memory_lock = threading.Lock()
_MEMORY_CACHE_BYTES = 512 * 2**20
"""Loaded models kept in memory (least recently used first out), in bytes of arrays."""


def _nbytes(loaded: LoadedModel) -> int:
    arrays = [a for p in loaded.parts for a in (p.vertices, p.triangles, p.uv, p.normals, p.texture, p.alpha)]
    return int(sum(a.nbytes for a in arrays if a is not None))


def load_model(
    model: FurnitureModel,
    *,
    max_texture_side: int = 512,
    cache_dir: str | os.PathLike | None = None,
    jar: str | os.PathLike | None = None,
) -> LoadedModel:
    """A model's meshes in its placement frame (module docstring), from the caches when possible.

    Args:
        model: a catalog entry.
        max_texture_side: textures are downscaled so their longer side is at most this.
        cache_dir: the cache folder (default :func:`cache_dir`); the converted arrays are kept there as ``.npz``.
        jar: the sweethome3d jar with the default materials (default: the model's archive for jar models, else
            the first of :func:`jar_candidates`).

    Returns:
        The parts (one per material), vertices exactly filling ``width × depth × height``.

    Raises:
        AssetsMissing: the archive or the model in it cannot be read.
    """
    if jar is None:
        found = (str(p) for p in jar_candidates() if p.is_file())
        jar = model.archive if model.library == JAR_LIBRARY else next(found, None)
    jar = None if jar is None else str(jar)
    defaults = bool(_jar_default_materials(jar))
    cache = _user_cache_dir() if cache_dir is None else Path(cache_dir)
    path = _model_cache_path(model, cache, max_texture_side, defaults)
    with _memory_lock:
        if str(path) in _memory_cache:
            _memory_cache.move_to_end(str(path))
            return _memory_cache[str(path)][0]
    loaded = None
    if path.is_file():
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile, EOFError):
            loaded = _load_model_npz(path, model)
    if loaded is None:
        loaded = _parse_model(model, max_texture_side, jar)
        with contextlib.suppress(OSError):
            _save_model_npz(path, loaded)
    loaded = _freeze(loaded)
    with _memory_lock:
        _memory_cache[str(path)] = (loaded, _nbytes(loaded))
        while len(_memory_cache) > 1 and sum(n for _, n in _memory_cache.values()) > _MEMORY_CACHE_BYTES:
            _memory_cache.popitem(last=False)
    return loaded


# ----------------------------------------------------------------------------------------------------------------
# Credits


def credit(asset: FurnitureModel | TextureAsset) -> AssetCredit:
    """The attribution record of a model, texture or photo.

    Args:
        asset: from an :class:`AssetIndex`.

    Returns:
        A :class:`videomvs.synthetic.meshworld.AssetCredit` (kind ``"model"``, ``"texture"`` or ``"photo"``).
    """
    from videomvs.synthetic.meshworld import AssetCredit

    if isinstance(asset, FurnitureModel):
        return AssetCredit(
            kind="model",
            name=asset.name,
            library=asset.library,
            author=asset.creator,
            licence=asset.licence,
            source=f"{asset.archive}:{asset.model_path}",
        )
    return AssetCredit(
        kind="photo" if asset.category == "photo" else "texture",
        name=asset.name,
        library=asset.library,
        author=asset.creator,
        licence=asset.licence,
        source=asset.path if asset.member is None else f"{asset.path}:{asset.member}",
    )


def iter_credits(assets: Iterable[FurnitureModel | TextureAsset]) -> Iterator[AssetCredit]:
    """:func:`credit` of each asset, once per key, in order of first appearance."""
    seen: set[str] = set()
    for a in assets:
        if a.key not in seen:
            seen.add(a.key)
            yield credit(a)


__all__ = [
    "AssetIndex",
    "AssetSources",
    "AssetsMissing",
    "FurnitureModel",
    "KINDS",
    "LightSource",
    "LoadedModel",
    "ModelPart",
    "TextureAsset",
    "asset_root",
    "cache_dir",
    "classify",
    "credit",
    "find_sources",
    "iter_credits",
    "jar_candidates",
    "load_index",
    "load_model",
    "load_texture",
    "parse_mtl",
    "parse_obj",
    "parse_properties",
    "placement_transform",
]
