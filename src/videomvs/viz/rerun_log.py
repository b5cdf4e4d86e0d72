"""Offline rerun recordings (``.rrd``) of the online depth prediction and of fused meshes.

rerun-sdk is an optional dependency (``pip install "videomvs[rerun]"``), imported when a recording is opened.
Typical use::

    with open_recording("run.rrd") as rec:
        for i, ... in enumerate(frames):
            log_frame(rec, i, name, image_rgb, depth_pred_hw, K_33, world_T_cam, gt_depth_hw)
        log_mesh(rec, "fused/mesh.ply")

The file is written to a temporary name beside ``path`` and renamed onto it by :meth:`Recording.close` (called
on leaving the ``with`` block), so an interrupted run never leaves a truncated ``.rrd`` under the final name.

Entity layout (timeline ``frame`` = the keyframe index ``i``)::

    world/camera                 Transform3D = world_T_cam (camera-to-world; OpenCV axes)
    world/camera/image           Pinhole(K, resolution, camera_xyz=RDF) at the depth map's resolution
    world/camera/image/rgb       Image (resized to the depth resolution)
    world/camera/image/depth     DepthImage of the prediction (meter = 1: values are metres)
    world/camera/image/gt_depth  DepthImage of the ground truth, when given
    world/points                 Points3D: the prediction unprojected to world, subsampled, coloured
    world/trajectory             LineStrips3D: camera centres so far
    world/trajectory_all         LineStrips3D (static): a whole trajectory, from log_trajectory
    world/mesh                   Mesh3D (static), from log_mesh
    log                          TextLog "keyframe i: NAME"
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from videomvs.errors import MissingDependencyError

TIMELINE = "frame"


def require_rerun() -> Any:
    """Import and return the ``rerun`` module; raise :class:`MissingDependencyError` if it is absent."""
    try:
        import rerun as rr
    except ImportError as exc:
        raise MissingDependencyError(
            f'rerun recordings need the rerun SDK: pip install "videomvs[rerun]" [import failed: {exc}]'
        ) from exc
    return rr


class Recording:
    """An open offline rerun recording (wraps ``rerun.RecordingStream``); use :func:`open_recording`.

    Attributes:
        path: final ``.rrd`` path.
        stream: the ``rerun.RecordingStream`` (log anything else to it directly).
        camera_centres: world camera centres logged so far (for the trajectory).
    """

    def __init__(self, path: str | os.PathLike, app_id: str = "videomvs", recording_id: str | None = None) -> None:
        rr = require_rerun()
        self._rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=".tmp.rrd", dir=self.path.parent)
        os.close(fd)
        self._tmp = Path(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self._tmp, 0o666 & ~umask)  # mkstemp makes 0600
        # files written with the same recording_id open as one recording in the viewer
        self.stream = rr.RecordingStream(app_id, recording_id=recording_id)
        self.stream.save(str(self._tmp))
        self.camera_centres: list[np.ndarray] = []
        self.closed = False

    def close(self, keep: bool = True) -> None:
        """Flush and finish the file; with ``keep`` it is renamed onto :attr:`path`, otherwise deleted."""
        if self.closed:
            return
        self.closed = True
        try:
            self.stream.flush()
            self.stream.disconnect()
        finally:
            if keep:
                os.replace(self._tmp, self.path)
            else:
                with contextlib.suppress(FileNotFoundError):
                    self._tmp.unlink()

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close(keep=exc_type is None)


def open_recording(path: str | os.PathLike, app_id: str = "videomvs", recording_id: str | None = None) -> Recording:
    """Open an offline recording that will be saved to ``path`` (an ``.rrd`` file) on :meth:`Recording.close`.

    Raises:
        MissingDependencyError: rerun-sdk is not installed.
    """
    return Recording(path, app_id=app_id, recording_id=recording_id)


def _resize(array: np.ndarray, size_wh: tuple[int, int], nearest: bool) -> np.ndarray:
    import cv2

    if array.shape[1] == size_wh[0] and array.shape[0] == size_wh[1]:
        return array
    return cv2.resize(array, size_wh, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def depth_to_world_points(depth_hw: np.ndarray, K_33: np.ndarray, world_T_cam: np.ndarray,
                          image_rgb: np.ndarray | None = None, max_points: int = 20_000,
                          ) -> tuple[np.ndarray, np.ndarray | None]:
    """Unproject valid depth pixels (subsampled on a regular grid to at most ``max_points``) into the world.

    Args:
        depth_hw: H×W metres; ≤ 0 / non-finite pixels are skipped.
        K_33: intrinsics at the depth resolution (integer pixel centres).
        world_T_cam: camera-to-world pose.
        image_rgb: optional H×W×3 uint8 image of the same size, for point colours.
        max_points: upper bound on the number of points.

    Returns:
        ``(N×3 float32 world points, N×3 uint8 colours or None)``.
    """
    depth = np.asarray(depth_hw, dtype=np.float64)
    h, w = depth.shape
    stride = max(1, int(np.ceil(np.sqrt(h * w / max(1, max_points)))))
    rows, cols = np.mgrid[0:h:stride, 0:w:stride]
    z = depth[rows, cols]
    valid = np.isfinite(z) & (z > 0)
    rows, cols, z = rows[valid], cols[valid], z[valid]
    K = np.asarray(K_33, dtype=np.float64)
    x = (cols - K[0, 2]) / K[0, 0] * z
    y = (rows - K[1, 2]) / K[1, 1] * z
    pose = np.asarray(world_T_cam, dtype=np.float64)
    pts = np.stack([x, y, z], axis=1) @ pose[:3, :3].T + pose[:3, 3]
    colors = None if image_rgb is None else np.asarray(image_rgb)[rows, cols]
    return pts.astype(np.float32), colors


def log_frame(
    rec: Recording,
    i: int,
    name: str,
    image_rgb: np.ndarray,
    depth_pred_hw: np.ndarray,
    K_33: np.ndarray,
    world_T_cam: np.ndarray,
    gt_depth_hw: np.ndarray | None = None,
    max_points: int = 20_000,
) -> None:
    """Log one keyframe: camera pose and pinhole, image, predicted (and GT) depth, point cloud, trajectory.

    Args:
        rec: from :func:`open_recording`.
        i: keyframe index (the ``frame`` timeline).
        name: image file name (logged to the ``log`` text entity).
        image_rgb: H'×W'×3 uint8 RGB (resized to the depth resolution).
        depth_pred_hw: H×W predicted depth in metres.
        K_33: intrinsics at the depth resolution.
        world_T_cam: 4×4 camera-to-world pose; a non-finite pose logs the images only.
        gt_depth_hw: optional ground-truth depth (any resolution, nearest-resized), metres.
        max_points: cap on the logged point-cloud size.
    """
    rr = rec._rr
    s = rec.stream
    depth = np.asarray(depth_pred_hw, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth_pred_hw must be H×W, got shape {depth.shape}")
    K = np.asarray(K_33, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K_33 must be 3×3, got shape {K.shape}")
    pose = np.asarray(world_T_cam, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"world_T_cam must be 4×4, got shape {pose.shape}")
    h, w = depth.shape
    image = _resize(np.asarray(image_rgb, dtype=np.uint8), (w, h), nearest=False)

    s.set_time(TIMELINE, sequence=int(i))
    pose_ok = bool(np.isfinite(pose).all())
    if pose_ok:
        s.log("world/camera", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
    s.log("world/camera/image", rr.Pinhole(image_from_camera=K, resolution=[w, h],
                                           camera_xyz=rr.ViewCoordinates.RDF))
    s.log("world/camera/image/rgb", rr.Image(image))
    clean = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    s.log("world/camera/image/depth", rr.DepthImage(clean, meter=1.0))
    if gt_depth_hw is not None:
        gt = _resize(np.asarray(gt_depth_hw, dtype=np.float32), (w, h), nearest=True)
        s.log("world/camera/image/gt_depth", rr.DepthImage(np.where(np.isfinite(gt), gt, 0.0).astype(np.float32),
                                                           meter=1.0))
    s.log("log", rr.TextLog(f"keyframe {int(i)}: {name}"))
    if pose_ok:
        pts, colors = depth_to_world_points(clean, K, pose, image, max_points)
        s.log("world/points", rr.Points3D(pts, colors=colors, radii=0.005))
        rec.camera_centres.append(pose[:3, 3].copy())
        if len(rec.camera_centres) >= 2:
            s.log("world/trajectory", rr.LineStrips3D([np.stack(rec.camera_centres)], colors=[255, 80, 0]))


def log_mesh(rec: Recording, mesh_path: str | os.PathLike, entity: str = "world/mesh") -> None:
    """Log a mesh file (PLY/OBJ/..., read with Open3D) as a static coloured ``Mesh3D``.

    Raises:
        MeshError: the file is missing or has no triangles.
        MissingDependencyError: Open3D is not installed.
    """
    from videomvs.recon._open3d import read_triangle_mesh

    rr = rec._rr
    mesh = read_triangle_mesh(mesh_path)
    kwargs: dict[str, Any] = {
        "vertex_positions": np.asarray(mesh.vertices, dtype=np.float32),
        "triangle_indices": np.asarray(mesh.triangles, dtype=np.uint32),
    }
    if mesh.has_vertex_colors():
        kwargs["vertex_colors"] = np.round(np.asarray(mesh.vertex_colors) * 255).astype(np.uint8)
    if mesh.has_vertex_normals():
        kwargs["vertex_normals"] = np.asarray(mesh.vertex_normals, dtype=np.float32)
    rec.stream.log(entity, rr.Mesh3D(**kwargs), static=True)


def log_trajectory(rec: Recording, world_T_cam_n44: np.ndarray, entity: str = "world/trajectory_all") -> None:
    """Log a whole camera trajectory (N×4×4 camera-to-world poses; non-finite ones skipped) as a static
    line strip of camera centres (grey; a separate entity from the growing ``world/trajectory`` of
    :func:`log_frame`, which static data would otherwise hide)."""
    rr = rec._rr
    poses = np.asarray(world_T_cam_n44, dtype=np.float64).reshape(-1, 4, 4)
    centres = poses[np.isfinite(poses).all(axis=(1, 2))][:, :3, 3]
    if len(centres) >= 2:
        rec.stream.log(entity, rr.LineStrips3D([centres.astype(np.float32)], colors=[150, 150, 150]), static=True)
