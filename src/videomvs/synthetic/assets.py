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
import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Iterator

from videomvs.io_utils import write_json_atomic
from videomvs.synthetic.asset_catalog import _jar_models, _jar_textures, _library_models, classify, parse_properties
from videomvs.synthetic.asset_loading import load_model, load_texture, placement_transform
from videomvs.synthetic.asset_obj import parse_mtl, parse_obj
from videomvs.synthetic.asset_photos import _gnome_photos, _plasma_photos
from videomvs.synthetic.asset_records import (
    INDEX_VERSION,
    KINDS,
    AssetIndex,
    AssetsMissing,
    AssetSources,
    FurnitureModel,
    LightSource,
    LoadedModel,
    ModelPart,
    TextureAsset,
    _libraries,
    _missing_furniture_message,
    _stat_entry,
    _user_cache_dir,
    asset_root,
    cache_dir,
    find_sources,
    jar_candidates,
)

if TYPE_CHECKING:
    from videomvs.synthetic.meshworld import AssetCredit

# ----------------------------------------------------------------------------------------------------------------
# The index and its cache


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
