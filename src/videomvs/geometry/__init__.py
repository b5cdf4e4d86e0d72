"""Multi-view geometry of DeepVideoMVS: poses, cameras, plane sweep, depth reprojection.

Pure functions on tensors; this package imports nothing else from ``videomvs``. Frames, axes, pixel and depth
conventions: see ``docs/conventions.md`` (OpenCV axes, ``world_T_cam`` camera-to-world, pixel centres at integer
coordinates, depth = camera z in metres). Every function works in float32 and float64, on CPU and CUDA, and
reproduces the operation order of the official implementation (which used kornia 0.3), so that results agree to
float rounding.
"""

from videomvs.geometry.camera import (
    backproject_depth,
    convert_points_from_homogeneous,
    normalize_pixel_coordinates,
    pixel_grid,
    project_points,
    scale_intrinsics,
    transform_points,
)
from videomvs.geometry.planes import depth_planes
from videomvs.geometry.pose import invert_pose, pose_distance, relative_pose
from videomvs.geometry.cost_volumes import cost_volume
from videomvs.geometry.warp import (
    downsample_nearest,
    inverse_warp,
    plane_sweep_cost,
    plane_sweep_grid,
    project_depth_zbuffer,
)

__all__ = [
    "backproject_depth",
    "convert_points_from_homogeneous",
    "cost_volume",
    "depth_planes",
    "downsample_nearest",
    "inverse_warp",
    "invert_pose",
    "normalize_pixel_coordinates",
    "pixel_grid",
    "plane_sweep_cost",
    "plane_sweep_grid",
    "pose_distance",
    "project_depth_zbuffer",
    "project_points",
    "relative_pose",
    "scale_intrinsics",
    "transform_points",
]
