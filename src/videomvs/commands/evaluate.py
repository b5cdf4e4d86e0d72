"""``videomvs evaluate DIR SCENE [--max-depth X]``: recompute the metrics of saved predictions."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

# one reader of prediction folders for every command (fuse and video use it too)
from videomvs.formats.predictions import PREDICTIONS_FILE, PredictionsError, load_predictions  # noqa: F401

METRICS_FILE = "metrics.json"


@dataclass
class EvaluateConfig:
    """Score DIR/predictions.npz against the ground-truth depth of SCENE and write DIR/metrics.json.

    Predictions are upsampled (nearest) to the ground-truth resolution; ground truth below --min-depth
    (and above --max-depth, when given) is ignored. The delta metrics are fractions in [0, 1].
    """

    dir: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="DIR")]]
    """Folder with predictions.npz (names, depth, K, world_T_cam), as written by videomvs predict."""
    scene: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="SCENE")]]
    """Scene folder with the ground-truth depth/ maps."""
    max_depth: Annotated[float | None, tyro.conf.arg(metavar="X")] = None
    """Ignore ground truth farther than this (metres); no limit by default."""
    min_depth: float = 0.5
    """Ignore ground truth nearer than this (metres), 0.5 as the official evaluation."""


def evaluate_directory(
    pred_dir: Path, scene_dir: Path, *, min_depth: float = 0.5, max_depth: Annotated[float | None, tyro.conf.arg(metavar="X")] = None
) -> dict[str, Any]:
    """Score ``pred_dir/predictions.npz`` against the depth of the scene at ``scene_dir``.

    Returns:
        The result of :func:`videomvs.metrics.evaluate_predictions` with names (NaN kept as float NaN).

    Raises:
        PredictionsError, SceneError: for a missing/malformed predictions file, a scene without depth,
            or prediction names the scene does not have.
    """
    from videomvs.data.scene import load_scene, read_depth_m
    from videomvs.metrics import evaluate_predictions

    preds = load_predictions(pred_dir)
    names, depth = preds.names, preds.depth
    scene = load_scene(scene_dir, require_depth=True, check_files=False)
    index = {name: i for i, name in enumerate(scene.names)}
    unknown = [n for n in names if n not in index]
    if unknown:
        shown = ", ".join(unknown[:5]) + (f" and {len(unknown) - 5} more" if len(unknown) > 5 else "")
        raise PredictionsError(
            f"{Path(pred_dir) / PREDICTIONS_FILE}: {len(unknown)} prediction name(s) not in {scene.root / 'images'}: {shown}"
        )
    assert scene.depth_paths is not None
    gts = [read_depth_m(scene.depth_paths[index[n]]) for n in names]
    crop_x, crop_y = preds.crop_xy
    if crop_x or crop_y:  # predictions made with --crop cover the centre region only
        gts = [g[crop_y:g.shape[0] - crop_y, crop_x:g.shape[1] - crop_x] for g in gts]
    try:
        return evaluate_predictions(
            list(depth), gts, names=names, min_depth=min_depth, max_depth=max_depth, progress=True
        )
    except ValueError as exc:
        raise PredictionsError(f"{Path(pred_dir) / PREDICTIONS_FILE}: {exc}") from None


def run(cfg: EvaluateConfig) -> int:
    from videomvs.errors import ConfigError
    from videomvs.io_utils import json_safe, write_json_atomic
    from videomvs.metrics import format_table

    if cfg.max_depth is not None and cfg.max_depth <= cfg.min_depth:
        raise ConfigError(f"--max-depth {cfg.max_depth} must be larger than --min-depth {cfg.min_depth}")
    result = evaluate_directory(cfg.dir, cfg.scene, min_depth=cfg.min_depth, max_depth=cfg.max_depth)
    out = cfg.dir / METRICS_FILE
    write_json_atomic(out, json_safe(result))
    print(format_table(result["mean"]))
    print(f"{result['n_scored']} of {result['n_frames']} frames scored; wrote {out}")
    return 0
