"""OBJ / MTL parsing for the furniture models (vectorised over the file's lines)."""

from __future__ import annotations

import contextlib
import dataclasses
import re
import struct
import threading
import zipfile
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from videomvs.synthetic.asset_records import _DEFAULT_KD, _JAR_OBJ_LOADER

if TYPE_CHECKING:
    pass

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
