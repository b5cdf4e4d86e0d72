"""Lazy Open3D import and mesh file I/O shared by the reconstruction modules."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from videomvs.errors import MissingDependencyError, VideomvsError
from videomvs.io_utils import atomic_path


class MeshError(VideomvsError):
    """A mesh or point-cloud file is missing, unreadable or empty."""


def require_open3d() -> Any:
    """Import and return the ``open3d`` module.

    Raises:
        MissingDependencyError: Open3D is not installed, or its shared libraries cannot be loaded.
    """
    try:
        import open3d as o3d  # noqa: PLC0415 (lazy on purpose)
    except ImportError as exc:  # also OSError-derived loader failures surface as ImportError
        raise MissingDependencyError(
            "this command needs Open3D: pip install \"videomvs[recon]\" "
            "(on Debian/Ubuntu its wheel also needs: apt-get install -y libusb-1.0-0)"
            f" [import failed: {exc}]"
        ) from exc
    except OSError as exc:
        raise MissingDependencyError(
            "Open3D is installed but could not be loaded; it needs libusb: apt-get install -y libusb-1.0-0"
            f" [{exc}]"
        ) from exc
    return o3d


def read_triangle_mesh(path: str | os.PathLike, *, allow_points: bool = False) -> Any:
    """Read a mesh file (PLY/OBJ/STL/...) with Open3D.

    Args:
        path: mesh file.
        allow_points: accept a file with vertices but no triangles (a point cloud saved as PLY).

    Returns:
        ``open3d.geometry.TriangleMesh`` with at least one vertex (and one triangle unless ``allow_points``).

    Raises:
        MeshError: the file is missing, unreadable or empty.
    """
    o3d = require_open3d()
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: mesh file not found")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(path))
        n_vertices = len(mesh.vertices)
        # A PLY point cloud with no faces reads as an empty mesh in some Open3D versions: try it as points.
        pcd = o3d.io.read_point_cloud(str(path)) if n_vertices == 0 else None
    if pcd is not None and len(pcd.points) > 0:
        mesh = o3d.geometry.TriangleMesh()
        mesh.vertices = pcd.points
        if pcd.has_colors():
            mesh.vertex_colors = pcd.colors
        n_vertices = len(mesh.vertices)
    if n_vertices == 0:
        raise MeshError(f"{path}: no vertices could be read (not a mesh file, or an empty mesh)")
    if len(mesh.triangles) == 0 and not allow_points:
        raise MeshError(f"{path}: the file has {n_vertices} vertices but no triangles; expected a triangle mesh")
    return mesh


def write_geometry_atomic(path: str | os.PathLike, geometry: Any) -> None:
    """Write an Open3D triangle mesh or point cloud atomically; the format follows the file extension.

    Raises:
        OSError: Open3D reported a write failure (nothing is left under ``path``).
    """
    o3d = require_open3d()
    with atomic_path(path) as tmp:
        if isinstance(geometry, o3d.geometry.TriangleMesh):
            ok = o3d.io.write_triangle_mesh(str(tmp), geometry)
        elif isinstance(geometry, o3d.geometry.PointCloud):
            ok = o3d.io.write_point_cloud(str(tmp), geometry)
        else:
            raise TypeError(f"expected an Open3D TriangleMesh or PointCloud, got {type(geometry).__name__}")
        if not ok:
            raise OSError(f"Open3D could not write {path}")
