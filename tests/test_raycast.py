"""The mesh renderer (:mod:`videomvs.synthetic.raycast`): exact depth of known geometry, texture lookups, lighting,
shadows, multi-view photometric consistency, determinism; and the mesh builders of :mod:`videomvs.synthetic.meshes`."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from videomvs.geometry import inverse_warp
from videomvs.synthetic.meshes import box_parts, quad_part, transformed, uv_sphere_part
from videomvs.synthetic.meshworld import MeshPart, MeshWorld, SurfaceMaterial
from videomvs.synthetic.raycast import MeshRenderer, build_texture_table, texture_pyramid
from videomvs.synthetic.procedural import DirectionalLight, FreeSpace, PointLight
from videomvs.synthetic.trajectory import look_rotation

W, H = 64, 48
K_TEST = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])


def _world(parts, materials, textures=(), lights=(), ambient=(1.0, 1.0, 1.0)) -> MeshWorld:
    return MeshWorld(list(parts), list(materials), list(textures), list(lights), ambient,
                     FreeSpace(np.zeros((1, 1), np.float32), 1.0), np.zeros((1, 3)), np.zeros(3), np.ones(3))


def _pose(yaw: float, pitch: float, centre, roll: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = look_rotation(yaw, pitch, roll)
    T[:3, 3] = centre
    return T


def _rays(pose: np.ndarray, K: np.ndarray = K_TEST, width: int = W, height: int = H):
    """(origin (3,), directions (H, W, 3)) float64 world rays with camera z = 1."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    return pose[:3, 3], d_cam @ pose[:3, :3].T


def _plane_hits(pose, centre, normal, K=K_TEST, width=W, height=H):
    """Analytic ray parameter (= depth) and world points of the rays on the plane through ``centre``."""
    o, d = _rays(pose, K, width, height)
    t = np.dot(np.asarray(centre) - o, normal) / (d @ normal)
    return t, o + t[..., None] * d


def _frame(normal):
    """Two unit vectors spanning the plane orthogonal to ``normal``."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(n, [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a)
    return a, np.cross(n, a)


# ------------------------------------------------------------------------------------------------------------------
# depth
def test_depth_of_a_tilted_plane_is_the_analytic_camera_z():
    n = np.array([0.6, -1.0, 0.7])
    n /= np.linalg.norm(n)
    c = np.array([0.3, 4.0, 1.2])
    a, b = _frame(n)
    corners = np.stack([c - 20 * a - 20 * b, c + 20 * a - 20 * b, c + 20 * a + 20 * b, c - 20 * a + 20 * b])
    world = _world([quad_part(corners, 0, object_id=7)], [SurfaceMaterial((0.5, 0.5, 0.5))])
    pose = _pose(math.pi / 2 + 0.2, -0.1, (0.1, 0.0, 1.0), roll=0.05)
    out = MeshRenderer(world, K_TEST, W, H).render(pose)
    t, _ = _plane_hits(pose, c, n)
    assert out.depth_hw.dtype == torch.float32 and out.depth_hw.shape == (H, W)
    assert t.min() > 2.0 and t.max() / t.min() > 1.3  # a real slant
    np.testing.assert_allclose(out.depth_hw.numpy(), t, rtol=1e-5, atol=0)
    assert (out.primitive_hw.numpy() == 7).all()


def _slab(o, d, lo, hi):
    """Slab entry and exit ray parameters (H, W) of the box [lo, hi] (float64)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - o) / d, (hi - o) / d
    return np.minimum(t0, t1).max(axis=-1), np.maximum(t0, t1).min(axis=-1)


def test_depth_inside_a_closed_box_room_with_a_rotated_cube():
    size = np.array([4.0, 3.0, 2.5])
    cube_c, cube_h, yaw = np.array([2.6, 2.0, 0.8]), np.array([0.3, 0.25, 0.35]), 0.4
    parts = box_parts(size / 2, size / 2, [0, 1, 2, 3, 4, 5]) + box_parts(cube_c, cube_h, 0, yaw=yaw, object_id=1)
    world = _world(parts, [SurfaceMaterial((0.5, 0.5, 0.5))] * 6)
    assert world.n_triangles == 24
    centre = np.array([1.0, 0.6, 1.2])
    look = cube_c - centre
    pose = _pose(math.atan2(look[1], look[0]) + 0.15, -0.2, centre)
    out = MeshRenderer(world, K_TEST, W, H).render(pose)

    o, d = _rays(pose)
    _, room_t = _slab(o, d, np.zeros(3), size)  # seen from inside: the exit of the room box
    rz = np.array([[math.cos(yaw), math.sin(yaw), 0.0], [-math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    near, far = _slab(rz @ (o - cube_c), d @ rz.T, -cube_h, cube_h)  # in the cube's frame
    on_cube = (near <= far) & (near > 0)
    expected = np.where(on_cube, near, room_t)
    clear = np.abs(far - near) > 1e-4 * np.maximum(near, 1.0)  # rays grazing a cube edge may go either way
    clear |= ~on_cube & (near > far + 1e-4 * np.abs(far))
    assert on_cube.sum() > 100 and (~on_cube).sum() > 100 and clear.mean() > 0.95
    np.testing.assert_allclose(out.depth_hw.numpy()[clear], expected[clear], rtol=1e-5, atol=0)
    np.testing.assert_array_equal(out.primitive_hw.numpy()[clear], on_cube[clear].astype(np.int32))
    assert out.primitive_hw.dtype == torch.int32


def test_t_hit_is_in_units_of_the_direction_length():
    """What MeshRenderer relies on: Open3D's ``t_hit`` multiplies the (unnormalised) direction."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor.from_numpy(np.array([[-1, -1, 5], [3, -1, 5], [-1, 3, 5]], np.float32)),
                        o3d.core.Tensor.from_numpy(np.array([[0, 1, 2]], np.uint32)))
    rays = np.array([[0, 0, 0, 0.1, 0.2, 1.0], [0, 0, 0, 0.2, 0.4, 2.0], [0, 0, 0, 0, 0, -1]], np.float32)
    t = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy()
    np.testing.assert_allclose(t[:2], [5.0, 2.5], rtol=1e-6)
    assert np.isinf(t[2])


# ------------------------------------------------------------------------------------------------------------------
# textures
QUADRANTS = np.array([[200, 30, 30], [30, 200, 30], [30, 30, 200], [220, 220, 40]], np.uint8)  # TL, TR, BL, BR


def _quadrant_texture(n: int = 8) -> np.ndarray:
    tex = np.empty((n, n, 3), np.uint8)
    h = n // 2
    tex[:h, :h], tex[:h, h:], tex[h:, :h], tex[h:, h:] = QUADRANTS
    return tex


def _facing_quad_scene(texture, tile_size=None, half=1.0, distance=3.0):
    """An emissive textured quad at y = distance facing a camera at the origin that looks along +y (image right
    = +x, image up = +z), corners bottom-left first so the texture is upright."""
    corners = np.array([[-half, distance, -half], [half, distance, -half], [half, distance, half],
                        [-half, distance, half]])
    world = _world([quad_part(corners, 0, tile_size=tile_size)], [SurfaceMaterial((1.0, 1.0, 1.0), 0, True)],
                   [texture])
    pose = _pose(math.pi / 2, 0.0, (0.0, 0.0, 0.0))
    _, points = _plane_hits(pose, corners[0], np.array([0.0, 1.0, 0.0]))
    inside = (np.abs(points[..., 0]) < half) & (np.abs(points[..., 2]) < half)
    scale = 1.0 if tile_size is None else 2 * half / tile_size
    u = (points[..., 0] + half) / (2 * half) * scale
    v = (points[..., 2] + half) / (2 * half) * scale
    return world, pose, inside, u, v


def _expected_quadrants(u, v, n=8, margin=0.02):
    """Expected gamma-2 colour (H, W, 3) where a bilinear lookup of the quadrant texture is a pure quadrant colour
    (``mask``): texel coordinate within [0, n/2 − 1] of a quadrant (texel centres at integers), with a margin."""
    x = np.mod(u, 1.0) * n - 0.5  # texel coordinates; row 0 is the top (v = 1)
    y = (1.0 - np.mod(v, 1.0)) * n - 0.5
    h = n // 2
    qx, qy = (x >= h - 0.5).astype(int), (y >= h - 0.5).astype(int)
    lx, ly = x - qx * h, y - qy * h  # within the quadrant
    m = margin * n
    mask = (lx > m) & (lx < h - 1 - m) & (ly > m) & (ly < h - 1 - m)
    colour = QUADRANTS[qy * 2 + qx].astype(np.float64) / 255.0
    return colour, mask


@pytest.mark.parametrize("tile_size", [None, 1.0])
def test_emissive_texture_shows_its_texels_upright_and_repeats(tile_size):
    world, pose, inside, u, v = _facing_quad_scene(_quadrant_texture(), tile_size)
    out = MeshRenderer(world, K_TEST, W, H).render(pose)
    colour, mask = _expected_quadrants(u, v)
    mask &= inside
    assert mask.sum() > (60 if tile_size is None else 30)
    np.testing.assert_allclose(out.image_hw3.numpy()[mask], colour[mask], atol=2e-6)
    image = out.image_hw3.numpy()
    # upright: the top-left quadrant colour is up and left
    rows, cols = np.nonzero(mask & (np.abs(colour - QUADRANTS[0] / 255.0).sum(-1) < 1e-6))
    assert rows.mean() < H / 2 and cols.mean() < W / 2
    if tile_size is not None:  # two repeats each way: all four quadrants appear in every image quarter
        assert len(np.unique(image[mask & (u < 1) & (v < 1)].round(4), axis=0)) == 4


def test_minified_checker_averages_in_linear_light():
    """A 1-texel black/white checker seen from far away filters to mean linear 0.5 → gamma-2 sqrt(0.5)."""
    n = 64
    checker = ((np.indices((n, n)).sum(0) % 2) * 255).astype(np.uint8)[..., None].repeat(3, axis=2)
    world, pose, inside, _, _ = _facing_quad_scene(checker, tile_size=0.01)
    out = MeshRenderer(world, K_TEST, W, H).render(pose)
    np.testing.assert_allclose(out.image_hw3.numpy()[inside], math.sqrt(0.5), atol=2e-3)


def test_texture_pyramid_resizes_to_powers_of_two_and_keeps_the_linear_mean():
    rng = np.random.default_rng(0)
    tex = rng.integers(0, 256, (100, 37, 3), dtype=np.uint8)
    levels = texture_pyramid(tex, max_size=64)
    assert [lv.shape[:2] for lv in levels] == [(64, 32), (32, 16), (16, 8), (8, 4), (4, 2), (2, 1), (1, 1)]
    mean_linear = np.mean((tex / 255.0) ** 2, axis=(0, 1))
    np.testing.assert_allclose((levels[-1][0, 0] / 255.0) ** 2, mean_linear, atol=0.01)
    square = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    np.testing.assert_array_equal(texture_pyramid(square)[0], square)  # powers of two keep their bytes


def test_texture_table_tiled_addressing():
    rng = np.random.default_rng(1)
    textures = [rng.integers(0, 256, (32, 8, 3), dtype=np.uint8), rng.integers(0, 256, (4, 16, 3), dtype=np.uint8)]
    table = build_texture_table(textures)
    assert table.levels.tolist() == [6, 5, 1]  # + the white slot
    for s, tex in enumerate(textures):
        for lv, level in enumerate(texture_pyramid(tex)):
            w, h = int(table.width[s, lv]), int(table.height[s, lv])
            assert level.shape[:2] == (h, w)
            y, x = np.mgrid[0:h, 0:w]
            idx = table.offset[s, lv] + ((y >> 2) * max(w >> 2, 1) + (x >> 2)) * 16 + (y & 3) * 4 + (x & 3)
            packed = table.texels_n[idx]
            rgb = np.stack([(packed >> (8 * c)) & 255 for c in range(3)], axis=-1)
            np.testing.assert_array_equal(rgb, level)
    assert table.texels_n[table.offset[2, 0]] & 0xFFFFFF == 0xFFFFFF


# ------------------------------------------------------------------------------------------------------------------
# lighting and shadows
FLOOR_COLOUR = np.array([0.6, 0.5, 0.4])
AMBIENT = np.array([0.05, 0.06, 0.07])
LAMP = PointLight((0.5, 2.0, 1.5), 2.0, (1.0, 0.9, 0.8), falloff=2.5)


def _floor(material: int = 0) -> MeshPart:
    return quad_part(np.array([[-10, -10, 0], [10, -10, 0], [10, 10, 0], [-10, 10, 0]], float), material)


def _lit_floor_expected(points):
    to_light = np.asarray(LAMP.position) - points
    dist2 = (to_light ** 2).sum(-1)
    lambert = np.maximum(to_light[..., 2], 0.0) / np.sqrt(dist2)
    e = AMBIENT + LAMP.intensity * np.asarray(LAMP.color) * (lambert / (1.0 + dist2 / LAMP.falloff ** 2))[..., None]
    return np.sqrt(FLOOR_COLOUR * e)


FLOOR_POSE = _pose(math.pi / 2, -0.6, (0.3, 0.0, 1.6))


@pytest.mark.parametrize("shadows", [False, True])
def test_point_light_on_a_lambertian_plane_follows_the_formula(shadows):
    world = _world([_floor()], [SurfaceMaterial(tuple(FLOOR_COLOUR))], lights=[LAMP], ambient=tuple(AMBIENT))
    out = MeshRenderer(world, K_TEST, W, H, shadows=shadows).render(FLOOR_POSE)
    _, points = _plane_hits(FLOOR_POSE, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(out.image_hw3.numpy(), _lit_floor_expected(points), rtol=1e-5, atol=1e-6)


def test_shadow_of_a_box_under_the_light_and_emissive_parts_cast_none():
    occluder = box_parts((0.5, 2.0, 0.75), (0.2, 0.2, 0.05), 0, object_id=1)
    shade = box_parts(LAMP.position, (0.15, 0.15, 0.1), 1, object_id=2)  # an emissive lamp shade around the light
    mats = [SurfaceMaterial(tuple(FLOOR_COLOUR)), SurfaceMaterial((1.0, 1.0, 0.9), emissive=True)]
    world = _world([_floor()] + occluder + shade, mats, lights=[LAMP], ambient=tuple(AMBIENT))
    pose = _pose(math.pi / 2, -0.75, (0.3, 0.2, 1.7))
    lit = MeshRenderer(world, K_TEST, W, H, shadows=False).render(pose)
    shadowed = MeshRenderer(world, K_TEST, W, H, shadows=True).render(pose)
    _, points = _plane_hits(pose, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    floor = shadowed.primitive_hw.numpy() == 0
    # the box (0.4 m wide, halfway between the light and the floor) shadows a 0.8 m square below it
    dist = np.abs(points[..., :2] - np.array([0.5, 2.0])).max(axis=-1)
    umbra, open_floor = floor & (dist < 0.35), floor & (dist > 0.45)
    assert umbra.sum() > 20 and open_floor.sum() > 200
    np.testing.assert_allclose(shadowed.image_hw3.numpy()[umbra], np.sqrt(FLOOR_COLOUR * AMBIENT)[None]
                               .repeat(umbra.sum(), 0), rtol=1e-5)
    np.testing.assert_allclose(lit.image_hw3.numpy()[floor], _lit_floor_expected(points)[floor], rtol=1e-5)
    np.testing.assert_array_equal(shadowed.image_hw3.numpy()[open_floor], lit.image_hw3.numpy()[open_floor])
    at_lamp = MeshRenderer(world, K_TEST, W, H, shadows=True).render(_pose(math.pi / 2, 0.0, (0.5, 0.0, 1.5)))
    shade_px = at_lamp.primitive_hw.numpy() == 2
    assert shade_px.sum() > 20  # the emissive shade shows its colour, unlit
    np.testing.assert_allclose(at_lamp.image_hw3.numpy()[shade_px], np.sqrt([1.0, 1.0, 0.9])[None]
                               .repeat(shade_px.sum(), 0), rtol=1e-6)


def _sphere_world(part: MeshPart) -> MeshWorld:
    return _world([part], [SurfaceMaterial((0.8, 0.8, 0.8))], lights=[PointLight((1.5, -2.0, 2.0), 3.0)],
                  ambient=(0.02, 0.02, 0.02))


def test_smooth_vertex_normals_are_used_and_oriented_by_the_winding():
    centre, radius = np.array([0.0, 3.0, 0.0]), 0.8
    sphere = uv_sphere_part(centre, radius, 0, n_lon=96, n_lat=48)
    pose = _pose(math.pi / 2, 0.0, (0.0, 0.0, 0.0))
    out = MeshRenderer(_sphere_world(sphere), K_TEST, W, H).render(pose)
    hit = out.primitive_hw.numpy() == 0
    assert hit.sum() > 200
    o, d = _rays(pose)
    p = o + out.depth_hw.numpy()[..., None].astype(np.float64) * d
    n = (p - centre) / np.linalg.norm(p - centre, axis=-1, keepdims=True)  # the true sphere normal
    light = np.array([1.5, -2.0, 2.0])
    to_light = light - p
    dist2 = (to_light ** 2).sum(-1)
    lambert = np.maximum((n * to_light).sum(-1), 0.0) / np.sqrt(dist2)
    expected = np.sqrt(0.8 * (0.02 + 3.0 * lambert / (1.0 + dist2 / 2.5 ** 2)))
    bright = hit & (lambert > 0.3)
    assert bright.sum() > 100
    np.testing.assert_allclose(out.image_hw3.numpy()[bright][:, 0], expected[bright], rtol=0.01)

    # the same surface with reversed winding, inward normals, or both, renders the same
    reversed_winding = MeshPart(sphere.vertices_v3, sphere.triangles_t3[:, ::-1].copy(), sphere.uv_v2,
                                sphere.normals_v3, 0)
    inward = MeshPart(sphere.vertices_v3, sphere.triangles_t3, sphere.uv_v2, -sphere.normals_v3, 0)
    both = MeshPart(sphere.vertices_v3, reversed_winding.triangles_t3, sphere.uv_v2, -sphere.normals_v3, 0)
    for part in (reversed_winding, inward, both):
        other = MeshRenderer(_sphere_world(part), K_TEST, W, H).render(pose)
        np.testing.assert_allclose(other.image_hw3.numpy(), out.image_hw3.numpy(), atol=1e-5)


def test_directional_light():
    sun = DirectionalLight((0.0, 0.6, 0.8), 0.7, (1.0, 0.95, 0.9))
    world = _world([_floor()], [SurfaceMaterial(tuple(FLOOR_COLOUR))], lights=[sun], ambient=tuple(AMBIENT))
    out = MeshRenderer(world, K_TEST, W, H).render(FLOOR_POSE)
    expected = np.sqrt(FLOOR_COLOUR * (AMBIENT + 0.7 * np.array([1.0, 0.95, 0.9]) * 0.8))
    np.testing.assert_allclose(out.image_hw3.numpy().reshape(-1, 3), expected[None].repeat(W * H, 0), rtol=1e-5)


# ------------------------------------------------------------------------------------------------------------------
# multi-view consistency
def _smooth_texture(rng: np.random.Generator, n: int = 64, cells: int = 8) -> np.ndarray:
    small = rng.integers(0, 256, (cells, cells, 3), dtype=np.uint8)
    return cv2.resize(small, (n, n), interpolation=cv2.INTER_CUBIC)


def _textured_room() -> MeshWorld:
    rng = np.random.default_rng(3)
    textures = [_smooth_texture(rng, cells=4) for _ in range(8)]
    mats = [SurfaceMaterial((1.0, 1.0, 1.0), i) for i in range(8)]
    size = np.array([4.0, 3.5, 2.6])
    parts = box_parts(size / 2, size / 2, [0, 1, 2, 3, 4, 5], tile_size=1.0)
    parts += box_parts((2.8, 2.4, 0.5), (0.4, 0.3, 0.5), 6, yaw=0.3, tile_size=0.6, object_id=1)
    parts += box_parts((1.6, 2.9, 1.0), (0.25, 0.25, 0.2), 7, yaw=-0.5, tile_size=0.6, object_id=2)
    return _world(parts, mats, textures, lights=[], ambient=(1.0, 1.0, 1.0))


def test_two_views_of_a_textured_room_are_photometrically_consistent():
    width, height = 128, 96
    K = np.array([[100.0, 0.0, 63.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]])
    renderer = MeshRenderer(_textured_room(), K, width, height)
    pose_a = _pose(math.radians(60), -0.15, (1.2, 0.6, 1.3))
    pose_b = _pose(math.radians(62), -0.13, (1.38, 0.64, 1.33))  # 18 cm and 2° away
    a, b = renderer.render(pose_a), renderer.render(pose_b)
    b_T_a = torch.from_numpy(np.linalg.inv(pose_b) @ pose_a).float()[None]
    K_t = torch.from_numpy(K).float()[None]
    depth_a = a.depth_hw[None, None]
    image_b = b.image_hw3.permute(2, 0, 1)[None]

    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays_a = torch.from_numpy(np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1))

    def mad(depth):
        warped = inverse_warp(image_b, depth, b_T_a, K_t)[0].permute(1, 2, 0)
        inside = inverse_warp(torch.ones_like(image_b[:, :1]), depth, b_T_a, K_t)[0, 0] > 0.999
        # occlusions: the depth of A's points in B's camera against B's own depth there
        z_b = (rays_a.float() * depth[0, 0, ..., None]) @ b_T_a[0, :3, :3].T[:, 2] + b_T_a[0, 2, 3]
        warped_depth = inverse_warp(b.depth_hw[None, None], depth, b_T_a, K_t)[0, 0]
        valid = inside & ((warped_depth - z_b).abs() < 0.01 * z_b)
        return (warped - a.image_hw3).abs()[valid].mean().item(), valid.float().mean().item()

    good, valid_fraction = mad(depth_a)
    wrong, _ = mad(depth_a * 1.25)
    assert valid_fraction > 0.6
    assert good < 0.02, good
    assert wrong > 3 * good, (good, wrong)


# ------------------------------------------------------------------------------------------------------------------
# determinism, outputs, errors
def test_renders_are_deterministic_across_calls_and_thread_counts():
    world = _textured_room()
    world.lights = [PointLight((2.0, 1.7, 2.4), 1.5), PointLight((0.5, 0.5, 2.0), 0.8)]
    world.ambient = (0.1, 0.1, 0.1)
    pose = _pose(math.radians(50), -0.2, (1.0, 0.8, 1.4))
    one = MeshRenderer(world, K_TEST, W, H, cpu_threads=1, shadows=True, shadow_lights=2)
    two = MeshRenderer(world, K_TEST, W, H, cpu_threads=2, shadows=True, shadow_lights=2)
    first, again, other = one.render(pose), one.render(pose), two.render(pose)
    for out in (again, other):
        for name in ("depth_hw", "image_hw3", "primitive_hw"):
            assert torch.equal(getattr(first, name), getattr(out, name)), name
    assert first.image_hw3.shape == (H, W, 3) and first.image_hw3.dtype == torch.float32
    assert first.depth_hw.min() > 0 and torch.isfinite(first.image_hw3).all()
    assert set(first.primitive_hw.unique().tolist()) <= {0, 1, 2}
    assert first.image_hw3.data_ptr() != again.image_hw3.data_ptr()  # fresh outputs each frame
    assert set(one.timings) == {"cast", "shadow", "shade", "total"}


def test_rays_that_hit_nothing_get_depth_zero_and_the_background():
    quad = quad_part(np.array([[-0.3, 3, -0.3], [0.3, 3, -0.3], [0.3, 3, 0.3], [-0.3, 3, 0.3]], float), 0)
    world = _world([quad], [SurfaceMaterial((0.5, 0.5, 0.5))], ambient=(1.0, 1.0, 1.0))
    out = MeshRenderer(world, K_TEST, W, H, background=(0.25, 0.5, 0.75)).render(_pose(math.pi / 2, 0.0, (0, 0, 0)))
    miss = out.primitive_hw.numpy() == -1
    assert 0 < (~miss).sum() < miss.sum()
    assert (out.depth_hw.numpy()[miss] == 0).all() and (out.depth_hw.numpy()[~miss] > 2.9).all()
    np.testing.assert_array_equal(out.image_hw3.numpy()[miss], np.tile(np.float32([0.25, 0.5, 0.75]), (miss.sum(), 1)))
    np.testing.assert_allclose(out.image_hw3.numpy()[~miss], math.sqrt(0.5), rtol=1e-6)


def test_bad_inputs_raise():
    world = _world([_floor()], [SurfaceMaterial((0.5, 0.5, 0.5))])
    renderer = MeshRenderer(world, K_TEST, W, H)
    good = FLOOR_POSE
    scaled = good.copy()
    scaled[:3, :3] *= 2.0
    nan = good.copy()
    nan[0, 3] = np.nan
    for bad in (good[:3], nan, scaled):
        with pytest.raises(ValueError):
            renderer.render(bad)
    with pytest.raises(ValueError, match="no UVs"):
        MeshRenderer(_world([MeshPart(_floor().vertices_v3, _floor().triangles_t3, None, None, 0)],
                            [SurfaceMaterial((1, 1, 1), 0)], [_quadrant_texture()]), K_TEST, W, H)
    with pytest.raises(ValueError, match="material"):
        MeshRenderer(_world([_floor(material=3)], [SurfaceMaterial((1, 1, 1))]), K_TEST, W, H)
    with pytest.raises(ValueError):
        MeshRenderer(_world([], []), K_TEST, W, H)
    with pytest.raises(ValueError):
        MeshRenderer(world, K_TEST[:2], W, H)


# ------------------------------------------------------------------------------------------------------------------
# mesh builders
def test_mesh_builders():
    q = quad_part(np.array([[0, 0, 0], [2, 0, 0], [2, 0, 1], [0, 0, 1]], float), 3, tile_size=(0.5, 0.25),
                  object_id=4)
    np.testing.assert_allclose(q.uv_v2, [[0, 0], [4, 0], [4, 4], [0, 4]], atol=1e-6)
    assert q.material == 3 and q.object_id == 4 and q.triangles_t3.shape == (2, 3)
    parts = box_parts((1, 2, 3), (0.5, 0.5, 0.5), [0, 1, 2, 3, 4, 5], yaw=0.3)
    assert [p.material for p in parts] == [0, 1, 2, 3, 4, 5] and sum(len(p.triangles_t3) for p in parts) == 12
    v = np.concatenate([p.vertices_v3 for p in parts])
    np.testing.assert_allclose(np.linalg.norm(v - np.array([1, 2, 3]), axis=1), math.sqrt(0.75), rtol=1e-6)
    for p in parts[2:]:  # side faces: v runs up
        assert p.uv_v2[3, 1] > p.uv_v2[0, 1] and abs(p.vertices_v3[3, 2] - p.vertices_v3[0, 2] - 1) < 1e-6
    s = uv_sphere_part((0, 0, 0), 2.0, 0, n_lon=8, n_lat=4)
    assert len(s.triangles_t3) == 2 * 8 * 3
    np.testing.assert_allclose(np.linalg.norm(s.normals_v3, axis=1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(s.vertices_v3, 2.0 * s.normals_v3, atol=1e-6)
    T = np.eye(4)
    T[:3, :3] = look_rotation(0.7, 0.1)
    T[:3, 3] = (1, 2, 3)
    moved = transformed(s, T)
    np.testing.assert_allclose(moved.vertices_v3 - T[:3, 3], 2.0 * moved.normals_v3, atol=1e-5)
