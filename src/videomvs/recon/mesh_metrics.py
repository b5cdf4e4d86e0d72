"""Mesh reconstruction metrics: accuracy, completeness, chamfer, precision, recall, F-score.

Protocol (TransformerFusion / SimpleRecon style, details in docs/reconstruction.md):

* predicted points ``P``: ``n_samples`` points sampled uniformly (area-weighted, fixed seed) on the predicted mesh;
* reference points ``G``: the ground-truth mesh's vertices (``gt_points="vertices"``, default) or the same kind of
  area-weighted sample of the GT mesh (``gt_points="sample"``);
* ``d(P→GT)`` and ``d(G→pred)``: distance of each point to the other reconstruction, clamped at ``max_dist``
  (1 m). With ``distance="surface"`` (default) it is the exact point-to-triangle distance to the other mesh
  (Open3D ``RaycastingScene``), so a mesh compared with itself scores exactly 0 whatever the sampling density.
  With ``distance="nn"`` it is the nearest-neighbour distance to the other *point set* (``G`` or ``P``), the
  literal point-to-point protocol of the published tables (it carries a sampling bias, a fraction of the GT
  vertex spacing: 1.5 cm accuracy for a 4 cm-voxel TSDF mesh compared with itself);
* accuracy = mean d(P→GT), completeness = mean d(G→pred), chamfer = (accuracy + completeness) / 2,
  precision = fraction of d(P→GT) < threshold, recall = fraction of d(G→pred) < threshold,
  F-score = 2·P·R / (P + R) (0 when both are 0).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

from videomvs.recon._open3d import MeshError, read_triangle_mesh, require_open3d

DistanceMode = Literal["surface", "nn"]
GtPointsMode = Literal["vertices", "sample"]


@dataclass(frozen=True)
class MeshMetrics:
    """Result of :func:`compute_mesh_metrics`; lengths in metres, ratios in [0, 1]."""

    accuracy: float
    completeness: float
    chamfer: float
    precision: float
    recall: float
    fscore: float
    threshold: float
    n_pred_points: int
    n_gt_points: int
    distance: str
    gt_points: str

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-serialisable)."""
        return asdict(self)


def _check_mesh_arrays(vertices: np.ndarray, triangles: np.ndarray | None, what: str) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise MeshError(f"{what}: expected V×3 vertices with V > 0, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise MeshError(f"{what}: vertices contain NaN or inf")
    if triangles is None:
        t = np.zeros((0, 3), dtype=np.int64)
    else:
        t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        if len(t) and (t.min() < 0 or t.max() >= len(v)):
            raise MeshError(f"{what}: triangle indices out of range 0..{len(v) - 1}")
    return v, t


def triangle_areas(vertices_v3: np.ndarray, triangles_t3: np.ndarray) -> np.ndarray:
    """Area of each triangle. Returns a (T,) float64 array."""
    v = np.asarray(vertices_v3, dtype=np.float64)
    t = np.asarray(triangles_t3, dtype=np.int64)
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_points_on_mesh(vertices_v3: np.ndarray, triangles_t3: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """Sample ``n`` points uniformly over a mesh's surface (triangles chosen with probability ∝ area).

    Args:
        vertices_v3: V×3 vertex positions.
        triangles_t3: T×3 vertex indices, T > 0 with a positive total area.
        n: number of points.
        seed: seed of the NumPy generator, so the sample is reproducible.

    Returns:
        n×3 float64 points.
    """
    v, t = _check_mesh_arrays(vertices_v3, triangles_t3, "sample_points_on_mesh")
    if len(t) == 0:
        raise MeshError("cannot sample points on a mesh without triangles")
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    areas = triangle_areas(v, t)
    total = areas.sum()
    if not total > 0:
        raise MeshError("cannot sample points on a mesh whose triangles all have zero area")
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(t), size=n, p=areas / total)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    wa, wb, wc = 1.0 - r1, r1 * (1.0 - r2), r1 * r2
    a, b, c = v[t[tri, 0]], v[t[tri, 1]], v[t[tri, 2]]
    return wa[:, None] * a + wb[:, None] * b + wc[:, None] * c


def nearest_point_distances(query_q3: np.ndarray, reference_r3: np.ndarray) -> np.ndarray:
    """Distance from each query point to its nearest reference point (Open3D KD-tree).

    Returns:
        (Q,) float64 distances.
    """
    o3d = require_open3d()
    q = np.ascontiguousarray(np.asarray(query_q3, dtype=np.float64).reshape(-1, 3))
    r = np.ascontiguousarray(np.asarray(reference_r3, dtype=np.float64).reshape(-1, 3))
    if len(r) == 0:
        raise MeshError("nearest-neighbour distances need at least one reference point")
    pq = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(q))
    pr = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(r))
    return np.asarray(pq.compute_point_cloud_distance(pr), dtype=np.float64)


def surface_distances(query_q3: np.ndarray, vertices_v3: np.ndarray, triangles_t3: np.ndarray) -> np.ndarray:
    """Exact (unsigned) distance from each query point to the nearest point of a triangle mesh.

    Coordinates are shifted to the mesh's bounding-box centre first so that Open3D's float32 arithmetic
    keeps sub-micrometre precision for scenes far from the origin.

    Returns:
        (Q,) float64 distances.
    """
    o3d = require_open3d()
    v, t = _check_mesh_arrays(vertices_v3, triangles_t3, "surface_distances")
    if len(t) == 0:
        raise MeshError("surface distances need a mesh with triangles")
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(v - centre, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(t, dtype=np.uint32)),
    )
    q = np.ascontiguousarray(np.asarray(query_q3, dtype=np.float64).reshape(-1, 3) - centre, dtype=np.float32)
    return scene.compute_distance(o3d.core.Tensor(q)).numpy().astype(np.float64)


def _distances_to(points: np.ndarray, target_points: np.ndarray, target_vertices: np.ndarray,
                  target_triangles: np.ndarray, mode: DistanceMode) -> np.ndarray:
    if mode == "surface" and len(target_triangles) > 0:
        return surface_distances(points, target_vertices, target_triangles)
    return nearest_point_distances(points, target_points)


def compute_mesh_metrics(
    pred_vertices: np.ndarray,
    pred_triangles: np.ndarray | None,
    gt_vertices: np.ndarray,
    gt_triangles: np.ndarray | None,
    threshold: float = 0.05,
    n_samples: int = 200_000,
    seed: int = 0,
    max_dist: float = 1.0,
    distance: DistanceMode = "surface",
    gt_points: GtPointsMode = "vertices",
) -> MeshMetrics:
    """Compare a predicted mesh with a ground-truth mesh (protocol in the module docstring).

    Args:
        pred_vertices, pred_triangles: predicted mesh (V×3, T×3). Without triangles the vertices themselves are
            the predicted points (a point cloud) and distances *to* the prediction are nearest-point distances.
        gt_vertices, gt_triangles: reference mesh. ``gt_points="sample"`` and ``distance="surface"`` need triangles.
        threshold: distance threshold of precision / recall, metres.
        n_samples: points sampled on the predicted mesh (and on the GT with ``gt_points="sample"``).
        seed: sampling seed (the GT sample uses ``seed + 1``).
        max_dist: distances are clamped at this value (metres) before averaging.
        distance: "surface" (point-to-triangle) or "nn" (point-to-point nearest neighbour).
        gt_points: "vertices" (GT mesh vertices) or "sample" (area-weighted sample of the GT mesh).

    Returns:
        :class:`MeshMetrics`.
    """
    if distance not in ("surface", "nn"):
        raise ValueError(f"distance must be 'surface' or 'nn', got {distance!r}")
    if gt_points not in ("vertices", "sample"):
        raise ValueError(f"gt_points must be 'vertices' or 'sample', got {gt_points!r}")
    if not threshold > 0:
        raise ValueError(f"threshold must be positive, got {threshold}")
    if not max_dist > 0:
        raise ValueError(f"max_dist must be positive, got {max_dist}")
    pv, pt = _check_mesh_arrays(pred_vertices, pred_triangles, "predicted mesh")
    gv, gt = _check_mesh_arrays(gt_vertices, gt_triangles, "ground-truth mesh")
    if distance == "surface" and len(gt) == 0:
        raise MeshError("the ground-truth mesh has no triangles: surface distances need a triangle mesh "
                        "(use distance='nn' for a point cloud)")

    pred_pts = sample_points_on_mesh(pv, pt, n_samples, seed) if len(pt) else pv
    if gt_points == "sample":
        if len(gt) == 0:
            raise MeshError("gt_points='sample' needs a ground-truth mesh with triangles")
        gt_pts = sample_points_on_mesh(gv, gt, n_samples, seed + 1)
    else:
        gt_pts = gv

    d_pred_to_gt = _distances_to(pred_pts, gt_pts, gv, gt, distance)
    d_gt_to_pred = _distances_to(gt_pts, pred_pts, pv, pt, distance)
    precision = float(np.mean(d_pred_to_gt < threshold))
    recall = float(np.mean(d_gt_to_pred < threshold))
    acc = float(np.mean(np.minimum(d_pred_to_gt, max_dist)))
    comp = float(np.mean(np.minimum(d_gt_to_pred, max_dist)))
    f = 0.0 if precision + recall == 0 else 2.0 * precision * recall / (precision + recall)
    return MeshMetrics(
        accuracy=acc, completeness=comp, chamfer=0.5 * (acc + comp), precision=precision, recall=recall,
        fscore=float(f), threshold=float(threshold), n_pred_points=int(len(pred_pts)),
        n_gt_points=int(len(gt_pts)), distance=distance, gt_points=gt_points,
    )


def evaluate_mesh_files(pred_path: str | os.PathLike, gt_path: str | os.PathLike, **kwargs: Any) -> MeshMetrics:
    """Read two mesh files and run :func:`compute_mesh_metrics` (keyword arguments are passed on).

    The prediction may be a point cloud (a PLY without faces); the reference must be a triangle mesh unless
    ``distance="nn"`` and ``gt_points="vertices"``.
    """
    pred = read_triangle_mesh(pred_path, allow_points=True)
    needs_gt_triangles = kwargs.get("distance", "surface") == "surface" or kwargs.get("gt_points") == "sample"
    gt = read_triangle_mesh(gt_path, allow_points=not needs_gt_triangles)
    return compute_mesh_metrics(
        np.asarray(pred.vertices), np.asarray(pred.triangles), np.asarray(gt.vertices), np.asarray(gt.triangles),
        **kwargs,
    )


def format_metrics_table(metrics: MeshMetrics) -> str:
    """A small fixed-width table of the metrics (lengths in metres and centimetres)."""
    rows = [
        ("accuracy", f"{metrics.accuracy:.4f} m", f"{100 * metrics.accuracy:.2f} cm"),
        ("completeness", f"{metrics.completeness:.4f} m", f"{100 * metrics.completeness:.2f} cm"),
        ("chamfer", f"{metrics.chamfer:.4f} m", f"{100 * metrics.chamfer:.2f} cm"),
        ("precision", f"{metrics.precision:.4f}", ""),
        ("recall", f"{metrics.recall:.4f}", ""),
        ("F-score", f"{metrics.fscore:.4f}", ""),
    ]
    lines = [
        f"mesh metrics (threshold {100 * metrics.threshold:.1f} cm, distance={metrics.distance}, "
        f"GT points={metrics.gt_points}, {metrics.n_pred_points} predicted / {metrics.n_gt_points} GT points)",
        f"{'metric':<14}{'value':>12}{'':>12}",
    ]
    lines += [f"{name:<14}{value:>12}{extra:>12}" for name, value, extra in rows]
    return "\n".join(lines)
