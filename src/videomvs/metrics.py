"""The eight depth metrics of the official DeepVideoMVS evaluation (``dvmvs/errors.py``).

Over the valid ground-truth pixels (finite, ``>= min_depth`` = 0.5 m, and ``<= max_depth`` when given), with
``gt`` the ground truth and ``pred`` the prediction (both in metres):

=========  ==========================================================
``abs``       mean |gt − pred|                                  (m)
``abs_rel``   mean |gt − pred| / gt
``abs_inv``   mean |1/gt − 1/pred|                             (1/m)
``sq_rel``    mean (gt − pred)² / gt                            (m)
``rmse``      sqrt(mean (gt − pred)²)                           (m)
``delta1``    fraction of pixels with max(gt/pred, pred/gt) < 1.25
``delta2``    the same with 1.25²
``delta3``    the same with 1.25³
=========  ==========================================================

The δ metrics are **fractions in [0, 1]** (as the official ``compute_errors`` returns them), not percentages.
Predictions at a lower resolution are upsampled to the ground truth's with nearest-neighbour interpolation
(``cv2.INTER_NEAREST``) before scoring. A frame without valid pixels scores NaN and is left out of the mean.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

METRIC_NAMES: tuple[str, ...] = ("abs", "abs_rel", "abs_inv", "sq_rel", "rmse", "delta1", "delta2", "delta3")
"""Metric keys, in the official order."""

DEFAULT_MIN_DEPTH = 0.5
"""Ground truth below this (metres) is ignored, as in the official evaluation."""


def upsample_nearest(pred_hw: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Resize a depth map to ``size_hw = (H, W)`` with ``cv2.INTER_NEAREST`` (no-op if already that size)."""
    pred_hw = np.asarray(pred_hw)
    if pred_hw.shape == tuple(size_hw):
        return pred_hw
    import cv2

    h, w = size_hw
    return cv2.resize(np.ascontiguousarray(pred_hw, dtype=np.float32), (w, h), interpolation=cv2.INTER_NEAREST)


def valid_mask(gt_hw: np.ndarray, *, min_depth: float = DEFAULT_MIN_DEPTH, max_depth: float | None = None) -> np.ndarray:
    """Boolean ``(H, W)`` mask of scored pixels: finite ground truth within ``[min_depth, max_depth]``."""
    gt_hw = np.asarray(gt_hw)
    with np.errstate(invalid="ignore"):
        mask = np.isfinite(gt_hw) & (gt_hw >= min_depth)
        if max_depth is not None:
            mask &= gt_hw <= max_depth
    return mask


def nan_metrics() -> dict[str, float]:
    """All eight metrics set to NaN (a frame without valid pixels)."""
    return {name: math.nan for name in METRIC_NAMES}


def depth_metrics(
    pred_hw: np.ndarray,
    gt_hw: np.ndarray,
    *,
    min_depth: float = DEFAULT_MIN_DEPTH,
    max_depth: float | None = None,
) -> dict[str, float]:
    """The eight official metrics of one depth map.

    Args:
        pred_hw: ``(h, w)`` predicted depth in metres; upsampled (nearest) to the ground truth's size if needed.
        gt_hw: ``(H, W)`` ground-truth depth in metres; 0, NaN, inf and values below ``min_depth`` are ignored.
        min_depth: smallest scored ground-truth depth (0.5 m, as the official evaluation).
        max_depth: largest scored ground-truth depth, or ``None`` for no limit.

    Returns:
        ``{name: value}`` for :data:`METRIC_NAMES` (δ as fractions); all NaN if no pixel is valid.

    Raises:
        ValueError: for non-2-D inputs, or a prediction that is not finite and positive at a scored pixel.
    """
    pred_hw = np.asarray(pred_hw)
    gt_hw = np.asarray(gt_hw)
    if pred_hw.ndim != 2 or gt_hw.ndim != 2:
        raise ValueError(f"pred_hw and gt_hw must be 2-D depth maps, got shapes {pred_hw.shape} and {gt_hw.shape}")
    pred_hw = upsample_nearest(pred_hw, gt_hw.shape)
    mask = valid_mask(gt_hw, min_depth=min_depth, max_depth=max_depth)
    gt = gt_hw[mask].astype(np.float64)
    pred = pred_hw[mask].astype(np.float64)
    if gt.size == 0:
        return nan_metrics()
    bad = ~(np.isfinite(pred) & (pred > 0))
    if bad.any():
        raise ValueError(f"the prediction is not finite and positive at {int(bad.sum())} scored pixels")
    diff = gt - pred
    abs_diff = np.abs(diff)
    sq_diff = np.square(diff)
    ratio = np.maximum(gt / pred, pred / gt)
    n = float(gt.size)
    return {
        "abs": float(np.mean(abs_diff)),
        "abs_rel": float(np.mean(abs_diff / gt)),
        "abs_inv": float(np.mean(np.abs(1.0 / gt - 1.0 / pred))),
        "sq_rel": float(np.mean(sq_diff / gt)),
        "rmse": float(np.sqrt(np.mean(sq_diff))),
        "delta1": float(np.count_nonzero(ratio < 1.25) / n),
        "delta2": float(np.count_nonzero(ratio < 1.25**2) / n),
        "delta3": float(np.count_nonzero(ratio < 1.25**3) / n),
    }


def mean_metrics(per_frame: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Mean of each metric over the frames whose metrics are not NaN (NaN if there are none)."""
    out = {}
    for name in METRIC_NAMES:
        values = [float(f[name]) for f in per_frame if not math.isnan(float(f[name]))]
        out[name] = float(np.mean(values)) if values else math.nan
    return out


def evaluate_predictions(
    preds: Sequence[np.ndarray],
    gts: Sequence[np.ndarray],
    *,
    names: Sequence[str] | None = None,
    min_depth: float = DEFAULT_MIN_DEPTH,
    max_depth: float | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Score a sequence of predictions against their ground truths.

    Args:
        preds: P predicted depth maps ``(h, w)`` in metres (upsampled nearest to each ground truth).
        gts: P ground-truth depth maps ``(H, W)`` in metres.
        names: optional P frame names, stored as ``"name"`` in each per-frame entry.
        min_depth, max_depth: as :func:`depth_metrics`.
        progress: show a progress bar (plain lines when stderr is not a terminal).

    Returns:
        ``{"mean": {metric: value}, "per_frame": [{("name",) metric: value}], "n_frames": P,
        "n_scored": frames with valid pixels}``; the mean is over the scored frames only.
    """
    if len(preds) != len(gts):
        raise ValueError(f"{len(preds)} predictions but {len(gts)} ground-truth maps")
    if names is not None and len(names) != len(preds):
        raise ValueError(f"{len(names)} names for {len(preds)} predictions")
    from videomvs.log import progress as progress_bar

    per_frame: list[dict[str, Any]] = []
    for i in progress_bar(range(len(preds)), desc="scoring", unit="frame", disable=not progress, leave=False):
        try:
            metrics = depth_metrics(preds[i], gts[i], min_depth=min_depth, max_depth=max_depth)
        except ValueError as exc:
            label = names[i] if names is not None else f"frame {i}"
            raise ValueError(f"{label}: {exc}") from None
        entry: dict[str, Any] = {"name": str(names[i])} if names is not None else {}
        entry.update(metrics)
        per_frame.append(entry)
    n_scored = sum(1 for f in per_frame if not math.isnan(f["abs"]))
    return {"mean": mean_metrics(per_frame), "per_frame": per_frame, "n_frames": len(per_frame), "n_scored": n_scored}


def format_table(mean: dict[str, float], *, digits: int = 4) -> str:
    """A two-line aligned text table: metric names, then values (``nan`` for missing).

    Args:
        mean: ``{metric: value}`` (e.g. ``evaluate_predictions(...)["mean"]``); metrics of :data:`METRIC_NAMES`
            come first in the official order, any other keys after them.
        digits: decimals shown.
    """
    keys = [k for k in METRIC_NAMES if k in mean] + [k for k in mean if k not in METRIC_NAMES]
    cells = []
    for k in keys:
        v = mean[k]
        cells.append("nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{float(v):.{digits}f}")
    widths = [max(len(k), len(c)) for k, c in zip(keys, cells)]
    header = "  ".join(k.rjust(w) for k, w in zip(keys, widths))
    values = "  ".join(c.rjust(w) for c, w in zip(cells, widths))
    return header + "\n" + values
