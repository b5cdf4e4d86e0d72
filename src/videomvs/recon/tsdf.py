"""TSDF fusion of posed depth maps into a coloured triangle mesh (Open3D ``ScalableTSDFVolume`` or ``VoxelBlockGrid``).

Conventions (docs/conventions.md): ``world_T_cam`` is camera-to-world, OpenCV axes, pixel centres at integer
coordinates (Open3D's pinhole model uses the same), depth is camera z in metres with 0 meaning "no value".
Open3D wants the extrinsic ``cam_T_world``; depth is passed as float metres with ``depth_scale=1``.

Defaults: ``voxel = 0.04 m``, ``max_depth = 3.0 m`` and ``trunc = 3 × voxel`` (0.12 m), the usual settings
of learned-MVS TSDF baselines on indoor scenes. See docs/reconstruction.md.

Backends. ``"scalable"`` is the legacy ``o3d.pipelines.integration.ScalableTSDFVolume`` (``color_type=RGB8``).
In some Open3D wheels (0.20.0 from PyPI, for one) it silently integrates nothing: every extraction is empty.
``"blocks"`` is Open3D's tensor ``VoxelBlockGrid``, the same hashed voxel-block TSDF with the same
parameters (tsdf, weight and float RGB per voxel; surfaces need weight ≥ 1, i.e. observed at least once, as
the legacy volume does). ``"auto"`` (default) runs a tiny self-check of the legacy volume once per process
(fusing a synthetic plane) and uses it if it works, the voxel-block grid otherwise.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Literal, Sequence

import numpy as np

from videomvs.recon._open3d import require_open3d

DEFAULT_VOXEL_M = 0.04
DEFAULT_MAX_DEPTH_M = 3.0
TRUNC_VOXELS = 3.0

Backend = Literal["auto", "scalable", "blocks"]


def default_trunc(voxel: float) -> float:
    """SDF truncation distance used when none is given: ``3 × voxel`` metres."""
    return TRUNC_VOXELS * float(voxel)


def resize_image_to(image_rgb: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """Resize an H×W×3 uint8 RGB image to ``size_wh = (W', H')`` (area averaging when shrinking).

    Returns:
        H'×W'×3 uint8, C-contiguous (a copy when no resize is needed).
    """
    import cv2

    image_rgb = np.asarray(image_rgb)
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
        raise ValueError(f"expected an H×W×3 uint8 RGB image, got shape {image_rgb.shape} dtype {image_rgb.dtype}")
    w, h = int(size_wh[0]), int(size_wh[1])
    if image_rgb.shape[:2] == (h, w):
        return np.ascontiguousarray(image_rgb).copy()
    shrink = w < image_rgb.shape[1] and h < image_rgb.shape[0]
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return np.ascontiguousarray(cv2.resize(image_rgb, (w, h), interpolation=interp))


def _check_pose(world_T_cam: np.ndarray) -> np.ndarray:
    pose = np.asarray(world_T_cam, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"world_T_cam must be 4×4, got shape {pose.shape}")
    return pose


def _check_K(K_33: np.ndarray) -> np.ndarray:
    K = np.asarray(K_33, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3×3, got shape {K.shape}")
    if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"K must be finite with positive focal lengths, got {K.tolist()}")
    return K


@functools.lru_cache(maxsize=1)
def scalable_tsdf_works() -> bool:
    """Whether the legacy ``ScalableTSDFVolume`` of the installed Open3D extracts a surface from a synthetic
    fronto-parallel plane (cached per process; false for the broken 0.20.0 wheel)."""
    o3d = require_open3d()
    integration = o3d.pipelines.integration
    volume = integration.ScalableTSDFVolume(voxel_length=0.05, sdf_trunc=0.15,
                                            color_type=integration.TSDFVolumeColorType.RGB8)
    depth = np.full((24, 32), 1.0, dtype=np.float32)
    color = np.full((24, 32, 3), 128, dtype=np.uint8)
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(color), o3d.geometry.Image(depth), depth_scale=1.0, depth_trunc=3.0,
        convert_rgb_to_intensity=False)
    volume.integrate(rgbd, o3d.camera.PinholeCameraIntrinsic(32, 24, 30.0, 30.0, 15.5, 11.5), np.eye(4))
    return len(volume.extract_triangle_mesh().triangles) > 0


class TSDFFusion:
    """Incremental TSDF fusion: call :meth:`integrate` per frame, then :meth:`extract_mesh`.

    Args:
        voxel: voxel edge length in metres.
        max_depth: depth values beyond this (metres) are ignored (Open3D ``depth_trunc`` / ``depth_max``).
        trunc: SDF truncation distance in metres; ``None`` means ``3 × voxel``.
        backend: "scalable", "blocks" or "auto" (see the module docstring).

    Attributes:
        backend: the backend actually used ("scalable" or "blocks").
        n_integrated, n_skipped: frames fused, and frames skipped for a non-finite pose.
    """

    def __init__(self, voxel: float = DEFAULT_VOXEL_M, max_depth: float = DEFAULT_MAX_DEPTH_M,
                 trunc: float | None = None, backend: Backend = "auto") -> None:
        if not (voxel > 0 and np.isfinite(voxel)):
            raise ValueError(f"voxel must be a positive length in metres, got {voxel}")
        if not (max_depth > 0 and np.isfinite(max_depth)):
            raise ValueError(f"max_depth must be positive, got {max_depth}")
        trunc = default_trunc(voxel) if trunc is None else float(trunc)
        if not (trunc > 0 and np.isfinite(trunc)):
            raise ValueError(f"trunc must be positive, got {trunc}")
        if backend not in ("auto", "scalable", "blocks"):
            raise ValueError(f"backend must be 'auto', 'scalable' or 'blocks', got {backend!r}")
        self.voxel = float(voxel)
        self.max_depth = float(max_depth)
        self.trunc = trunc
        self._o3d = require_open3d()
        if backend == "auto":
            backend = "scalable" if scalable_tsdf_works() else "blocks"
        self.backend: str = backend
        if backend == "scalable":
            integration = self._o3d.pipelines.integration
            self._volume = integration.ScalableTSDFVolume(
                voxel_length=self.voxel,
                sdf_trunc=self.trunc,
                color_type=integration.TSDFVolumeColorType.RGB8,
            )
        else:
            o3c = self._o3d.core
            self._volume = self._o3d.t.geometry.VoxelBlockGrid(
                attr_names=("tsdf", "weight", "color"),
                attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
                attr_channels=(1, 1, 3),
                voxel_size=self.voxel,
                block_resolution=8,
                block_count=1000,  # initial capacity; the hash map grows as needed
                device=o3c.Device("CPU:0"),
            )
        self.n_integrated = 0
        self.n_skipped = 0

    def integrate(self, depth_hw: np.ndarray, image_rgb: np.ndarray | None, K_33: np.ndarray,
                  world_T_cam: np.ndarray) -> bool:
        """Fuse one depth map.

        Args:
            depth_hw: H×W depth in metres (camera z); 0, negative or non-finite values are "no value".
            image_rgb: H'×W'×3 uint8 RGB colour image, resized to H×W if needed; ``None`` fuses grey.
            K_33: intrinsics at the depth map's resolution.
            world_T_cam: 4×4 camera-to-world pose; a non-finite pose (tracking lost) skips the frame.

        Returns:
            True if the frame was fused, False if it was skipped because of a non-finite pose.
        """
        o3d = self._o3d
        depth = np.asarray(depth_hw, dtype=np.float32)
        if depth.ndim != 2:
            raise ValueError(f"depth_hw must be H×W, got shape {depth.shape}")
        K = _check_K(K_33)
        pose = _check_pose(world_T_cam)
        if not np.isfinite(pose).all():
            self.n_skipped += 1
            return False
        h, w = depth.shape
        depth = np.ascontiguousarray(np.where(np.isfinite(depth) & (depth > 0), depth, 0.0), dtype=np.float32)
        if image_rgb is None:
            color = np.full((h, w, 3), 160, dtype=np.uint8)
        else:
            color = resize_image_to(image_rgb, (w, h))
        cam_T_world = np.linalg.inv(pose)
        if not np.any((depth > 0) & (depth < self.max_depth)):
            # nothing within range: the frame adds no observation (the voxel-block grid would raise)
            self.n_integrated += 1
            return True
        if self.backend == "scalable":
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.geometry.Image(color),
                o3d.geometry.Image(depth),
                depth_scale=1.0,
                depth_trunc=self.max_depth,
                convert_rgb_to_intensity=False,
            )
            intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
            self._volume.integrate(rgbd, intrinsic, cam_T_world)
        else:
            o3c = o3d.core
            depth_t = o3d.t.geometry.Image(o3c.Tensor(depth))
            color_t = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(color, dtype=np.float32) / 255.0))
            K_t = o3c.Tensor(K, o3c.float64)
            ext_t = o3c.Tensor(np.ascontiguousarray(cam_T_world), o3c.float64)
            multiplier = self.trunc / self.voxel
            try:
                blocks = self._volume.compute_unique_block_coordinates(
                    depth_t, K_t, ext_t, 1.0, self.max_depth, multiplier)
            except RuntimeError as exc:
                if "No block is touched" not in str(exc):
                    raise
                self.n_integrated += 1  # no valid depth inside the range: nothing to fuse
                return True
            self._volume.integrate(blocks, depth_t, color_t, K_t, K_t, ext_t, 1.0, self.max_depth, multiplier)
        self.n_integrated += 1
        return True

    def _no_blocks(self) -> bool:
        """Whether the voxel-block grid has no allocated block (its extraction would raise)."""
        return self._volume.hashmap().size() == 0

    def extract_mesh(self) -> Any:
        """Marching-cubes mesh of the volume so far (``open3d.geometry.TriangleMesh`` with vertex colours
        in [0, 1] and normals; empty if nothing was observed)."""
        if self.backend == "scalable":
            mesh = self._volume.extract_triangle_mesh()
        elif self._no_blocks():
            mesh = self._o3d.geometry.TriangleMesh()
        else:
            mesh = self._volume.extract_triangle_mesh(weight_threshold=0.5).to_legacy()
        if len(mesh.triangles) > 0:
            mesh.compute_vertex_normals()
            if mesh.has_vertex_colors():
                mesh.vertex_colors = self._o3d.utility.Vector3dVector(
                    np.clip(np.asarray(mesh.vertex_colors), 0.0, 1.0))
        return mesh

    def extract_point_cloud(self) -> Any:
        """Zero-crossing points of the volume (``open3d.geometry.PointCloud`` with colours and normals)."""
        if self.backend == "scalable":
            return self._volume.extract_point_cloud()
        if self._no_blocks():
            return self._o3d.geometry.PointCloud()
        pcd = self._volume.extract_point_cloud(weight_threshold=0.5).to_legacy()
        if pcd.has_colors():
            pcd.colors = self._o3d.utility.Vector3dVector(np.clip(np.asarray(pcd.colors), 0.0, 1.0))
        return pcd


def fuse_depth_maps(
    depths: np.ndarray | Sequence[np.ndarray],
    images: np.ndarray | Sequence[np.ndarray | None] | None,
    K_33: np.ndarray,
    world_T_cam: np.ndarray,
    voxel: float = DEFAULT_VOXEL_M,
    max_depth: float = DEFAULT_MAX_DEPTH_M,
    trunc: float | None = None,
    *,
    progress: bool = False,
    on_frame: Callable[[TSDFFusion, int], None] | None = None,
    backend: Backend = "auto",
) -> Any:
    """TSDF-fuse P posed depth maps into one coloured mesh.

    Args:
        depths: P×H×W float depth in metres (or a sequence of H×W arrays).
        images: P colour images (H'×W'×3 uint8 RGB, resized to each depth map's size), or ``None`` for grey.
        K_33: 3×3 intrinsics at the depth resolution, shared by all frames, or P×3×3 per frame.
        world_T_cam: P×4×4 camera-to-world poses; frames with a non-finite pose are skipped.
        voxel: voxel size in metres.
        max_depth: ignore depth beyond this many metres.
        trunc: SDF truncation in metres (``None``: ``3 × voxel``).
        progress: show a progress bar (plain lines when stderr is not a terminal).
        on_frame: called as ``on_frame(fusion, i)`` after frame i was fused (e.g. to save progressive meshes).
        backend: TSDF implementation, see :class:`TSDFFusion`.

    Returns:
        ``open3d.geometry.TriangleMesh`` (vertex colours and normals; no triangles if nothing was fused).
    """
    n = len(depths)
    poses = np.asarray(world_T_cam, dtype=np.float64)
    if poses.shape != (n, 4, 4):
        raise ValueError(f"world_T_cam must be {n}×4×4 to match {n} depth maps, got shape {poses.shape}")
    K = np.asarray(K_33, dtype=np.float64)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (n, 3, 3))
    elif K.shape != (n, 3, 3):
        raise ValueError(f"K_33 must be 3×3 or {n}×3×3, got shape {K.shape}")
    if images is not None and len(images) != n:
        raise ValueError(f"got {len(images)} images for {n} depth maps")
    fusion = TSDFFusion(voxel=voxel, max_depth=max_depth, trunc=trunc, backend=backend)
    indices = range(n)
    if progress:
        from videomvs.log import progress as progress_bar

        indices = progress_bar(indices, desc="TSDF fusion", unit="frame")
    for i in indices:
        image = None if images is None else images[i]
        if fusion.integrate(depths[i], image, K[i], poses[i]) and on_frame is not None:
            on_frame(fusion, i)
    return fusion.extract_mesh()
