"""Decoding texture images and loading a furniture model into triangle parts (with their caches)."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import posixpath
import re
import threading
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from videomvs.io_utils import atomic_path
from videomvs.synthetic.asset_obj import _jar_default_materials, _Material, _ObjData, parse_mtl, parse_obj
from videomvs.synthetic.asset_records import (
    _IMAGE_SUFFIXES,
    JAR_LIBRARY,
    MODEL_CACHE_VERSION,
    AssetsMissing,
    FurnitureModel,
    LoadedModel,
    ModelPart,
    TextureAsset,
    _stat_entry,
    _user_cache_dir,
    jar_candidates,
)

if TYPE_CHECKING:
    pass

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
