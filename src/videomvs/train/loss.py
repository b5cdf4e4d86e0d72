"""Training loss of DeepVideoMVS: mean L1 error of inverse depth at every output scale over valid ground truth.

For each output scale the ground truth is resized to that scale with nearest-neighbour interpolation
(``torch.nn.functional.interpolate(mode="nearest")``, as the official ``calculate_loss``); pixels whose resized
ground truth is 0 or not finite are ignored; the scale's term is ``Σ |1/gt − inv_pred| / n_valid`` over the
whole batch (one mean over all valid pixels of all samples, as the official meters). The loss of a prediction
is the sum of its scale terms (all weights 1); training sums it over the predicted frames.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F


def resize_depth_nearest(depth_b1hw: torch.Tensor, size_hw: tuple[int, int]) -> torch.Tensor:
    """Nearest-neighbour resize of a (B, 1, H, W) depth map to ``size_hw`` (no-op at the same size)."""
    if tuple(depth_b1hw.shape[-2:]) == tuple(size_hw):
        return depth_b1hw
    return F.interpolate(depth_b1hw, size=tuple(size_hw), mode="nearest")


def inverse_depth_l1(
    inverse_pred_b1hw: torch.Tensor, depth_gt_b1hw: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sum and count of ``|1/gt − inverse_pred|`` over the valid pixels of one scale.

    Args:
        inverse_pred_b1hw: (B, 1, h, w) predicted inverse depth (1/m).
        depth_gt_b1hw: (B, 1, H, W) ground-truth depth in metres, 0 (or non-finite) = no value; resized nearest
            to (h, w).
    Returns:
        ``(sum, count)``: float32 scalar tensors (count is the number of valid pixels).
    """
    if inverse_pred_b1hw.dim() != 4 or inverse_pred_b1hw.shape[1] != 1:
        raise ValueError(f"inverse_pred_b1hw must be (B, 1, h, w), got {tuple(inverse_pred_b1hw.shape)}")
    if depth_gt_b1hw.dim() != 4 or depth_gt_b1hw.shape[1] != 1 or depth_gt_b1hw.shape[0] != inverse_pred_b1hw.shape[0]:
        raise ValueError(
            f"depth_gt_b1hw must be (B, 1, H, W) with B = {inverse_pred_b1hw.shape[0]}, got {tuple(depth_gt_b1hw.shape)}"
        )
    gt = resize_depth_nearest(depth_gt_b1hw.float(), tuple(inverse_pred_b1hw.shape[-2:]))
    valid = torch.isfinite(gt) & (gt > 0)
    inverse_gt = torch.where(valid, 1.0 / torch.where(valid, gt, torch.ones_like(gt)), torch.zeros_like(gt))
    diff = torch.where(valid, (inverse_gt - inverse_pred_b1hw.float()).abs(), torch.zeros_like(gt))
    return diff.sum(), valid.sum().to(torch.float32)


def multiscale_inverse_depth_loss(
    inverse_depths: Sequence[torch.Tensor], depth_gt_b1hw: torch.Tensor, weights: Sequence[float] | None = None
) -> torch.Tensor:
    """Σ_scales w_s · mean_valid |1/gt − inv_pred_s| (a scale without valid pixels contributes 0).

    Args:
        inverse_depths: the decoder's (B, 1, h_s, w_s) inverse depths (``DepthOutput.inverse_depths``).
        depth_gt_b1hw: (B, 1, H, W) ground-truth depth, metres.
        weights: per-scale weights (default all 1, as the paper).
    Returns:
        float32 scalar tensor.
    """
    weights = [1.0] * len(inverse_depths) if weights is None else list(weights)
    if len(weights) != len(inverse_depths):
        raise ValueError(f"{len(weights)} weights for {len(inverse_depths)} scales")
    total = depth_gt_b1hw.new_zeros((), dtype=torch.float32)
    for w, inverse in zip(weights, inverse_depths):
        s, n = inverse_depth_l1(inverse, depth_gt_b1hw)
        total = total + w * s / n.clamp(min=1.0)
    return total


def full_resolution_l1_inv(inverse_full_b1hw: torch.Tensor, depth_gt_b1hw: torch.Tensor) -> float:
    """Mean ``|1/gt − inverse_pred|`` at full resolution (a logging metric; NaN without valid pixels)."""
    s, n = inverse_depth_l1(inverse_full_b1hw.detach(), depth_gt_b1hw)
    return float(s / n) if float(n) > 0 else float("nan")


def cost_volume_matching_loss(
    cost_bdhw: torch.Tensor,
    depth_gt_b1hw: torch.Tensor,
    min_depth: float,
    max_depth: float,
    sharpness: float = 3.0,
) -> torch.Tensor:
    """Cross-entropy of the plane-sweep cost volume against the ground-truth plane (a training aid, not the paper).

    Each pixel's matching scores are standardised over the planes (zero mean, unit deviation, so the loss does not
    depend on the feature scale), multiplied by ``sharpness`` and soft-maxed; the target puts weight on the two
    planes around the ground truth, linearly in inverse depth (plane ``i`` has inverse depth ``1/max_depth +
    i·(1/min_depth − 1/max_depth)/(D − 1)``, as :func:`videomvs.geometry.depth_planes`). It trains the feature
    extractor and FPN to match directly, which the depth losses alone do slowly when MnasNet starts from random
    weights. Pixels without ground truth or outside the plane range are ignored.

    Args:
        cost_bdhw: (B, D, h, w) matching scores (higher = more similar).
        depth_gt_b1hw: (B, 1, H, W) ground-truth depth in metres (0 / non-finite = none), resized nearest to (h, w).
        min_depth, max_depth: the plane range.
        sharpness: factor on the standardised scores.
    Returns:
        float32 scalar: mean over the valid pixels (0 when there are none).
    """
    if cost_bdhw.dim() != 4 or cost_bdhw.shape[1] < 2:
        raise ValueError(f"cost_bdhw must be (B, D >= 2, h, w), got {tuple(cost_bdhw.shape)}")
    n_planes = cost_bdhw.shape[1]
    gt = resize_depth_nearest(depth_gt_b1hw.float(), tuple(cost_bdhw.shape[-2:]))[:, 0]
    valid = torch.isfinite(gt) & (gt > 0)
    inverse = torch.where(valid, 1.0 / torch.where(valid, gt, torch.ones_like(gt)), torch.zeros_like(gt))
    step = (1.0 / min_depth - 1.0 / max_depth) / (n_planes - 1)
    position = (inverse - 1.0 / max_depth) / step  # fractional plane index
    valid = valid & (position >= 0) & (position <= n_planes - 1)
    position = position.clamp(0.0, n_planes - 1.0)
    lower = position.floor().clamp(max=n_planes - 2)
    upper_weight = position - lower
    cost = cost_bdhw.float()
    z = (cost - cost.mean(1, keepdim=True)) / (cost.std(1, keepdim=True) + 1e-5)
    log_p = F.log_softmax(sharpness * z, dim=1)
    lower_i = lower.long()[:, None]
    nll = -((1.0 - upper_weight) * log_p.gather(1, lower_i)[:, 0] + upper_weight * log_p.gather(1, lower_i + 1)[:, 0])
    count = valid.sum()
    return torch.where(valid, nll, torch.zeros_like(nll)).sum() / count.clamp(min=1).to(torch.float32)
