"""Headless preview images of coloured triangle meshes: a small NumPy z-buffer rasteriser.

Open3D's ``OffscreenRenderer`` needs EGL or Vulkan, which headless CI machines usually lack (here it fails with
"Failed to load vulkan library"), so the preview is rasterised in NumPy instead: perspective pinhole camera
(OpenCV axes, docs/conventions.md), per-pixel depth test, perspective-correct interpolation of per-vertex
colours, and flat two-sided shading with a light along the optical axis (``ambient + diffuse·|n·l|``) so that shape is visible even on
uncoloured meshes. It is vectorised per batch of triangles of similar screen size and renders a 100k-triangle
mesh at 640×480 in about a second.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

_FRAGMENT_BUDGET = 2_000_000  # candidate pixels evaluated per vectorised batch


def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    if not n > 1e-12:
        raise ValueError(f"cannot normalise a zero vector {v}")
    return v / n


def look_at(eye_3: np.ndarray, target_3: np.ndarray, up_3: np.ndarray) -> np.ndarray:
    """Camera-to-world pose of an OpenCV camera at ``eye`` looking at ``target`` (+z forward, +y down).

    Args:
        eye_3: camera centre in world coordinates.
        target_3: point the optical axis goes through.
        up_3: approximate world "up" direction (the image's upward direction, i.e. −y of the camera).

    Returns:
        4×4 float64 ``world_T_cam``.
    """
    eye = np.asarray(eye_3, dtype=np.float64)
    z = _normalize(np.asarray(target_3, dtype=np.float64) - eye)
    up = np.asarray(up_3, dtype=np.float64)
    x = np.cross(-up, z)  # right = down × forward (x = y × z for right-handed OpenCV axes)
    if np.linalg.norm(x) < 1e-9:  # up parallel to the view direction: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x = _normalize(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


def preview_camera(
    vertices_v3: np.ndarray,
    size_wh: tuple[int, int] = (640, 480),
    trajectory_world_T_cam: np.ndarray | None = None,
    fov_deg: float = 60.0,
    elevation_deg: float = 25.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Choose a viewpoint that sees a mesh's whole bounding box.

    The viewing direction is the mean optical axis of ``trajectory_world_T_cam`` (the way the capture looked at
    the scene), tilted down by ``elevation_deg`` about the cameras' mean up direction; without a trajectory it
    is world +z with world −y up. The camera backs off from the bounding-box centre until the bounding sphere
    fits the field of view, then zooms (focal length and principal point) so that the projected mesh fills
    92 % of the image, centred.

    Args:
        vertices_v3: V×3 mesh vertices.
        size_wh: image size (W, H).
        trajectory_world_T_cam: optional N×4×4 camera-to-world poses (non-finite ones are ignored).
        fov_deg: field of view across the smaller image side.
        elevation_deg: how much the preview looks down on the scene.

    Returns:
        ``(world_T_cam 4×4, K_33)`` of the preview camera.
    """
    v = np.asarray(vertices_v3, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0:
        raise ValueError("cannot choose a preview camera for an empty mesh")
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-3)
    forward, up = np.array([0.0, 0.0, 1.0]), np.array([0.0, -1.0, 0.0])
    if trajectory_world_T_cam is not None:
        poses = np.asarray(trajectory_world_T_cam, dtype=np.float64).reshape(-1, 4, 4)
        poses = poses[np.isfinite(poses).all(axis=(1, 2))]
        if len(poses):
            f, u = poses[:, :3, 2].mean(axis=0), -poses[:, :3, 1].mean(axis=0)
            if np.linalg.norm(f) > 1e-6 and np.linalg.norm(u) > 1e-6:
                forward, up = _normalize(f), _normalize(u)
    # tilt the view direction down (towards −up) by the elevation angle
    up = _normalize(up - np.dot(up, forward) * forward) if abs(np.dot(up, forward)) < 0.99 else up
    e = np.deg2rad(elevation_deg)
    direction = _normalize(np.cos(e) * forward - np.sin(e) * up)
    half_fov = np.deg2rad(fov_deg) / 2.0
    distance = 1.05 * radius / np.sin(half_fov)
    world_T_cam = look_at(centre - distance * direction, centre, up)
    w, h = int(size_wh[0]), int(size_wh[1])
    f_px = 0.5 * min(w, h) / np.tan(half_fov)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    # zoom (keeping the viewpoint) so that the projected vertices fill `fill` of the image, centred
    step = max(1, len(v) // 50_000)
    p = (v[::step] - world_T_cam[:3, 3]) @ world_T_cam[:3, :3]
    u = f_px * p[:, 0] / p[:, 2] + cx
    y = f_px * p[:, 1] / p[:, 2] + cy
    span_u, span_v = float(np.ptp(u)), float(np.ptp(y))
    fill = 0.92
    if span_u > 1e-6 or span_v > 1e-6:
        s = fill * min(w / max(span_u, 1e-6), h / max(span_v, 1e-6))
        cx, cy = cx - s * (0.5 * (u.min() + u.max()) - cx), cy - s * (0.5 * (y.min() + y.max()) - cy)
        f_px *= s
    K = np.array([[f_px, 0.0, cx], [0.0, f_px, cy], [0.0, 0.0, 1.0]])
    return world_T_cam, K


def rasterize_mesh(
    vertices_v3: np.ndarray,
    triangles_t3: np.ndarray,
    vertex_colors_v3: np.ndarray | None,
    K_33: np.ndarray,
    world_T_cam: np.ndarray,
    size_wh: tuple[int, int],
    background: tuple[int, int, int] = (255, 255, 255),
    ambient: float = 0.35,
) -> tuple[np.ndarray, np.ndarray]:
    """Render a triangle mesh with a z-buffer.

    Args:
        vertices_v3: V×3 world coordinates.
        triangles_t3: T×3 vertex indices.
        vertex_colors_v3: V×3 colours in [0, 1] (float) or 0..255 (uint8); ``None`` renders light grey.
        K_33: intrinsics of the render camera (pixel centres at integer coordinates).
        world_T_cam: 4×4 camera-to-world pose of the render camera.
        size_wh: (W, H).
        background: RGB colour of empty pixels.
        ambient: ambient light fraction; the rest is diffuse light along the optical axis.

    Returns:
        ``(image H×W×3 uint8 RGB, covered H×W bool)``.
    """
    w, h = int(size_wh[0]), int(size_wh[1])
    v = np.asarray(vertices_v3, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(triangles_t3, dtype=np.int64).reshape(-1, 3)
    colors = _vertex_colors(vertex_colors_v3, v.shape)
    zbuf = np.full(h * w, np.inf)
    rgb = np.empty((h * w, 3))
    rgb[:] = np.asarray(background, dtype=np.float64) / 255.0
    if len(t) == 0:
        return _to_image(rgb, h, w), np.zeros((h, w), dtype=bool)
    faces = _project_faces(v, t, np.asarray(K_33, dtype=np.float64), np.asarray(world_T_cam, dtype=np.float64),
                           ambient)
    x0, x1, y0, y1, bucket = _face_boxes(faces, w, h)
    for level in np.unique(bucket[bucket >= 0]):
        side = 1 << int(level)
        ids = np.nonzero(bucket == level)[0]
        per_batch = max(1, _FRAGMENT_BUDGET // (side * side))
        for start in range(0, len(ids), per_batch):
            f = ids[start:start + per_batch]
            _rasterize_faces(faces, f, side, x0[f], x1[f], y0[f], y1[f], colors, w, zbuf, rgb)
    covered = np.isfinite(zbuf).reshape(h, w)
    return _to_image(rgb, h, w), covered


@dataclass
class _Faces:
    """The front-of-camera triangles of a mesh, projected (T' faces)."""

    t: np.ndarray
    """T'×3 vertex indices."""
    tu: np.ndarray
    """T'×3 pixel column of each corner."""
    tv: np.ndarray
    """T'×3 pixel row of each corner."""
    tz: np.ndarray
    """T'×3 camera depth of each corner."""
    area: np.ndarray
    """T' signed doubled area in pixels."""
    shade: np.ndarray
    """T' flat shading factor."""


def _vertex_colors(vertex_colors_v3: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    """V×3 float colours in [0, 1] (light grey without colours)."""
    if vertex_colors_v3 is None or len(vertex_colors_v3) == 0:
        return np.full((shape[0], 3), 0.8)
    colors = np.asarray(vertex_colors_v3)
    colors = colors / 255.0 if colors.dtype == np.uint8 else colors.astype(np.float64)
    if colors.shape != shape:
        raise ValueError(f"vertex colours must be V×3 = {shape}, got {colors.shape}")
    return colors


def _project_faces(v: np.ndarray, t: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray, ambient: float) -> _Faces:
    """Project the vertices, drop faces with a corner behind the near plane, shade each face (flat, two-sided,
    light along the view axis)."""
    cam_T_world = np.linalg.inv(world_T_cam)
    p = v @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
    z_v = p[:, 2]
    near = 1e-4
    with np.errstate(divide="ignore", invalid="ignore"):
        u_v = K[0, 0] * p[:, 0] / z_v + K[0, 2]
        y_v = K[1, 1] * p[:, 1] / z_v + K[1, 2]
    t = t[(z_v[t] > near).all(axis=1)]
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    n = np.cross(b - a, c - a)
    n_len = np.linalg.norm(n, axis=1)
    view_axis = world_T_cam[:3, 2]  # light along the optical axis
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.abs(n @ view_axis) / n_len
    shade = ambient + (1.0 - ambient) * np.nan_to_num(cos, nan=0.0)
    tu, tv, tz = u_v[t], y_v[t], z_v[t]
    area = (tu[:, 1] - tu[:, 0]) * (tv[:, 2] - tv[:, 0]) - (tu[:, 2] - tu[:, 0]) * (tv[:, 1] - tv[:, 0])
    return _Faces(t=t, tu=tu, tv=tv, tz=tz, area=area, shade=shade)


def _face_boxes(faces: _Faces, w: int, h: int) -> tuple[np.ndarray, ...]:
    """Each face's pixel bounding box (x0, x1, y0, y1, inclusive) and its size bucket (log2 of the larger side,
    −1 for faces that cover no pixel)."""
    x0 = np.clip(np.ceil(faces.tu.min(axis=1)), 0, w).astype(np.int64)
    x1 = np.clip(np.floor(faces.tu.max(axis=1)), -1, w - 1).astype(np.int64)
    y0 = np.clip(np.ceil(faces.tv.min(axis=1)), 0, h).astype(np.int64)
    y1 = np.clip(np.floor(faces.tv.max(axis=1)), -1, h - 1).astype(np.int64)
    visible = (x1 >= x0) & (y1 >= y0) & (np.abs(faces.area) > 1e-12)
    ext = np.maximum(x1 - x0 + 1, y1 - y0 + 1)
    bucket = np.where(visible, np.ceil(np.log2(np.maximum(ext, 1))).astype(np.int64), -1)
    return x0, x1, y0, y1, bucket


def _rasterize_faces(faces: _Faces, f: np.ndarray, side: int, x0: np.ndarray, x1: np.ndarray, y0: np.ndarray,
                     y1: np.ndarray, colors: np.ndarray, w: int, zbuf: np.ndarray, rgb: np.ndarray) -> None:
    """Rasterise the faces ``f`` (boxes of at most side × side pixels) into ``zbuf`` / ``rgb`` (H·W, in place):
    the nearest fragment per pixel wins, colours interpolated perspective-correctly."""
    dy, dx = np.divmod(np.arange(side * side), side)
    px = x0[:, None] + dx[None, :]
    py = y0[:, None] + dy[None, :]
    inside = (px <= x1[:, None]) & (py <= y1[:, None])
    tu, tv = faces.tu, faces.tv
    ua, ub, uc = (tu[f, k, None] for k in range(3))
    va, vb, vc = (tv[f, k, None] for k in range(3))
    ar = faces.area[f, None]
    l0 = ((ub - px) * (vc - py) - (uc - px) * (vb - py)) / ar
    l1 = ((uc - px) * (va - py) - (ua - px) * (vc - py)) / ar
    l2 = 1.0 - l0 - l1
    eps = -1e-9
    inside &= (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
    if not inside.any():
        return
    fi, ci = np.nonzero(inside)
    tri = f[fi]
    lam = np.stack([l0[fi, ci], l1[fi, ci], l2[fi, ci]], axis=1) / faces.tz[tri]  # perspective-correct
    inv_z = lam.sum(axis=1)
    z = 1.0 / inv_z
    lin = py[fi, ci] * w + px[fi, ci]
    order = np.lexsort((z, lin))
    lin_sorted = lin[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = lin_sorted[1:] != lin_sorted[:-1]
    win = order[first]
    win = win[z[win] < zbuf[lin[win]]]
    pix = lin[win]
    zbuf[pix] = z[win]
    weights = lam[win] / inv_z[win, None]
    tri_w = tri[win]
    col = np.einsum("ik,ikc->ic", weights, colors[faces.t[tri_w]])
    rgb[pix] = col * faces.shade[tri_w, None]


def _to_image(rgb: np.ndarray, h: int, w: int) -> np.ndarray:
    return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8).reshape(h, w, 3)


def render_mesh_preview(
    mesh: Any,
    size_wh: tuple[int, int] = (640, 480),
    trajectory_world_T_cam: np.ndarray | None = None,
    background: tuple[int, int, int] = (255, 255, 255),
) -> np.ndarray:
    """Render a preview image of an Open3D ``TriangleMesh`` (or a ``(vertices, triangles, colors)`` tuple).

    Args:
        mesh: ``open3d.geometry.TriangleMesh`` or a tuple ``(V×3, T×3, V×3 colours in [0, 1] or None)``.
        size_wh: output size (W, H).
        trajectory_world_T_cam: camera poses of the capture; the preview looks the same way (see
            :func:`preview_camera`).
        background: RGB colour of empty pixels.

    Returns:
        H×W×3 uint8 RGB image (all background for an empty mesh).
    """
    if isinstance(mesh, tuple):
        vertices, triangles, colors = mesh
    else:
        vertices = np.asarray(mesh.vertices)
        triangles = np.asarray(mesh.triangles)
        colors = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None
    w, h = int(size_wh[0]), int(size_wh[1])
    if len(vertices) == 0 or len(triangles) == 0:
        image = np.empty((h, w, 3), dtype=np.uint8)
        image[:] = background
        return image
    world_T_cam, K = preview_camera(vertices, (w, h), trajectory_world_T_cam)
    image, _ = rasterize_mesh(vertices, triangles, colors, K, world_T_cam, (w, h), background=background)
    return image
