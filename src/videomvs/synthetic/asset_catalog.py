"""Sweet Home 3D catalogs: Java properties, catalog entries → :class:`FurnitureModel` records, and the
classification into kinds (the table in :mod:`videomvs.synthetic.assets`)."""

from __future__ import annotations

import dataclasses
import posixpath
import re
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from videomvs.synthetic.asset_records import (
    _CATALOG,
    _GENERIC_CREATORS,
    _JAR_FURNITURE,
    _JAR_TEXTURES,
    JAR_LIBRARY,
    LIBRARY_LICENCES,
    FurnitureModel,
    LightSource,
    TextureAsset,
)

if TYPE_CHECKING:
    pass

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


def _jar_properties(jar: Path, member: str) -> tuple[dict[str, str], set[str]] | None:
    """The parsed properties file ``member`` of the jar and the jar's member names (None: no such member, or the
    jar cannot be read)."""
    try:
        with zipfile.ZipFile(jar) as zf:
            names = set(zf.namelist())
            if member not in names:
                return None
            return parse_properties(zf.read(member)), names
    except (OSError, zipfile.BadZipFile):
        return None


def _jar_models(jar: Path) -> list[FurnitureModel]:
    """The jar's default catalog models."""
    found = _jar_properties(jar, _JAR_FURNITURE)
    if found is None:
        return []
    props, names = found
    return _catalog_models(props, library=JAR_LIBRARY, archive=jar, licence=LIBRARY_LICENCES[JAR_LIBRARY], names=names)


def _jar_textures(jar: Path) -> list[TextureAsset]:
    """The jar's texture catalog (floor, wall, sky …)."""
    found = _jar_properties(jar, _JAR_TEXTURES)
    if found is None:
        return []
    props, names = found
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
