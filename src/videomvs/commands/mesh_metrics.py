"""``videomvs mesh-metrics PRED.ply GT.ply``: accuracy / completeness / chamfer / precision / recall / F-score."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro


@dataclass
class MeshMetricsConfig:
    """Compare a reconstructed mesh with a reference mesh (TransformerFusion / SimpleRecon protocol).

    Points are sampled uniformly (area-weighted, fixed seed) on the predicted mesh; the reference points are
    the GT mesh's vertices. Distances are clamped at --max-dist. accuracy = mean d(pred→GT),
    completeness = mean d(GT→pred), chamfer = their mean, precision / recall = fraction of those distances
    below --threshold, F = 2PR/(P+R). See docs/reconstruction.md.
    """

    pred: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="PRED.ply")]]
    """Predicted mesh (a point cloud PLY is accepted too: its points are used as they are)."""
    gt: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="GT.ply")]]
    """Reference (ground-truth) mesh."""
    threshold: float = 0.05
    """Distance threshold of precision and recall, metres."""
    samples: int = 200_000
    """Points sampled on the predicted mesh."""
    seed: int = 0
    """Sampling seed."""
    max_dist: float = 1.0
    """Distances are clamped at this many metres before averaging."""
    distance: Literal["surface", "nn"] = "surface"
    """surface: exact point-to-triangle distance to the other mesh; nn: nearest-neighbour distance to the
    other point set (the literal point-to-point protocol)."""
    gt_points: Literal["vertices", "sample"] = "vertices"
    """Reference points: the GT mesh vertices, or an area-weighted sample of the GT mesh."""
    json: Annotated[Path | None, tyro.conf.arg(metavar="FILE")] = None
    """Also write the metrics to this JSON file (atomically)."""


def run(cfg: MeshMetricsConfig) -> int:
    from videomvs.errors import ConfigError
    from videomvs.io_utils import write_json_atomic
    from videomvs.recon.mesh_metrics import evaluate_mesh_files, format_metrics_table

    if not cfg.threshold > 0:
        raise ConfigError(f"--threshold must be positive (metres), got {cfg.threshold}")
    if cfg.samples < 1:
        raise ConfigError(f"--samples must be at least 1, got {cfg.samples}")
    if not cfg.max_dist > 0:
        raise ConfigError(f"--max-dist must be positive, got {cfg.max_dist}")
    if cfg.json is not None and cfg.json.is_dir():
        raise ConfigError(f"--json {cfg.json} is a folder; expected a file name")
    metrics = evaluate_mesh_files(
        cfg.pred, cfg.gt, threshold=cfg.threshold, n_samples=cfg.samples, seed=cfg.seed, max_dist=cfg.max_dist,
        distance=cfg.distance, gt_points=cfg.gt_points,
    )
    print(format_metrics_table(metrics))
    if cfg.json is not None:
        write_json_atomic(cfg.json, {"pred": str(cfg.pred), "gt": str(cfg.gt), **metrics.as_dict()})
    return 0
