"""The records of the rooms world's assets (furniture models, textures, the index, loaded models), the
constants they share, and where the Debian packages are (:mod:`videomvs.synthetic.assets` is the front)."""

from __future__ import annotations

import functools
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from videomvs.errors import ConfigError

if TYPE_CHECKING:
    pass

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
        from videomvs.synthetic.asset_loading import load_model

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


def _stat_entry(path: Path) -> list[Any]:
    try:
        st = path.stat()
        return [str(path), st.st_size, st.st_mtime_ns]
    except OSError:
        return [str(path), None, None]
