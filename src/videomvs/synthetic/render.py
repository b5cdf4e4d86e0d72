"""Vectorized ray casting and Lambertian shading of a :class:`~videomvs.synthetic.procedural.SceneGeometry` (torch).

For a camera ``world_T_cam`` and pinhole ``K_33`` every pixel ``(u, v)`` (centres at integer coordinates) casts
the ray ``C + t·R·K⁻¹(u, v, 1)``. The direction is *not* normalised: its camera-frame z is 1, so the ray
parameter ``t`` of a hit **is** the depth (camera z) of that hit; depth is exact up to float32 rounding.

Pass 1 keeps the nearest hit per pixel (a z-buffer): the room box seen from inside over the whole image, then
each primitive over the screen rectangle that bounds its projected corners (analytic intersections: slabs in
the object frame for boxes, the ray–plane formula for rectangles, quadratics for spheres and cylinders). Pass 2
sorts the pixels by the primitive they hit and computes, per primitive, the normal and texture coordinates of
its hits; textures are sampled trilinearly from mip-maps chosen by the pixel footprint, modulated by a smooth
world-space albedo field and shaded with ambient plus point/directional lights (no shadows), then encoded with
gamma 2.

Implementation notes (speed on CPU): misses are NaN, never branches: conditions ``x > 0, y > 0`` enter as
``+ 0 · (1 / relu(min(x, y)))``, which is NaN exactly where one fails; the z-buffer stores float64 keys whose
low bits hold the primitive index (a float32 depth converted to float64 has 29 zero low mantissa bits, so the
key orders exactly like the depth and loses nothing); faces of boxes, cylinders and the room are told apart
with ``floor`` of the normalised coordinates, not with comparisons. Conventions: ``docs/conventions.md``.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Iterator

import numpy as np
import torch

from videomvs.synthetic.procedural import (
    Box,
    Cylinder,
    DirectionalLight,
    PointLight,
    Quad,
    SceneGeometry,
    Sphere,
)
from videomvs.synthetic.textures import mipmaps

#: Smallest accepted ray parameter (= depth, metres) of a hit.
T_EPS = 1e-4
#: Largest number of objects a scene may hold (the z-buffer key keeps the index in 8 bits; 0 is the room).
MAX_OBJECTS = 255
_MISS = 1e30
_TINY = 1e-30  # keeps sqrt arguments away from 0, for which CPU sqrt takes a ~50x slower path
_ID_BITS = 0xFF
# texel offsets (u, v) per face axis and side that make the faces of one box (or a shared wall texture) differ:
# offset = A + B·side, side = ±1
_FACE_A = ((11.3, 23.9), (97.7, 131.1), (151.9, 61.3))
_FACE_B = ((37.0, 5.5), (-21.1, 44.9), (67.3, -13.7))


@dataclass
class RenderOutput:
    """One rendered view (torch tensors on the renderer's device).

    Attributes:
        depth_hw: (H, W) float32 depth in metres (camera z); every pixel hits something inside a closed room.
        image_hw3: (H, W, 3) float32 RGB (gamma 2), nominally in [0, 1] (may exceed 1 where lights are bright).
        primitive_hw: (H, W) uint8 index of the hit: 0 = room, k ≥ 1 = ``geometry.objects[k − 1]``.
    """

    depth_hw: torch.Tensor
    image_hw3: torch.Tensor
    primitive_hw: torch.Tensor


def check_camera(K_33: np.ndarray, width: int, height: int, cpu_threads: int | None) -> np.ndarray:
    """Validate a renderer's camera and thread count; returns ``K_33`` as float64.

    Raises:
        ValueError: ``K_33`` is not a (3, 3) zero-skew pinhole matrix, the size is not positive or
            ``cpu_threads`` is below 1.
    """
    K_33 = np.asarray(K_33, dtype=np.float64)
    if K_33.shape != (3, 3) or K_33[0, 1] != 0 or K_33[1, 0] != 0 or K_33[0, 0] <= 0 or K_33[1, 1] <= 0:
        raise ValueError(f"K_33 must be a (3, 3) zero-skew pinhole matrix, got {K_33!r}")
    if width < 1 or height < 1:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    if cpu_threads is not None and cpu_threads < 1:
        raise ValueError(f"cpu_threads must be ≥ 1 or None, got {cpu_threads}")
    return K_33


@contextlib.contextmanager
def limit_cpu_threads(n: int | None, device: torch.device) -> Iterator[None]:
    """Run the block with at most ``n`` torch intra-op threads when ``device`` is the CPU (restored afterwards).

    The renderer's tensors are small (≤ a few 10⁵ elements) and memory-bound: a second thread gains little on an
    idle machine, while on a machine shared with other jobs every parallel op waits for a descheduled thread
    (measured here: 1–2 frames/s with 2 threads against 15–40 with 1 under load). ``None`` leaves torch's
    setting alone. The setting is process-wide, so do not render from one Python thread while another one runs
    torch CPU work that needs all cores.
    """
    previous = torch.get_num_threads()
    if n is None or device.type != "cpu" or previous <= n:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _miss_unless(slack: torch.Tensor) -> torch.Tensor:
    """0 where ``slack > 0``, NaN elsewhere (and where ``slack`` is NaN): ``0 · (1 / relu(slack))``.

    (Not ``0 · sqrt(slack)``: producing NaN with sqrt of negative numbers is ~100× slower on CPU.)
    """
    return 0.0 * torch.reciprocal(torch.relu(slack))


def _on_face(ratio: torch.Tensor) -> torch.Tensor:
    """1.0 where a normalised coordinate ``ratio = |q| / half`` is on its bounding face (≥ 1 − 1e-4), else 0.0."""
    return torch.clamp(torch.floor(ratio + 1e-4), max=1.0)


class Renderer:
    """Ray caster for one scene and one camera model.

    Args:
        geometry: the scene (at most :data:`MAX_OBJECTS` objects).
        K_33: (3, 3) pinhole intrinsics (zero skew).
        width, height: image size in pixels.
        device: torch device to render on (``"cuda"`` renders on the GPU).
        cpu_threads: torch intra-op threads while rendering on the CPU (see :func:`limit_cpu_threads`);
            None = torch's current setting.
    """

    def __init__(self, geometry: SceneGeometry, K_33: np.ndarray, width: int, height: int, *,
                 device: str | torch.device = "cpu", cpu_threads: int | None = 1) -> None:
        K_33 = check_camera(K_33, width, height, cpu_threads)
        if len(geometry.objects) > MAX_OBJECTS:
            raise ValueError(f"at most {MAX_OBJECTS} objects, got {len(geometry.objects)}")
        for obj in geometry.objects:
            if not isinstance(obj, (Box, Sphere, Cylinder, Quad)):
                raise TypeError(f"unsupported primitive {type(obj).__name__}")
        self.geometry = geometry
        self.K_33 = K_33
        self.width, self.height = int(width), int(height)
        self.device = torch.device(device)
        self.cpu_threads = cpu_threads
        fx, fy, cx, cy = K_33[0, 0], K_33[1, 1], K_33[0, 2], K_33[1, 2]
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        self._ray_x = torch.tensor((u - cx) / fx, dtype=torch.float32, device=self.device)
        self._ray_y = torch.tensor((v - cy) / fy, dtype=torch.float32, device=self.device)
        self._focal = float(math.sqrt(fx * fy))
        self._corners = (np.stack([o.corners() for o in geometry.objects]) if geometry.objects
                         else np.zeros((0, 8, 3)))
        self._build_atlas(geometry.textures)

    # ----------------------------------------------------------------------------------------------------------
    # textures: every mip level of every texture is a tile of one 2-D atlas, with a 1-texel border copied from
    # the opposite side, so that one bilinear ``grid_sample`` per level wraps around correctly
    def _build_atlas(self, textures: list[np.ndarray]) -> None:
        if not textures:
            raise ValueError("the scene has no textures")
        size = textures[0].shape[0]
        for i, t in enumerate(textures):
            if t.shape != (size, size, 3):
                raise ValueError(f"texture {i} has shape {t.shape}, expected ({size}, {size}, 3)")
        pyramids = [mipmaps(t) for t in textures]
        n_tex, n_levels = len(textures), len(pyramids[0])
        cols = int(math.ceil(math.sqrt(n_tex)))
        rows = int(math.ceil(n_tex / cols))
        level_top, top = [], 0
        for lv in range(n_levels):
            level_top.append(top)
            top += rows * (pyramids[0][lv].shape[0] + 2)
        atlas = np.zeros((top, cols * (size + 2), 3), dtype=np.float32)
        origin = np.zeros((2, n_levels, n_tex), dtype=np.float32)  # (x, y) of texel (0, 0) of each tile
        for s_idx, pyramid in enumerate(pyramids):
            r, c = divmod(s_idx, cols)
            for lv, tile in enumerate(pyramid):
                n = tile.shape[0] + 2
                y0, x0 = level_top[lv] + r * n, c * n
                atlas[y0:y0 + n, x0:x0 + n] = np.pad(tile, ((1, 1), (1, 1), (0, 0)), mode="wrap")
                origin[:, lv, s_idx] = (x0 + 1, y0 + 1)
        dev = self.device
        self._atlas = torch.from_numpy(np.ascontiguousarray(atlas.transpose(2, 0, 1)))[None].to(dev)  # 1,3,H,W
        self._atlas_scale = (2.0 / (atlas.shape[1] - 1), 2.0 / (atlas.shape[0] - 1))
        self._origin = torch.from_numpy(origin.reshape(2, -1)).to(dev)  # index: level · n_tex + tex
        self._n_tex, self._n_levels = n_tex, n_levels
        sizes = [float(p.shape[0]) for p in pyramids[0]]
        self._lv_size = torch.tensor(sizes, dtype=torch.float32, device=dev)
        self._lv_scale = torch.tensor([2.0 ** -lv for lv in range(n_levels)], dtype=torch.float32, device=dev)

    def sample_texture(self, tex: torch.Tensor, x: torch.Tensor, y: torch.Tensor,
                       level: torch.Tensor) -> torch.Tensor:
        """Trilinear texture lookup with wrap-around.

        Args:
            tex: (P,) int64 texture slots.
            x, y: (P,) float32 level-0 texel coordinates (texel centres at integers), any range (wraps).
            level: (P,) float32 mip level ≥ 0 (log2 of the footprint in texels).
        Returns:
            (3, P) float32 RGB.
        """
        level = level.clamp(0.0, self._n_levels - 1.0)
        l0f = torch.floor(level)
        l0 = l0f.long()
        l1 = torch.clamp(l0 + 1, max=self._n_levels - 1)
        return torch.lerp(self._bilinear(l0, tex, x, y), self._bilinear(l1, tex, x, y), level - l0f)

    def _bilinear(self, lv: torch.Tensor, tex: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Bilinear lookup at mip levels ``lv`` (P,) int64 → (3, P)."""
        scale = torch.index_select(self._lv_scale, 0, lv)
        size = torch.index_select(self._lv_size, 0, lv)
        flat = lv * self._n_tex + tex
        bias = 0.5 * scale - 0.5  # level-0 texel centres at integers → level-l coordinates
        grid = torch.empty((x.shape[0], 2), dtype=torch.float32, device=x.device)
        for axis, coord in enumerate((x, y)):
            c = torch.addcmul(bias, coord, scale)
            c = c - size * torch.floor(c / size)  # wrap into [0, T_l)
            c = c + torch.index_select(self._origin[axis], 0, flat)  # atlas pixel coordinate
            grid[:, axis] = c * self._atlas_scale[axis] - 1.0  # (faster than torch.stack(..., dim=-1))
        return torch.nn.functional.grid_sample(self._atlas, grid.view(1, 1, -1, 2), mode="bilinear",
                                               padding_mode="border", align_corners=True)[0, :, 0]

    # ----------------------------------------------------------------------------------------------------------
    # pass 1: ray parameter of one primitive over a block of rays (NaN or ±inf = miss)
    @staticmethod
    def _box_t(b: Box, o, dx, dy, dz, inv) -> torch.Tensor:
        ox, oy, oz = o[0] - b.center[0], o[1] - b.center[1], o[2] - b.center[2]
        if b.yaw == 0.0:
            ix, iy, iz = inv
            lx, ly = ox, oy
        else:
            c, s = math.cos(b.yaw), math.sin(b.yaw)
            lx, ly = c * ox + s * oy, -s * ox + c * oy
            ix = torch.reciprocal(c * dx + s * dy)
            iy = torch.reciprocal(c * dy - s * dx)
            iz = inv[2]
        hx, hy, hz = b.half_size
        ax, bx = ix * (-hx - lx), ix * (hx - lx)
        ay, by = iy * (-hy - ly), iy * (hy - ly)
        az, bz = iz * (-hz - oz), iz * (hz - oz)
        t_near = torch.maximum(torch.maximum(torch.minimum(ax, bx), torch.minimum(ay, by)), torch.minimum(az, bz))
        t_far = torch.minimum(torch.minimum(torch.maximum(ax, bx), torch.maximum(ay, by)), torch.maximum(az, bz))
        return t_near + _miss_unless(torch.minimum(t_far - t_near, t_near - T_EPS))

    @staticmethod
    def _sphere_t(s: Sphere, o, dx, dy, dz, inv) -> torch.Tensor:
        ox, oy, oz = o[0] - s.center[0], o[1] - s.center[1], o[2] - s.center[2]
        a = dx * dx + dy * dy + dz * dz
        half_b = dx * ox + dy * oy + dz * oz
        c = ox * ox + oy * oy + oz * oz - s.radius * s.radius
        disc = half_b * half_b - a * c  # < 0 where the ray misses
        t = (-half_b - torch.sqrt(torch.relu(disc) + _TINY)) / a
        return t + _miss_unless(torch.minimum(disc, t - T_EPS))

    @staticmethod
    def _cylinder_t(cy: Cylinder, o, dx, dy, dz, inv) -> torch.Tensor:
        ox, oy, oz = o[0] - cy.center[0], o[1] - cy.center[1], o[2] - cy.center[2]
        a = dx * dx + dy * dy
        half_b = dx * ox + dy * oy
        c = ox * ox + oy * oy - cy.radius * cy.radius
        disc = half_b * half_b - a * c  # < 0 where the infinite cylinder is missed
        root = torch.sqrt(torch.relu(disc) + _TINY)
        inv_a = torch.reciprocal(a)
        t_in, t_out = (-half_b - root) * inv_a, (-half_b + root) * inv_a
        iz = inv[2]
        za, zb = iz * (-cy.half_height - oz), iz * (cy.half_height - oz)
        t_near = torch.maximum(t_in, torch.minimum(za, zb))
        t_far = torch.minimum(t_out, torch.maximum(za, zb))
        return t_near + _miss_unless(torch.minimum(torch.minimum(disc, t_far - t_near), t_near - T_EPS))

    @staticmethod
    def _quad_t(q: Quad, o, dx, dy, dz, inv) -> torch.Tensor:
        n = q.normal
        (ux, uy, uz), (vx, vy, vz) = q.axis_u, q.axis_v
        ox, oy, oz = o[0] - q.center[0], o[1] - q.center[1], o[2] - q.center[2]
        on = n[0] * ox + n[1] * oy + n[2] * oz
        t = -on / (n[0] * dx + n[1] * dy + n[2] * dz)
        a = (ux * ox + uy * oy + uz * oz) + t * (ux * dx + uy * dy + uz * dz)
        b = (vx * ox + vy * oy + vz * oz) + t * (vx * dx + vy * dy + vz * dz)
        slack = torch.minimum(torch.minimum(q.half_u - torch.abs(a), q.half_v - torch.abs(b)), t - T_EPS)
        return t + _miss_unless(slack)

    _INTERSECT = {Box: _box_t, Sphere: _sphere_t, Cylinder: _cylinder_t, Quad: _quad_t}

    def _screen_rects(self, world_T_cam: np.ndarray) -> list[tuple[int, int, int, int] | None]:
        """Per object, the pixel block ``(y0, y1, x0, x1)`` that contains its projection, or None if invisible."""
        if len(self._corners) == 0:
            return []
        R, C = world_T_cam[:3, :3], world_T_cam[:3, 3]
        cam = (self._corners - C) @ R  # (N, 8, 3) camera coordinates
        z = cam[..., 2]
        behind = z <= 1e-3
        zs = np.where(behind, 1.0, z)
        K = self.K_33
        u = K[0, 0] * cam[..., 0] / zs + K[0, 2]
        v = K[1, 1] * cam[..., 1] / zs + K[1, 2]
        rects: list[tuple[int, int, int, int] | None] = []
        for k in range(len(cam)):
            if behind[k].all():
                rects.append(None)
                continue
            if behind[k].any():
                rects.append((0, self.height, 0, self.width))
                continue
            x0 = max(int(math.floor(u[k].min())) - 1, 0)
            x1 = min(int(math.ceil(u[k].max())) + 2, self.width)
            y0 = max(int(math.floor(v[k].min())) - 1, 0)
            y1 = min(int(math.ceil(v[k].max())) + 2, self.height)
            rects.append((y0, y1, x0, x1) if x0 < x1 and y0 < y1 else None)
        return rects

    # ----------------------------------------------------------------------------------------------------------
    # pass 2: per hit point p (3, n): world normal (nx, ny, nz), texel coordinates (tx, ty), texture slot and
    # texel size (python numbers or (n,) tensors)
    def _room_surface(self, p: torch.Tensor):
        room = self.geometry.room
        lx, ly, lz = room.size
        x, y, z = p[0], p[1], p[2]
        # which axis (floor/ceiling first, then x walls, then y walls) and which side (0 = low, 1 = high)
        gz = 1.0 - torch.clamp(torch.floor(torch.minimum(z, lz - z) * 1e3), 0.0, 1.0)  # within 1 mm
        gx = (1.0 - torch.clamp(torch.floor(torch.minimum(x, lx - x) * 1e3), 0.0, 1.0)) * (1.0 - gz)
        gy = 1.0 - gz - gx
        sz = torch.clamp(torch.floor(z * (2.0 / lz)), 0.0, 1.0)
        sx = torch.clamp(torch.floor(x * (2.0 / lx)), 0.0, 1.0)
        sy = torch.clamp(torch.floor(y * (2.0 / ly)), 0.0, 1.0)
        m = room.materials  # floor, ceiling, x=0, x=Lx, y=0, y=Ly

        def per_face(values) -> torch.Tensor:
            f, c, x0, x1, y0, y1 = values
            return gz * (f + (c - f) * sz) + gx * (x0 + (x1 - x0) * sx) + gy * (y0 + (y1 - y0) * sy)

        tex = per_face([mat.texture for mat in m])
        texel = per_face([mat.texel_size for mat in m])
        normal = (gx * (1.0 - 2.0 * sx), gy * (1.0 - 2.0 * sy), gz * (1.0 - 2.0 * sz))
        u = gx * y + (1.0 - gx) * x
        v = gz * y + (1.0 - gz) * z
        off_u = gz * (_FACE_A[2][0] + _FACE_B[2][0] * sz) + gx * (_FACE_A[0][0] + _FACE_B[0][0] * sx) \
            + gy * (_FACE_A[1][0] + _FACE_B[1][0] * sy)
        off_v = gz * (_FACE_A[2][1] + _FACE_B[2][1] * sz) + gx * (_FACE_A[0][1] + _FACE_B[0][1] * sx) \
            + gy * (_FACE_A[1][1] + _FACE_B[1][1] * sy)
        return normal, u / texel + off_u, v / texel + off_v, tex, texel

    @staticmethod
    def _box_surface(b: Box, p: torch.Tensor):
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        px, py, pz = p[0] - b.center[0], p[1] - b.center[1], p[2] - b.center[2]
        qx, qy, qz = c * px + s * py, c * py - s * px, pz
        hx, hy, hz = b.half_size
        fx = _on_face(torch.abs(qx) * (1.0 / hx))
        fy = _on_face(torch.abs(qy) * (1.0 / hy)) * (1.0 - fx)
        fz = 1.0 - fx - fy
        sx, sy, sz = torch.sign(qx), torch.sign(qy), torch.sign(qz)
        nlx, nly, nlz = fx * sx, fy * sy, fz * sz
        normal = (c * nlx - s * nly, s * nlx + c * nly, nlz)
        u = fx * qy + (1.0 - fx) * qx
        v = fz * qy + (1.0 - fz) * qz
        off_u = fx * (_FACE_A[0][0] + _FACE_B[0][0] * sx) + fy * (_FACE_A[1][0] + _FACE_B[1][0] * sy) \
            + fz * (_FACE_A[2][0] + _FACE_B[2][0] * sz)
        off_v = fx * (_FACE_A[0][1] + _FACE_B[0][1] * sx) + fy * (_FACE_A[1][1] + _FACE_B[1][1] * sy) \
            + fz * (_FACE_A[2][1] + _FACE_B[2][1] * sz)
        m = b.material
        return normal, u * (1.0 / m.texel_size) + off_u, v * (1.0 / m.texel_size) + off_v, m.texture, m.texel_size

    @staticmethod
    def _sphere_surface(sp: Sphere, p: torch.Tensor):
        k = 1.0 / sp.radius
        nx, ny, nz = (p[0] - sp.center[0]) * k, (p[1] - sp.center[1]) * k, (p[2] - sp.center[2]) * k
        m = sp.material
        scale = sp.radius / m.texel_size
        u = torch.atan2(ny, nx) * scale
        v = torch.asin(nz.clamp(-1.0, 1.0)) * scale
        return (nx, ny, nz), u, v, m.texture, m.texel_size

    @staticmethod
    def _cylinder_surface(cy: Cylinder, p: torch.Tensor):
        qx, qy, qz = p[0] - cy.center[0], p[1] - cy.center[1], p[2] - cy.center[2]
        inv_rad = torch.rsqrt((qx * qx + qy * qy).clamp(min=1e-18))
        cap = _on_face(torch.abs(qz) * (1.0 / cy.half_height))
        side = 1.0 - cap
        normal = (side * qx * inv_rad, side * qy * inv_rad, cap * torch.sign(qz))
        u = cap * qx + side * (cy.radius * torch.atan2(qy, qx))
        v = cap * (qy + 5.0) + side * qz
        m = cy.material
        return normal, u * (1.0 / m.texel_size), v * (1.0 / m.texel_size), m.texture, m.texel_size

    @staticmethod
    def _quad_surface(q: Quad, p: torch.Tensor):
        n = q.normal
        qx, qy, qz = p[0] - q.center[0], p[1] - q.center[1], p[2] - q.center[2]
        (ux, uy, uz), (vx, vy, vz) = q.axis_u, q.axis_v
        m = q.material
        k = 1.0 / m.texel_size
        u = (ux * k) * qx + (uy * k) * qy + (uz * k) * qz
        v = (vx * k) * qx + (vy * k) * qy + (vz * k) * qz
        return (float(n[0]), float(n[1]), float(n[2])), u, v, m.texture, m.texel_size

    _SURFACE = {Box: _box_surface, Sphere: _sphere_surface, Cylinder: _cylinder_surface, Quad: _quad_surface}

    # ----------------------------------------------------------------------------------------------------------
    def render(self, world_T_cam: np.ndarray) -> RenderOutput:
        """Ray-cast and shade one view.

        Args:
            world_T_cam: (4, 4) camera-to-world pose; the camera centre must lie inside the room.
        Returns:
            :class:`RenderOutput` with depth, image and hit primitive per pixel.
        """
        with torch.no_grad(), limit_cpu_threads(self.cpu_threads, self.device):
            return self._render(world_T_cam)

    def _render(self, world_T_cam: np.ndarray) -> RenderOutput:
        world_T_cam = np.asarray(world_T_cam, dtype=np.float64)
        if world_T_cam.shape != (4, 4) or not np.isfinite(world_T_cam).all():
            raise ValueError(f"world_T_cam must be a finite (4, 4) matrix, got shape {world_T_cam.shape}")
        room = self.geometry.room
        R = world_T_cam[:3, :3].tolist()
        o = tuple(float(v) for v in world_T_cam[:3, 3])
        if not all(0.0 < o[i] < room.size[i] for i in range(3)):
            raise ValueError(f"camera centre {o} is outside the room [0, {room.size}]")
        rx, ry = self._ray_x, self._ray_y
        d = [R[i][0] * rx + R[i][1] * ry + R[i][2] for i in range(3)]  # (H, W) each, camera z = 1
        prim, depth_flat = self._zbuffer(world_T_cam, o, d)
        # pass 2, on pixels sorted by primitive
        sorted_prim, order = torch.sort(prim, stable=True)
        d_s = [torch.index_select(di.view(-1), 0, order) for di in d]
        t_s = torch.index_select(depth_flat, 0, order)
        p_s = torch.stack([o[i] + t_s * d_s[i] for i in range(3)])  # (3, P) world hit points
        attr = self._surface_attributes(sorted_prim, p_s)
        # normals facing the camera (two-sided rectangles); footprint → mip level
        nx, ny, nz = attr[0], attr[1], attr[2]
        n_dot_d = nx * d_s[0] + ny * d_s[1] + nz * d_s[2]
        facing = -torch.sign(n_dot_d)
        normal = (nx * facing, ny * facing, nz * facing)
        ray_len = torch.sqrt(d_s[0] * d_s[0] + d_s[1] * d_s[1] + d_s[2] * d_s[2])
        cos = (torch.abs(n_dot_d) / ray_len).clamp(min=0.05)
        footprint = t_s * ray_len * torch.rsqrt(cos) / (attr[6] * self._focal)
        level = torch.log2(footprint.clamp(min=1.0))
        albedo = self.sample_texture(attr[5].long(), attr[3], attr[4], level)  # (3, P)
        albedo_c = self._modulated_albedo(albedo, p_s)
        image = self._shade(albedo_c, self._irradiance(normal, p_s), order)
        return RenderOutput(depth_flat.view(self.height, self.width), image,
                            prim.view(self.height, self.width))

    def _zbuffer(self, world_T_cam: np.ndarray, o: tuple[float, ...],
                 d: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Pass 1: the z-buffer of float64 keys (depth bits | primitive index) of the rays ``o + t d``.

        Returns:
            ``(prim (H·W,) uint8: 0 the room, k the k-th object; depth (H·W,) float32: camera z of the hit)``.
        """
        room = self.geometry.room
        inv = [torch.reciprocal(di) for di in d]
        room_t = torch.minimum(
            torch.minimum(torch.maximum(-o[0] * inv[0], (room.size[0] - o[0]) * inv[0]),
                          torch.maximum(-o[1] * inv[1], (room.size[1] - o[1]) * inv[1])),
            torch.maximum(-o[2] * inv[2], (room.size[2] - o[2]) * inv[2]))
        keys = room_t.double()
        for k, (obj, rect) in enumerate(zip(self.geometry.objects, self._screen_rects(world_T_cam)), start=1):
            if rect is None:
                continue
            y0, y1, x0, x1 = rect
            t = self._INTERSECT[type(obj)](obj, o, d[0][y0:y1, x0:x1], d[1][y0:y1, x0:x1], d[2][y0:y1, x0:x1],
                                           [i[y0:y1, x0:x1] for i in inv])
            key = (torch.nan_to_num(t, nan=_MISS, posinf=_MISS).double().view(torch.int64) | k).view(torch.float64)
            block = keys[y0:y1, x0:x1]
            block.copy_(torch.minimum(block, key))
        bits = keys.view(torch.int64).view(-1)
        prim = (bits & _ID_BITS).to(torch.uint8)
        depth_flat = (bits & ~_ID_BITS).view(torch.float64).float()
        return prim, depth_flat

    def _surface_attributes(self, sorted_prim: torch.Tensor, p_s: torch.Tensor) -> torch.Tensor:
        """The surface attributes at the hit points ``p_s`` (3, P), sorted by primitive: (7, P) rows normal (3),
        texture coordinates tx, ty, texture index, texel size."""
        counts = torch.bincount(sorted_prim.long(), minlength=len(self.geometry.objects) + 1).tolist()
        attr = torch.empty((7, self.height * self.width), dtype=torch.float32, device=self.device)
        start = 0
        for k, count in enumerate(counts):
            if count == 0:
                continue
            sl = slice(start, start + count)
            start += count
            if k == 0:
                values = self._room_surface(p_s[:, sl])
            else:
                obj = self.geometry.objects[k - 1]
                values = self._SURFACE[type(obj)](obj, p_s[:, sl])
            normal, tx, ty, tex, texel = values
            for row, value in enumerate((*normal, tx, ty, tex, texel)):
                attr[row, sl] = value
        return attr

    def _modulated_albedo(self, albedo: torch.Tensor, p_s: torch.Tensor) -> list[torch.Tensor]:
        """The texture albedo (3, P) per channel, modulated by the scene's low-frequency albedo field."""
        field = self.geometry.albedo_field
        albedo_c = [albedo[c] for c in range(3)]
        if field.wave:
            modulation = [1.0, 1.0, 1.0]
            for k_vec, phase, amp in zip(field.wave, field.phase, field.amplitude):
                wave = torch.sin(k_vec[0] * p_s[0] + k_vec[1] * p_s[1] + k_vec[2] * p_s[2] + phase)
                modulation = [modulation[c] + amp[c] * wave for c in range(3)]
            albedo_c = [(albedo_c[c] * modulation[c]).clamp(0.0, 1.0) for c in range(3)]
        return albedo_c

    def _irradiance(self, normal: tuple[torch.Tensor, ...], p_s: torch.Tensor) -> list[tuple[object, torch.Tensor]]:
        """Each light with its Lambert term (P,) at the hit points (point lights with their falloff)."""
        nx, ny, nz = normal
        irradiance = []
        for light in self.geometry.lights:
            if isinstance(light, PointLight):
                lx, ly, lz = (light.position[i] - p_s[i] for i in range(3))
                dist2 = (lx * lx + ly * ly + lz * lz).clamp(min=1e-6)
                lambert = torch.relu(nx * lx + ny * ly + nz * lz) * torch.rsqrt(dist2)
                irradiance.append((light, lambert / (1.0 + dist2 * (1.0 / light.falloff ** 2))))
            elif isinstance(light, DirectionalLight):
                lx, ly, lz = light.direction
                irradiance.append((light, torch.relu(nx * lx + ny * ly + nz * lz)))
            else:
                raise TypeError(f"unsupported light {type(light).__name__}")
        return irradiance

    def _shade(self, albedo_c: list[torch.Tensor], irradiance: list[tuple[object, torch.Tensor]],
               order: torch.Tensor) -> torch.Tensor:
        """The (H, W, 3) image: albedo × sqrt(ambient + Σ lights), back in pixel order."""
        n_pix = self.height * self.width
        inv_order = torch.empty_like(order)
        inv_order.index_copy_(0, order, torch.arange(n_pix, device=self.device))
        image = torch.empty((self.height, self.width, 3), dtype=torch.float32, device=self.device)
        for c in range(3):
            shade = self.geometry.ambient[c]
            for light, e in irradiance:
                shade = shade + (light.intensity * light.color[c]) * e
            channel_s = albedo_c[c] * (torch.sqrt(torch.relu(shade) + _TINY) if torch.is_tensor(shade)
                                       else math.sqrt(max(shade, 0.0)))
            image[..., c] = torch.index_select(channel_s, 0, inv_order).view(self.height, self.width)
        return image
