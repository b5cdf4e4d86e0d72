"""CPU ray casting and shading of a triangle-mesh :class:`~videomvs.synthetic.meshworld.MeshWorld` (Open3D/Embree
for the rays, Numba for the shading).

Method. All parts are merged once into one triangle mesh in an Open3D ``RaycastingScene`` (Embree BVH). For a
camera ``world_T_cam`` and pinhole ``K_33`` every pixel ``(u, v)`` (centres at integer coordinates, conventions
in ``docs/conventions.md``) casts the ray ``C + t·R·K⁻¹(u, v, 1)``. The direction is *not* normalised: its
camera-frame z is 1, and Open3D reports ``t_hit`` in units of the direction's length (the hit is
``origin + t_hit·direction``), so ``t_hit`` **is** the depth (camera z) of the hit, exact up to float32 rounding
(Embree intersects in float32; measured relative error < 1e-6). Open3D also returns, per ray, the hit triangle,
its barycentric coordinates ``(b1, b2)`` (hit ``= (1 − b1 − b2)·v0 + b1·v1 + b2·v2``) and its unit geometric
normal ``(v1 − v0) × (v2 − v0)``.

Shading (one Numba pass over the pixels, image rows in parallel, float64 arithmetic):

* per-triangle tables built once: UV corners, shading-normal corners (the part's vertex normals, turned to agree
  with the triangle's winding; the face normal for parts without them), texel density (texels per metre:
  ``sqrt(uv area · texture texels / world area)``), material and object id;
* two-sided surfaces: the geometric normal is flipped to face the camera, and the shading normal with it;
* albedo ``= material colour · texture(uv)`` in linear RGB. Textures (uint8 sRGB, any size) are resized once to
  powers of two (at most ``max_texture_size``) and mip-mapped by 2×2 box filtering, all in linear light; every
  level is stored gamma-2 encoded, 4 bytes a texel in 4×4-texel tiles (one cache line), in one flat table
  (:class:`TextureTable`). A lookup decodes ``(s / 255)²`` (the gamma-2 approximation of sRGB that matches the
  gamma-2 images) and filters **trilinearly** in linear light: bilinear with repeat wrap (power-of-two sides: a bit
  mask) on the two mip levels around ``log2(footprint)``, ``footprint = depth·|ray| / (f·sqrt(cos θ)) · texel
  density`` texels (``f = sqrt(fx·fy)``; ``sqrt(cos θ)``, the geometric mean of the footprint's two axes, as in
  :mod:`videomvs.synthetic.render`; cos θ clamped at :data:`MIN_COS`). UV ``(0, 0)`` is the bottom-left of the
  image (OBJ: v up): texel ``(x, y)`` (centres at integers, row 0 on top) is at ``x = u·W − 0.5``,
  ``y = (1 − v)·H − 0.5``;
* irradiance ``E = ambient + Σ_lights I·colour·max(0, n·l̂) / (1 + (d / falloff)²)`` (point lights at distance
  d; directional lights ``I·colour·max(0, n·l)``) with the shading normal n; a light on the far side of the
  surface (``n_geo·l ≤ 0``) gives nothing. Emissive materials show their albedo (``E = 1``). Pixel value
  ``sqrt(albedo · E)`` (gamma 2, as the procedural renderer), so an emissive white-tinted texel shows its own
  sRGB byte / 255;
* hard shadows (on by default, see :class:`MeshRenderer` for the cost): for the ``shadow_lights`` brightest
  lights (fixed for the world, so the lighting does not change with the view), one occlusion ray per pixel they
  light (Embree any-hit ``test_occlusions``), from the hit point pushed off the surface by
  ``SHADOW_OFFSET·(1 + depth)`` m to a fraction ``SHADOW_OFFSET`` short of the light. Emissive parts (window
  views) and the lamps that host lights (:attr:`MeshWorld.light_hosts`: a shade or chandelier arms around its own
  bulb would darken the room around it) cast no shadows: the occlusion rays then use a second scene without them.

Rays that hit nothing (the ``rooms`` layout builds closed worlds, so they should not happen) get depth 0, the
``background`` colour and object id −1.

Determinism: every ray is traced and every pixel shaded independently, always with the same code, so the same
world and pose give identical bytes for any ``cpu_threads``.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass
from typing import Any, Iterator

import cv2
import numpy as np
import torch

from videomvs.geometry._numba import numba  # the work-queue threading layer (see that module)
from videomvs.synthetic.meshworld import MeshWorld
from videomvs.synthetic.render import RenderOutput, check_camera
from videomvs.synthetic.procedural import DirectionalLight, PointLight

#: Default of ``MeshRenderer(shadows=...)`` (see the module docstring and :class:`MeshRenderer` for the cost).
DEFAULT_SHADOWS = True
#: Largest texture side kept (longer sides are box-filtered down to this power of two).
MAX_TEXTURE_SIZE = 1024
#: Smallest cos θ used for the texture footprint (grazing views).
MIN_COS = 0.05
#: Shadow rays start ``SHADOW_OFFSET·(1 + depth)`` metres off the surface and stop this fraction short of the light.
SHADOW_OFFSET = 1e-4
_TRI_COLUMNS = 16  # u0 v0 du1 dv1 du2 dv2 | n0 (3) dn1 (3) dn2 (3) | texels per metre
_KIND_POINT, _KIND_DIRECTIONAL = 0.0, 1.0
_DIRECTIONAL_REACH = 1e3  # metres: length of the shadow rays of directional lights


def _open3d() -> Any:
    """Open3D, imported on first use (it takes about a second)."""
    import open3d

    return open3d


# ------------------------------------------------------------------------------------------------------------------
# textures: power-of-two mip pyramids in one flat table of 4×4-texel tiles
@dataclass
class TextureTable:
    """All mip levels of all textures, gamma-2 encoded, in one flat table of packed texels.

    A texel is one uint32 ``R | G << 8 | B << 16`` (bytes gamma-2 encoded). Slot ``s`` level ``l`` has power-of-two
    sides ``height[s, l] × width[s, l]`` and starts at ``offset[s, l]``; it is stored in 4×4-texel tiles (64 bytes,
    one cache line: the four texels of a bilinear lookup and the lookups of neighbouring pixels mostly share one),
    tiles row-major, texels row-major inside a tile; levels narrower than 4 are padded to whole tiles. So texel
    ``(x, y)`` is at ``offset + ((y >> 2)·tiles_x + (x >> 2))·16 + (y & 3)·4 + (x & 3)`` with
    ``tiles_x = max(1, width >> 2)``. ``levels[s]`` levels per slot down to 1×1 (entries beyond repeat the last).
    The last slot is a 1×1 white texture for untextured materials.
    """

    texels_n: np.ndarray  # (N,) uint32
    offset: np.ndarray  # (S, L) int64
    width: np.ndarray  # (S, L) int64
    height: np.ndarray  # (S, L) int64
    levels: np.ndarray  # (S,) int64

    @property
    def nbytes(self) -> int:
        """Memory of the texel table."""
        return int(self.texels_n.nbytes)


def _power_of_two(n: int, cap: int) -> int:
    """The power of two nearest to ``n`` in log scale, at most ``cap`` (a power of two)."""
    return int(min(cap, 2 ** max(0, int(round(math.log2(max(n, 1)))))))


_DECODE_F32 = np.square(np.arange(256, dtype=np.float32) / np.float32(255.0))


def texture_pyramid(texture_hw3: np.ndarray, max_size: int = MAX_TEXTURE_SIZE) -> list[np.ndarray]:
    """Mip pyramid of a uint8 sRGB texture, filtered in linear light (``(s / 255)²``), stored gamma-2 encoded.

    The image is resized to power-of-two sides (nearest in log scale, at most ``max_size``; area filter when
    shrinking, bilinear when growing; an image whose sides already are powers of two keeps its bytes), then halved
    by 2×2 box filters (2×1 once one side is 1) down to 1×1.

    Args:
        texture_hw3: (H, W, 3) uint8 sRGB.
        max_size: largest side kept (a power of two).
    Returns:
        list of (H_l, W_l, 3) uint8, level 0 first.
    """
    tex = np.asarray(texture_hw3)
    if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8 or min(tex.shape[:2]) < 1:
        raise ValueError(f"textures must be (H, W, 3) uint8, got {tex.shape} {tex.dtype}")
    h, w = tex.shape[:2]
    h2, w2 = _power_of_two(h, max_size), _power_of_two(w, max_size)
    linear = _DECODE_F32[tex]
    if (h2, w2) != (h, w):
        interp = cv2.INTER_AREA if h2 <= h and w2 <= w else cv2.INTER_LINEAR
        linear = cv2.resize(linear, (w2, h2), interpolation=interp)
        levels = [_encode(linear)]
    else:
        levels = [np.ascontiguousarray(tex)]
    while linear.shape[0] > 1 or linear.shape[1] > 1:
        hh, ww = linear.shape[:2]
        if hh > 1 and ww > 1:  # exact 2×2 means (integer factor)
            linear = cv2.resize(linear, (ww // 2, hh // 2), interpolation=cv2.INTER_AREA)
        else:
            fy, fx = (2 if hh > 1 else 1), (2 if ww > 1 else 1)
            linear = linear.reshape(hh // fy, fy, ww // fx, fx, 3).mean(axis=(1, 3), dtype=np.float32)
        levels.append(_encode(linear))
    return levels


def _encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] → gamma-2 uint8 ``round(255·sqrt(x))``."""
    x = np.clip(linear, 0.0, 1.0)
    np.sqrt(x, out=x)
    x *= np.float32(255.0)
    np.rint(x, out=x)
    return x.astype(np.uint8)


def _tile_shape(height: int, width: int) -> tuple[int, int]:
    """Tiles (rows, columns) of a level (sides narrower than 4 are padded to one tile)."""
    return max(1, height >> 2), max(1, width >> 2)


def _write_tiled(level_hw3: np.ndarray, out_n: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 level into its zeroed slice ``out_n`` of the uint32 table, in 4×4 tiles."""
    h, w = level_hw3.shape[:2]
    th, tw = _tile_shape(h, w)
    tiles = out_n.view(np.uint8).reshape(th, tw, 4, 4, 4)  # tile row, tile column, y, x, RGBX
    if h >= 4 and w >= 4:
        tiles[..., :3] = level_hw3.reshape(th, 4, tw, 4, 3).transpose(0, 2, 1, 3, 4)
    else:  # a single row of tiles or column of tiles, padded
        padded = np.zeros((th * 4, tw * 4, 3), np.uint8)
        padded[:h, :w] = level_hw3
        tiles[..., :3] = padded.reshape(th, 4, tw, 4, 3).transpose(0, 2, 1, 3, 4)


def build_texture_table(textures: list[np.ndarray], max_size: int = MAX_TEXTURE_SIZE) -> TextureTable:
    """:class:`TextureTable` of ``textures`` plus the white slot (``len(textures)``) for untextured materials."""
    if max_size < 1 or max_size & (max_size - 1):
        raise ValueError(f"max_texture_size must be a power of two, got {max_size}")
    pyramids = [texture_pyramid(t, max_size) for t in textures] + [[np.full((1, 1, 3), 255, np.uint8)]]
    n_levels = max(len(p) for p in pyramids)
    shape = (len(pyramids), n_levels)
    offset, width, height = (np.zeros(shape, np.int64) for _ in range(3))
    levels = np.array([len(p) for p in pyramids], dtype=np.int64)
    start = 0
    for s, pyramid in enumerate(pyramids):
        for lv in range(n_levels):
            if lv < len(pyramid):
                height[s, lv], width[s, lv] = pyramid[lv].shape[:2]
                offset[s, lv] = start
                th, tw = _tile_shape(*pyramid[lv].shape[:2])
                start += th * tw * 16
            else:
                offset[s, lv], height[s, lv], width[s, lv] = offset[s, lv - 1], height[s, lv - 1], width[s, lv - 1]
    texels = np.zeros(start, np.uint32)
    for s, pyramid in enumerate(pyramids):
        for lv, level in enumerate(pyramid):
            th, tw = _tile_shape(*level.shape[:2])
            _write_tiled(level, texels[offset[s, lv]:offset[s, lv] + th * tw * 16])
    return TextureTable(texels, offset, width, height, levels)


# ------------------------------------------------------------------------------------------------------------------
# geometry: merged mesh and per-triangle shading tables
@dataclass
class MergedMesh:
    """All parts of a world in one mesh, with the per-triangle data the shading needs.

    Attributes:
        vertices_v3: (V, 3) float32.
        triangles_t3: (T, 3) uint32.
        attributes_tc: (T, 16) float32: UV of corner 0, UV differences corner 1 − 0 and 2 − 0, shading normal of
            corner 0 and differences 1 − 0, 2 − 0 (turned to the triangle's winding), texels per metre.
        info_t2: (T, 2) int32: material index and object id.
        emissive_t: (T,) bool: the triangle's material is emissive.
    """

    vertices_v3: np.ndarray
    triangles_t3: np.ndarray
    attributes_tc: np.ndarray
    info_t2: np.ndarray
    emissive_t: np.ndarray


def merge_world(world: MeshWorld, texture_sizes_s2: np.ndarray) -> MergedMesh:
    """Merge the parts of ``world`` and compute the per-triangle tables.

    Args:
        world: the scene.
        texture_sizes_s2: (S, 2) level-0 (height, width) of every texture slot after resizing.
    Returns:
        the merged mesh.
    """
    if not world.parts:
        raise ValueError("the world has no parts")
    n_tex = len(world.textures)
    verts, tris, attrs, infos, emissive = [], [], [], [], []
    start = 0
    for k, part in enumerate(world.parts):
        if not 0 <= part.material < len(world.materials):
            raise ValueError(f"part {k}: material {part.material} out of range ({len(world.materials)} materials)")
        mat = world.materials[part.material]
        if not -1 <= mat.texture < n_tex:
            raise ValueError(f"material {part.material}: texture {mat.texture} out of range ({n_tex} textures)")
        if mat.texture >= 0 and part.uv_v2 is None:
            raise ValueError(f"part {k}: material {part.material} has a texture but the part has no UVs")
        v = np.asarray(part.vertices_v3, dtype=np.float64)
        t = np.asarray(part.triangles_t3, dtype=np.int64)
        if len(t) == 0:
            continue
        if t.min() < 0 or t.max() >= len(v):
            raise ValueError(f"part {k}: triangle indices out of range for {len(v)} vertices")
        size = texture_sizes_s2[mat.texture] if mat.texture >= 0 else None
        attrs.append(_triangle_attributes(v, t, None if size is None else part.uv_v2, part.normals_v3, size))
        verts.append(v)
        tris.append(t + start)
        start += len(v)
        infos.append(np.broadcast_to(np.array([part.material, part.object_id], np.int32), (len(t), 2)))
        emissive.append(np.full(len(t), mat.emissive))
    if not tris:
        raise ValueError("the world has no triangles")
    if start >= 2 ** 32 - 1:
        raise ValueError(f"too many vertices ({start})")
    return MergedMesh(np.concatenate(verts).astype(np.float32), np.concatenate(tris).astype(np.uint32),
                      np.concatenate(attrs).astype(np.float32), np.ascontiguousarray(np.concatenate(infos)),
                      np.concatenate(emissive))


def _triangle_attributes(v: np.ndarray, t: np.ndarray, uv: np.ndarray | None, normals: np.ndarray | None,
                         texture_size: np.ndarray | None) -> np.ndarray:
    """(T, 16) float64 per-triangle shading table of one part (see :class:`MergedMesh`)."""
    out = np.zeros((len(t), _TRI_COLUMNS))
    p0, p1, p2 = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    face = np.cross(p1 - p0, p2 - p0)
    twice_area = np.linalg.norm(face, axis=1)
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float64)
        q0, q1, q2 = uv[t[:, 0]], uv[t[:, 1]], uv[t[:, 2]]
        out[:, 0:2], out[:, 2:4], out[:, 4:6] = q0, q1 - q0, q2 - q0
        e1, e2 = q1 - q0, q2 - q0
        twice_uv_area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        texels = twice_uv_area * float(texture_size[0]) * float(texture_size[1])
        out[:, 15] = np.sqrt(texels / np.maximum(twice_area, 1e-30))
    unit_face = face / np.maximum(twice_area, 1e-30)[:, None]
    if normals is None:
        out[:, 6:9] = unit_face
    else:
        n = np.asarray(normals, dtype=np.float64)
        n0, n1, n2 = n[t[:, 0]], n[t[:, 1]], n[t[:, 2]]
        # turn the corner normals to the winding's side, so the camera-facing flip of the geometric normal flips
        # them consistently (OBJ normals may disagree with the winding)
        side = np.where(np.einsum("ij,ij->i", n0 + n1 + n2, face) < 0.0, -1.0, 1.0)[:, None]
        out[:, 6:9], out[:, 9:12], out[:, 12:15] = side * n0, side * (n1 - n0), side * (n2 - n0)
    return out


# ------------------------------------------------------------------------------------------------------------------
# Numba kernels: every pixel independent, the same code for any thread count, float64 arithmetic
@numba.njit(cache=True, nogil=True, parallel=True)
def _make_rays(dirs_cam, R, origin, rays):  # pragma: no cover - compiled
    """rays (P, 6) float32 = [origin, R · dirs_cam]; dirs_cam (P, 3), R (3, 3), origin (3,) float64."""
    for i in numba.prange(dirs_cam.shape[0]):
        x, y, z = dirs_cam[i, 0], dirs_cam[i, 1], dirs_cam[i, 2]
        for a in range(3):
            rays[i, a] = origin[a]
            rays[i, 3 + a] = R[a, 0] * x + R[a, 1] * y + R[a, 2] * z


@numba.njit(inline="always")
def _bilinear(texels, decode, off, w, h, u, v):  # pragma: no cover - compiled
    """Bilinear, wrapped, linear-light lookup at UV (u, v) of one mip level (tiled, see TextureTable) → (r, g, b)."""
    x = u * w - 0.5
    y = (1.0 - v) * h - 0.5
    fx, fy = math.floor(x), math.floor(y)
    tx, ty = x - fx, y - fy
    x0, y0 = int(fx) & (w - 1), int(fy) & (h - 1)  # power-of-two sides: wrap = mask
    x1, y1 = (x0 + 1) & (w - 1), (y0 + 1) & (h - 1)
    row_stride = max(w >> 2, 1) << 4  # texels per row of tiles
    cx0, cx1 = ((x0 >> 2) << 4) + (x0 & 3), ((x1 >> 2) << 4) + (x1 & 3)
    ry0, ry1 = off + (y0 >> 2) * row_stride + ((y0 & 3) << 2), off + (y1 >> 2) * row_stride + ((y1 & 3) << 2)
    p00, p01, p10, p11 = texels[ry0 + cx0], texels[ry0 + cx1], texels[ry1 + cx0], texels[ry1 + cx1]
    w00, w01, w10, w11 = (1.0 - tx) * (1.0 - ty), tx * (1.0 - ty), (1.0 - tx) * ty, tx * ty
    r = (w00 * decode[p00 & 255] + w01 * decode[p01 & 255] + w10 * decode[p10 & 255] + w11 * decode[p11 & 255])
    g = (w00 * decode[(p00 >> 8) & 255] + w01 * decode[(p01 >> 8) & 255]
         + w10 * decode[(p10 >> 8) & 255] + w11 * decode[(p11 >> 8) & 255])
    b = (w00 * decode[(p00 >> 16) & 255] + w01 * decode[(p01 >> 16) & 255]
         + w10 * decode[(p10 >> 16) & 255] + w11 * decode[(p11 >> 16) & 255])
    return r, g, b


@numba.njit(inline="always")
def _highlight(light, lx, ly, lz, dx, dy, dz, ray_len, nx, ny, nz, shininess):  # pragma: no cover - compiled
    """Blinn-Phong factor ``max(n·ĥ, 0)^shininess`` (ĥ: half vector of the light and the view) times the light's
    distance falloff (point lights: ``1 / (1 + d²/falloff²)``; (lx, ly, lz) towards the light, unnormalised)."""
    d2 = lx * lx + ly * ly + lz * lz
    inv = 1.0 / math.sqrt(max(d2, 1e-24))
    att = 1.0 / (1.0 + d2 * light[4]) if light[0] == _KIND_POINT else 1.0
    hx, hy, hz = lx * inv - dx / ray_len, ly * inv - dy / ray_len, lz * inv - dz / ray_len
    hn = math.sqrt(hx * hx + hy * hy + hz * hz)
    if hn < 1e-12:
        return 0.0
    return max((nx * hx + ny * hy + nz * hz) / hn, 0.0) ** shininess * att


@numba.njit(cache=True, nogil=True, parallel=True)
def _shade_kernel(width, rays, ray_len, t_hit, prim, bary, ng, inv_focal,
                  tri_attr, tri_info, mat_color, mat_emissive, mat_slot, mat_spec,
                  lvl_off, lvl_w, lvl_h, n_levels, texels, decode,
                  lights, light_rgb, ambient, background, keep,
                  depth, obj, image, pos, gnrm, albedo, contrib):  # pragma: no cover - compiled
    """Shade every pixel from its Open3D hit (see the module docstring).

    Rows of ``width`` pixels run in parallel. Writes depth (P,), obj (P,) and image (P, 3). With
    ``keep`` it also stores what the shadow pass needs: hit points pos (P, 3), camera-facing geometric normals
    gnrm (P, 3), linear albedo (P, 3) and the unshadowed contribution factor of every light contrib (L, P)
    (0 for misses and emissive pixels); without, those arrays may be empty.
    """
    n_lights = lights.shape[0]
    for row in numba.prange(t_hit.shape[0] // width):
        for i in range(row * width, (row + 1) * width):
            tri = prim[i]
            if tri < 0:  # nothing hit (Open3D's INVALID_ID)
                depth[i] = 0.0
                obj[i] = -1
                for a in range(3):
                    image[i, a] = background[a]
                if keep:
                    for k in range(n_lights):
                        contrib[k, i] = 0.0
                continue
            t = np.float64(t_hit[i])
            dx, dy, dz = np.float64(rays[i, 3]), np.float64(rays[i, 4]), np.float64(rays[i, 5])
            px, py, pz = rays[i, 0] + t * dx, rays[i, 1] + t * dy, rays[i, 2] + t * dz
            depth[i] = t_hit[i]
            # camera-facing geometric normal and interpolated shading normal
            gx, gy, gz = np.float64(ng[i, 0]), np.float64(ng[i, 1]), np.float64(ng[i, 2])
            g_dot_d = gx * dx + gy * dy + gz * dz
            side = -1.0 if g_dot_d > 0.0 else 1.0
            gx, gy, gz = side * gx, side * gy, side * gz
            b1, b2 = np.float64(bary[i, 0]), np.float64(bary[i, 1])
            nx = tri_attr[tri, 6] + b1 * tri_attr[tri, 9] + b2 * tri_attr[tri, 12]
            ny = tri_attr[tri, 7] + b1 * tri_attr[tri, 10] + b2 * tri_attr[tri, 13]
            nz = tri_attr[tri, 8] + b1 * tri_attr[tri, 11] + b2 * tri_attr[tri, 14]
            n2 = nx * nx + ny * ny + nz * nz
            if n2 > 1e-24:
                s = side / math.sqrt(n2)
                nx, ny, nz = s * nx, s * ny, s * nz
            else:
                nx, ny, nz = gx, gy, gz
            mat = tri_info[tri, 0]
            obj[i] = tri_info[tri, 1]
            # albedo: material colour × trilinear texture lookup
            slot = mat_slot[mat]
            u = tri_attr[tri, 0] + b1 * tri_attr[tri, 2] + b2 * tri_attr[tri, 4]
            v = tri_attr[tri, 1] + b1 * tri_attr[tri, 3] + b2 * tri_attr[tri, 5]
            cos = max(abs(g_dot_d) / ray_len[i], MIN_COS)
            footprint = t * ray_len[i] * inv_focal / math.sqrt(cos) * tri_attr[tri, 15]
            top = n_levels[slot] - 1
            level = min(math.log2(footprint), top) if footprint > 1.0 else 0.0
            l0 = int(level)
            frac = level - l0
            tr, tg, tb = _bilinear(texels, decode, lvl_off[slot, l0], lvl_w[slot, l0], lvl_h[slot, l0], u, v)
            if frac > 0.0:
                l1 = min(l0 + 1, top)
                sr, sg, sb = _bilinear(texels, decode, lvl_off[slot, l1], lvl_w[slot, l1], lvl_h[slot, l1], u, v)
                tr, tg, tb = tr + frac * (sr - tr), tg + frac * (sg - tg), tb + frac * (sb - tb)
            ar, ag, ab = mat_color[mat, 0] * tr, mat_color[mat, 1] * tg, mat_color[mat, 2] * tb
            if keep:
                pos[i, 0], pos[i, 1], pos[i, 2] = px, py, pz
                gnrm[i, 0], gnrm[i, 1], gnrm[i, 2] = gx, gy, gz
                albedo[i, 0], albedo[i, 1], albedo[i, 2] = ar, ag, ab
            if mat_emissive[mat]:
                image[i, 0], image[i, 1], image[i, 2] = math.sqrt(ar), math.sqrt(ag), math.sqrt(ab)
                if keep:
                    for k in range(n_lights):
                        contrib[k, i] = 0.0
                continue
            # irradiance: ambient + Lambertian point / directional lights (+ a Blinn-Phong highlight: sr, sg, sb)
            er, eg, eb = ambient[0], ambient[1], ambient[2]
            ks = mat_spec[mat, 0]
            sr, sg, sb = 0.0, 0.0, 0.0
            for k in range(n_lights):
                if lights[k, 0] == _KIND_POINT:
                    lx, ly, lz = lights[k, 1] - px, lights[k, 2] - py, lights[k, 3] - pz
                    d2 = max(lx * lx + ly * ly + lz * lz, 1e-12)
                    scale = 1.0 / (math.sqrt(d2) * (1.0 + d2 * lights[k, 4]))
                else:  # directional: (lx, ly, lz) is the unit direction towards the light
                    lx, ly, lz = lights[k, 1], lights[k, 2], lights[k, 3]
                    scale = 1.0
                c = 0.0
                if gx * lx + gy * ly + gz * lz > 0.0:  # the light is on the visible side of the surface
                    c = max(nx * lx + ny * ly + nz * lz, 0.0) * scale
                er += light_rgb[k, 0] * c
                eg += light_rgb[k, 1] * c
                eb += light_rgb[k, 2] * c
                if ks > 0.0 and c > 0.0:
                    h = _highlight(lights[k], lx, ly, lz, dx, dy, dz, ray_len[i], nx, ny, nz, mat_spec[mat, 1])
                    sr += ks * h * light_rgb[k, 0]
                    sg += ks * h * light_rgb[k, 1]
                    sb += ks * h * light_rgb[k, 2]
                if keep:
                    contrib[k, i] = c
            if ks > 0.0:
                image[i, 0] = math.sqrt(max(ar * er + sr, 0.0))
                image[i, 1] = math.sqrt(max(ag * eg + sg, 0.0))
                image[i, 2] = math.sqrt(max(ab * eb + sb, 0.0))
            else:
                image[i, 0] = math.sqrt(max(ar * er, 0.0))
                image[i, 1] = math.sqrt(max(ag * eg, 0.0))
                image[i, 2] = math.sqrt(max(ab * eb, 0.0))


@numba.njit(cache=True, nogil=True, parallel=True)
def _shadow_rays(contrib_k, depth, pos, gnrm, light, outside, rays):  # pragma: no cover - compiled
    """One occlusion ray per pixel towards one light (P, 6): from the hit point pushed off the surface along the
    facing normal to the light, where the light shines (contrib_k > 0); elsewhere a dummy ray that starts at
    ``outside`` (a point beyond the scene's bounding box) and points away from it, so it misses at once."""
    for i in numba.prange(contrib_k.shape[0]):
        if contrib_k[i] <= 0.0:
            for a in range(3):
                rays[i, a] = outside[a]
                rays[i, 3 + a] = 1.0
            continue
        eps = SHADOW_OFFSET * (1.0 + depth[i])
        for a in range(3):
            o = pos[i, a] + eps * gnrm[i, a]
            rays[i, a] = o
            rays[i, 3 + a] = light[1 + a] - o if light[0] == _KIND_POINT else _DIRECTIONAL_REACH * light[1 + a]


@numba.njit(cache=True, nogil=True, parallel=True)
def _occlude(occluded, contrib_k, dark):  # pragma: no cover - compiled
    """Where a lit pixel's occlusion ray is blocked: contrib_k = 0, dark = True."""
    for i in numba.prange(occluded.shape[0]):
        if occluded[i] and contrib_k[i] > 0.0:
            contrib_k[i] = 0.0
            dark[i] = True


@numba.njit(cache=True, nogil=True, parallel=True)
def _reshade(dark, contrib, light_rgb, ambient, albedo, image):  # pragma: no cover - compiled
    """image[i] = sqrt(albedo · (ambient + Σ_k light_rgb[k] · contrib[k, i])) where dark[i]."""
    for i in numba.prange(dark.shape[0]):
        if not dark[i]:
            continue
        for c in range(3):
            e = ambient[c]
            for k in range(contrib.shape[0]):
                e += light_rgb[k, c] * contrib[k, i]
            image[i, c] = math.sqrt(max(albedo[i, c] * e, 0.0))


# ------------------------------------------------------------------------------------------------------------------
class MeshRenderer:
    """Ray caster and shader of one :class:`MeshWorld` for one camera model (CPU).

    Building it merges the parts, builds the Embree BVH and the texture pyramids (≈ 0.5 s for a furnished room,
    seconds for hundreds of MB of textures); :meth:`render` then costs one Embree cast of the primary rays, one
    Numba shading pass and, with shadows, one occlusion cast per shadowed light. Measured on the project's 2-core
    machine at 320×256 while another job used about one core (``cpu_threads=None`` / ``1``): furnished ``rooms``
    worlds (80k–380k triangles) 13–17 / 20–27 ms per frame without shadows, 18–23 / 30–38 ms with one shadowed
    light; a synthetic 600k-triangle, 40-texture scene 19 / 30 ms and 27 / 45 ms (cast ≈ 10 / 20 ms, shading
    ≈ 8 / 10 ms, occlusion ≈ 6 / 12 ms). :attr:`timings` has the split of the last frame.

    :meth:`render` reuses scratch buffers: do not call it from two threads at once.

    Args:
        world: the scene (its materials' texture indices must be valid; textured parts need UVs).
        K_33: (3, 3) pinhole intrinsics (zero skew).
        width, height: image size in pixels.
        cpu_threads: threads of the Embree casts and the shading; None = all cores. Results do not depend on it.
            (Unlike torch's OpenMP, Embree and Numba's pool degrade gracefully on a busy machine: with two other
            busy processes on the 2 cores, 2 threads still took 27 ms against 46 ms with 1.)
        shadows: cast hard shadows (see the module docstring); default :data:`DEFAULT_SHADOWS`.
        shadow_lights: how many lights cast shadows when ``shadows`` is on: the brightest ones
            (``intensity · mean(colour)``, ties by order), the same in every frame so that the lighting of the
            world does not depend on the view.
        max_texture_size: largest texture side kept (a power of two).
        background: gamma-2 RGB of pixels whose ray hits nothing.
    """

    def __init__(self, world: MeshWorld, K_33: np.ndarray, width: int, height: int, *,
                 cpu_threads: int | None = None, shadows: bool = DEFAULT_SHADOWS, shadow_lights: int = 1,
                 max_texture_size: int = MAX_TEXTURE_SIZE,
                 background: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        K_33 = check_camera(K_33, width, height, cpu_threads)
        if shadow_lights < 0:
            raise ValueError(f"shadow_lights must be ≥ 0, got {shadow_lights}")
        self.world = world
        self.K_33 = K_33
        self.width, self.height = int(width), int(height)
        self.cpu_threads = cpu_threads
        self.shadows = bool(shadows)
        self.shadow_lights = int(shadow_lights)
        self.background = np.asarray(background, dtype=np.float64).reshape(3)
        #: seconds of the last :meth:`render`: ``cast`` (primary rays), ``shadow`` (occlusion casts), ``shade``
        #: (everything else: ray generation, shading, output), ``total``
        self.timings: dict[str, float] = {}

        fx, fy, cx, cy = K_33[0, 0], K_33[1, 1], K_33[0, 2], K_33[1, 2]
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        self._dirs_cam = np.ascontiguousarray(
            np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3))
        self._ray_len = np.linalg.norm(self._dirs_cam, axis=1)  # |R·d| = |d|
        self._inv_focal = 1.0 / math.sqrt(fx * fy)

        self._textures = build_texture_table(world.textures, max_texture_size)
        sizes = np.stack([self._textures.height[:, 0], self._textures.width[:, 0]], axis=1)
        self._mesh = merge_world(world, sizes)
        white = len(world.textures)
        self._mat_color = np.array([m.color for m in world.materials], dtype=np.float64).reshape(-1, 3)
        self._mat_emissive = np.array([m.emissive for m in world.materials], dtype=np.bool_)
        self._mat_slot = np.array([m.texture if m.texture >= 0 else white for m in world.materials], np.int64)
        self._mat_spec = np.array([(m.specular, m.shininess) for m in world.materials], np.float64).reshape(-1, 2)
        self._decode = np.square(np.arange(256, dtype=np.float64) / 255.0)
        self._lights, self._light_rgb = _light_table(world.lights)
        self._ambient = np.asarray(world.ambient, dtype=np.float64).reshape(3)
        power = self._light_rgb.mean(axis=1)
        self._shadow_order = [k for k in sorted(range(len(power)), key=lambda k: (-power[k], k)) if power[k] > 0]

        self._scene = self._raycasting_scene(np.ones(self.n_triangles, dtype=bool))
        self._outside = self._mesh.vertices_v3.max(axis=0).astype(np.float64) + 1e3  # dummy shadow-ray origin
        self._occluders: tuple[Any] | None = None  # (scene,) once built; differs from _scene with emissive parts
        self._scratch: dict[str, np.ndarray] = {}

    # ----------------------------------------------------------------------------------------------------------
    @property
    def n_triangles(self) -> int:
        """Triangles in the merged mesh."""
        return int(len(self._mesh.triangles_t3))

    @property
    def _nthreads(self) -> int:
        """Open3D's ``nthreads`` (0 = all cores)."""
        return 0 if self.cpu_threads is None else int(self.cpu_threads)

    def _raycasting_scene(self, keep_t: np.ndarray) -> Any:
        """An Embree scene of the triangles ``keep_t`` (BVH built now), or None when there are none."""
        if not keep_t.any():
            return None
        o3d = _open3d()
        scene = o3d.t.geometry.RaycastingScene()
        tris = self._mesh.triangles_t3 if keep_t.all() else np.ascontiguousarray(self._mesh.triangles_t3[keep_t])
        scene.add_triangles(o3d.core.Tensor.from_numpy(self._mesh.vertices_v3), o3d.core.Tensor.from_numpy(tris))
        scene.test_occlusions(o3d.core.Tensor.from_numpy(np.zeros((1, 6), np.float32)))  # commit: build the BVH
        return scene

    def _occlusion_scene(self) -> Any:
        """The scene of the shadow casters (all but emissive triangles and the lamps that host lights,
        :attr:`MeshWorld.light_hosts`), or None when there are none."""
        if self._occluders is None:
            hosts = [h for h in self.world.light_hosts if h > 0]
            skip = self._mesh.emissive_t | np.isin(self._mesh.info_t2[:, 1], hosts)
            scene = self._scene if not skip.any() else self._raycasting_scene(~skip)
            self._occluders = (scene,)  # built once, even when None
        return self._occluders[0]

    def _buffer(self, name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        """A scratch array reused across frames (fresh large arrays cost page faults in every frame)."""
        buf = self._scratch.get(name)
        if buf is None or buf.shape != shape:
            buf = self._scratch[name] = np.empty(shape, dtype)
        return buf

    # ----------------------------------------------------------------------------------------------------------
    def render(self, world_T_cam: np.ndarray) -> RenderOutput:
        """Ray-cast and shade one view.

        Args:
            world_T_cam: (4, 4) rigid camera-to-world pose.
        Returns:
            :class:`~videomvs.synthetic.render.RenderOutput` of fresh CPU tensors: ``depth_hw`` (H, W) float32
            camera z in metres (0 where the ray hits nothing); ``image_hw3`` (H, W, 3) float32 gamma-2 RGB,
            nominally in [0, 1] (above 1 where lights are bright); ``primitive_hw`` (H, W) **int32** object id of
            the hit (:attr:`MeshPart.object_id`: 0 = the room, k ≥ 1 = ``world.objects[k − 1]``, −1 = nothing
            hit) — unlike the procedural renderer's uint8 primitive index, since a room may hold over 255 objects.
        Raises:
            ValueError: the pose is not a finite rigid (4, 4) transform.
        """
        R, centre = _check_pose(world_T_cam)
        o3d = _open3d()
        t0 = time.perf_counter()
        n_pix = self.width * self.height
        shadowed = self._shadow_order[: self.shadow_lights] if self.shadows else []
        occluders = self._occlusion_scene() if shadowed else None
        keep = occluders is not None
        rays = self._buffer("rays", (n_pix, 6), np.float32)
        with _numba_threads(self.cpu_threads):
            _make_rays(self._dirs_cam, R, centre, rays)
        t1 = time.perf_counter()
        hit = self._scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self._nthreads)
        t2 = time.perf_counter()
        depth = np.empty(n_pix, np.float32)
        obj = np.empty(n_pix, np.int32)
        image = np.empty((n_pix, 3), np.float32)
        n_keep = n_pix if keep else 0
        pos, gnrm, albedo = (self._buffer(name, (n_keep, 3), np.float32) for name in ("pos", "gnrm", "albedo"))
        contrib = self._buffer("contrib", (len(self._lights) if keep else 0, n_keep), np.float32)
        tx = self._textures
        with _numba_threads(self.cpu_threads):
            _shade_kernel(self.width, rays, self._ray_len, hit["t_hit"].numpy(),
                          hit["primitive_ids"].numpy().view(np.int32), hit["primitive_uvs"].numpy(),
                          hit["primitive_normals"].numpy(), self._inv_focal, self._mesh.attributes_tc,
                          self._mesh.info_t2, self._mat_color, self._mat_emissive, self._mat_slot, self._mat_spec,
                          tx.offset,
                          tx.width, tx.height, tx.levels, tx.texels_n, self._decode, self._lights, self._light_rgb,
                          self._ambient, self.background, keep, depth, obj, image, pos, gnrm, albedo, contrib)
        shadow_s = self._shadows(occluders, shadowed, depth, image, pos, gnrm, albedo, contrib) if keep else 0.0
        shape = (self.height, self.width)
        out = RenderOutput(torch.from_numpy(depth.reshape(shape)), torch.from_numpy(image.reshape(*shape, 3)),
                           torch.from_numpy(obj.reshape(shape)))
        total = time.perf_counter() - t0
        self.timings = {"cast": t2 - t1, "shadow": shadow_s, "shade": total - (t2 - t1) - shadow_s, "total": total}
        return out

    def _shadows(self, occluders: Any, lights: list[int], depth: np.ndarray, image: np.ndarray, pos: np.ndarray,
                 gnrm: np.ndarray, albedo: np.ndarray, contrib: np.ndarray) -> float:
        """Take the light of ``lights`` away where it is occluded and re-shade those pixels of ``image``; returns
        the seconds spent in occlusion casts."""
        o3d = _open3d()
        rays = self._buffer("shadow_rays", (len(depth), 6), np.float32)
        dark = np.zeros(len(depth), dtype=bool)
        spent = 0.0
        with _numba_threads(self.cpu_threads):
            for k in lights:
                _shadow_rays(contrib[k], depth, pos, gnrm, self._lights[k], self._outside, rays)
                t0 = time.perf_counter()
                occluded = occluders.test_occlusions(o3d.core.Tensor.from_numpy(rays), tnear=0.0,
                                                     tfar=1.0 - SHADOW_OFFSET, nthreads=self._nthreads).numpy()
                spent += time.perf_counter() - t0
                _occlude(occluded, contrib[k], dark)
            _reshade(dark, contrib, self._light_rgb, self._ambient, albedo, image)
        return spent


@contextlib.contextmanager
def _numba_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` Numba threads (None = Numba's whole pool), restoring the previous setting."""
    previous = numba.get_num_threads()
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS if n is None
                          else max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(previous)


def _light_table(lights: list) -> tuple[np.ndarray, np.ndarray]:
    """(L, 5) kernel table (kind, position or unit direction towards the light, 1/falloff²) and (L, 3)
    intensity · colour."""
    table = np.zeros((len(lights), 5), np.float64)
    rgb = np.zeros((len(lights), 3), np.float64)
    for k, light in enumerate(lights):
        if isinstance(light, PointLight):
            table[k, 0] = _KIND_POINT
            table[k, 1:4] = light.position
            table[k, 4] = 1.0 / light.falloff ** 2
        elif isinstance(light, DirectionalLight):
            d = np.asarray(light.direction, dtype=np.float64)
            table[k, 0] = _KIND_DIRECTIONAL
            table[k, 1:4] = d / np.linalg.norm(d)
        else:
            raise TypeError(f"unsupported light {type(light).__name__}")
        rgb[k] = light.intensity * np.asarray(light.color, dtype=np.float64)
    return table, rgb


def _check_pose(world_T_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), centre (3,)) float64 of a finite rigid camera-to-world pose; ValueError otherwise."""
    T = np.asarray(world_T_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"world_T_cam must be a finite (4, 4) matrix, got shape {T.shape}")
    R = T[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0
            or np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-9):
        raise ValueError(f"world_T_cam must be a rigid transform (rotation and translation), got {T.tolist()}")
    return np.ascontiguousarray(R), np.ascontiguousarray(T[:3, 3])
