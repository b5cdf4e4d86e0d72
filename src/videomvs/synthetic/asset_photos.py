"""Photo textures of the rooms world: the wallpaper packages' images and their authors and licences."""

from __future__ import annotations

import fnmatch
import json
import re
import struct
from pathlib import Path
from typing import TYPE_CHECKING

from videomvs.synthetic.asset_records import (
    _IMAGE_SUFFIXES,
    _MIN_PHOTO_SIDE,
    GNOME_LIBRARY,
    PLASMA_LIBRARY,
    AssetSources,
    TextureAsset,
)

if TYPE_CHECKING:
    pass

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
