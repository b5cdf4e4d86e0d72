"""Self-supervised losses for depth from posed images: no ground truth, only images, poses and intrinsics.

What adaptation to a new scene (:mod:`videomvs.adapt`) minimises, in the style of Monodepth2 (Godard et al.,
*Digging into self-supervised monocular depth estimation*, ICCV 2019), with the poses known instead of predicted:

* **photometric reprojection** (:func:`photometric_loss`): each source (measurement) image is warped into the
  reference view with the predicted reference depth and the known relative pose
  (:func:`videomvs.geometry.inverse_warp`, the project's one depth-based warp) and compared with the reference
  image by ``α·(1 − SSIM)/2 + (1 − α)·L1`` (α = 0.85); per pixel the **minimum over the sources** is kept (a
  pixel occluded in one source is usually visible in another), pixels that project outside every source are ignored, and
  **auto-masking** drops pixels whose error against the *unwarped* source is already lower than against the warped
  one (static pixels, texture-less regions and objects moving with the camera, which the warp cannot explain);
* **edge-aware smoothness** (:func:`edge_aware_smoothness`) of the mean-normalised inverse depth, its gradients
  weighted by ``exp(−|∇I|)``;
* optionally **multi-view depth consistency** (:func:`depth_consistency`) between the predicted depths of two views.

Every function is pure (tensors in, tensors out), documented with shapes, and works in float32 and float64.
Images here are RGB in 0..1 (:func:`denormalize_image` undoes the networks' ImageNet normalisation). Frames and
axes: ``docs/conventions.md``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import torch
import torch.nn.functional as F

from videomvs import geometry
from videomvs.data.preprocess import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB

VALID_COVERAGE = 0.999
"""A warped pixel is valid when the bilinear footprint of its sample lies inside the source image by at least this
fraction (a ones-channel warped along with the image)."""

INVALID_ERROR = 1e3
"""Error given to invalid samples so that the per-pixel minimum never picks them."""


@dataclass(frozen=True)
class SelfSupWeights:
    """Weights and options of :func:`selfsup_loss` (recorded in the provenance of adapted weights)."""

    photometric: float = 1.0
    """Weight of the photometric reprojection term (per scale, averaged over the scales)."""
    smoothness: float = 1e-3
    """Weight of the edge-aware smoothness of the mean-normalised inverse depth (divided by 2^s at scale 1/2^s)."""
    consistency: float = 0.0
    """Weight of the multi-view depth consistency between consecutive predicted keyframes (0 = off)."""
    ssim_alpha: float = 0.85
    """Share of the SSIM dissimilarity in the photometric error (the rest is L1)."""
    automask: bool = True
    """Ignore pixels whose error against the unwarped source is lower than against the warped one."""
    scales: int = 1
    """Number of the decoder's output scales used, finest first (1 = full resolution only, the default: on the
    HoloLens prefix it adapted as well as all 5 — abs-rel 0.1595 against 0.1614 — at half the cost; 5 = all, as
    Monodepth2's multi-scale loss)."""

    def __post_init__(self) -> None:
        if min(self.photometric, self.smoothness, self.consistency) < 0:
            raise ValueError("loss weights must be >= 0")
        if not 0.0 <= self.ssim_alpha <= 1.0:
            raise ValueError(f"ssim_alpha must lie in [0, 1], got {self.ssim_alpha}")
        if not 1 <= self.scales <= 5:
            raise ValueError(f"scales must be 1 … 5, got {self.scales}")

    def to_dict(self) -> dict:
        return asdict(self)


def _check_image(image: torch.Tensor, name: str) -> None:
    if image.dim() != 4 or image.shape[1] != 3:
        raise ValueError(f"{name} must be (B, 3, H, W), got {tuple(image.shape)}")


def _check_map(x: torch.Tensor, name: str, like: torch.Tensor) -> None:
    b, _, h, w = like.shape
    if tuple(x.shape) != (b, 1, h, w):
        raise ValueError(f"{name} must be {(b, 1, h, w)}, got {tuple(x.shape)}")


def denormalize_image(image_b3hw: torch.Tensor) -> torch.Tensor:
    """Undo the networks' ImageNet normalisation.

    Args:
        image_b3hw: (B, 3, H, W) normalised image (``(rgb/255 − mean)/std``, ``docs/conventions.md``).
    Returns:
        (B, 3, H, W) RGB in 0..1 (not clamped), in ``image_b3hw``'s dtype.
    """
    _check_image(image_b3hw, "image_b3hw")
    mean = image_b3hw.new_tensor(IMAGENET_MEAN_RGB).view(1, 3, 1, 1)
    std = image_b3hw.new_tensor(IMAGENET_STD_RGB).view(1, 3, 1, 1)
    return image_b3hw * std + mean


def ssim_dissimilarity(x_bchw: torch.Tensor, y_bchw: torch.Tensor) -> torch.Tensor:
    """``(1 − SSIM)/2`` per pixel and channel over 3×3 windows (reflection padding), clamped to [0, 1].

    Args:
        x_bchw, y_bchw: (B, C, H, W) images in 0..1 (H, W ≥ 2).
    Returns:
        (B, C, H, W); 0 where the windows are identical.
    """
    if x_bchw.shape != y_bchw.shape or x_bchw.dim() != 4:
        raise ValueError(f"x and y must be equal (B, C, H, W) shapes, got {tuple(x_bchw.shape)} and "
                         f"{tuple(y_bchw.shape)}")
    c1, c2 = 0.01**2, 0.03**2
    x = F.pad(x_bchw, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y_bchw, (1, 1, 1, 1), mode="reflect")
    # the five window means in one pooling call
    mu_x, mu_y, xx, yy, xy = F.avg_pool2d(torch.cat([x, y, x * x, y * y, x * y], 1), 3, 1).chunk(5, 1)
    sigma_x = xx - mu_x**2
    sigma_y = yy - mu_y**2
    sigma_xy = xy - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    denominator = (mu_x**2 + mu_y**2 + c1) * (sigma_x + sigma_y + c2)
    return torch.clamp((1 - numerator / denominator) / 2, 0, 1)


def photometric_error(target_b3hw: torch.Tensor, image_b3hw: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """``α·(1 − SSIM)/2 + (1 − α)·|target − image|``, averaged over the channels.

    Args:
        target_b3hw, image_b3hw: (B, 3, H, W) RGB in 0..1.
        alpha: share of the SSIM term.
    Returns:
        (B, 1, H, W) per-pixel error (0 for identical images).
    """
    _check_image(target_b3hw, "target_b3hw")
    _check_image(image_b3hw, "image_b3hw")
    l1 = (target_b3hw - image_b3hw).abs().mean(1, keepdim=True)
    if alpha == 0.0:
        return l1
    return alpha * ssim_dissimilarity(target_b3hw, image_b3hw).mean(1, keepdim=True) + (1 - alpha) * l1


def reproject_source(
    src_image_b3hw: torch.Tensor, depth_ref_b1hw: torch.Tensor, src_T_ref: torch.Tensor, K_b33: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp a source image into the reference view with the reference depth (:func:`videomvs.geometry.inverse_warp`).

    Args:
        src_image_b3hw: (B, 3, H, W) source image.
        depth_ref_b1hw: (B, 1, H, W) reference depth in metres (the prediction; gradients flow through it).
        src_T_ref: (B, 4, 4) ``inv(world_T_src) @ world_T_ref``.
        K_b33: (B, 3, 3) intrinsics at this resolution (shared by both views).
    Returns:
        ``(warped_b3hw, valid_b1hw)``: the source sampled in the reference view, and a bool mask of the pixels
        whose sample lies inside the source image (bilinear footprint, :data:`VALID_COVERAGE`) with positive depth.
    """
    _check_image(src_image_b3hw, "src_image_b3hw")
    _check_map(depth_ref_b1hw, "depth_ref_b1hw", src_image_b3hw)
    ones = torch.ones_like(src_image_b3hw[:, :1])
    warped = geometry.inverse_warp(torch.cat([src_image_b3hw, ones], 1), depth_ref_b1hw, src_T_ref, K_b33)
    valid = warped[:, 3:4].detach() > VALID_COVERAGE
    return warped[:, :3], valid


def photometric_loss(
    ref_image_b3hw: torch.Tensor,
    src_images_b3hw: Sequence[torch.Tensor],
    depth_ref_b1hw: torch.Tensor,
    src_T_refs: Sequence[torch.Tensor],
    K_b33: torch.Tensor,
    *,
    alpha: float = 0.85,
    automask: bool = True,
    identity_error_b1hw: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Photometric reprojection loss of a reference depth: per-pixel minimum over the sources, auto-masked.

    Args:
        ref_image_b3hw: (B, 3, H, W) reference RGB in 0..1.
        src_images_b3hw: M ≥ 1 source RGB images (B, 3, H, W) in 0..1.
        depth_ref_b1hw: (B, 1, H, W) predicted reference depth, metres.
        src_T_refs: M poses (B, 4, 4), ``inv(world_T_src) @ world_T_ref``, in the order of the images.
        K_b33: (B, 3, 3) intrinsics at (H, W).
        alpha: SSIM share of :func:`photometric_error`.
        automask: drop pixels where some unwarped source matches better than every warped one.
        identity_error_b1hw: the auto-mask's (B, 1, H, W) minimum error of the unwarped sources
            (:func:`identity_error`), when the caller computed it already (it does not depend on the depth).
    Returns:
        ``(loss, mask_b1hw)``: the mean minimum error over the kept pixels (a scalar; 0 when none is kept) and the
        bool mask of the kept pixels.
    """
    if len(src_images_b3hw) == 0 or len(src_images_b3hw) != len(src_T_refs):
        raise ValueError(f"need M >= 1 source images and as many poses, got {len(src_images_b3hw)} and "
                         f"{len(src_T_refs)}")
    _check_image(ref_image_b3hw, "ref_image_b3hw")
    errors, valids = [], []
    for image, pose in zip(src_images_b3hw, src_T_refs):
        warped, valid = reproject_source(image, depth_ref_b1hw, pose, K_b33)
        error = photometric_error(ref_image_b3hw, warped, alpha)
        errors.append(torch.where(valid, error, torch.full_like(error, INVALID_ERROR)))
        valids.append(valid)
    reprojection = torch.cat(errors, 1).min(1, keepdim=True).values
    mask = torch.cat(valids, 1).any(1, keepdim=True)
    if automask:
        if identity_error_b1hw is None:
            identity_error_b1hw = identity_error(ref_image_b3hw, src_images_b3hw, alpha)
        mask = mask & (reprojection.detach() < identity_error_b1hw)
    count = mask.sum()
    loss = torch.where(mask, reprojection, torch.zeros_like(reprojection)).sum() / count.clamp(min=1)
    return loss, mask


def identity_error(ref_image_b3hw: torch.Tensor, src_images_b3hw: Sequence[torch.Tensor], alpha: float = 0.85
                   ) -> torch.Tensor:
    """The auto-mask's reference: per pixel, the lowest :func:`photometric_error` of an *unwarped* source.

    Args:
        ref_image_b3hw: (B, 3, H, W) reference RGB in 0..1; src_images_b3hw: M sources (B, 3, H, W).
        alpha: SSIM share.
    Returns:
        (B, 1, H, W), detached.
    """
    with torch.no_grad():
        return torch.cat([photometric_error(ref_image_b3hw, image, alpha) for image in src_images_b3hw], 1
                         ).min(1, keepdim=True).values


def edge_aware_smoothness(inverse_depth_b1hw: torch.Tensor, image_b3hw: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of the mean-normalised inverse depth: ``mean |∂d| · exp(−mean_c |∂I|)``, x and y.

    Args:
        inverse_depth_b1hw: (B, 1, H, W) inverse depth (1/m), H, W ≥ 2.
        image_b3hw: (B, 3, H, W) RGB in 0..1 at the same size.
    Returns:
        Scalar (0 for a constant inverse depth).
    """
    _check_image(image_b3hw, "image_b3hw")
    _check_map(inverse_depth_b1hw, "inverse_depth_b1hw", image_b3hw)
    d = inverse_depth_b1hw / (inverse_depth_b1hw.mean((2, 3), keepdim=True) + 1e-7)
    dx = (d[..., :, :-1] - d[..., :, 1:]).abs()
    dy = (d[..., :-1, :] - d[..., 1:, :]).abs()
    ix = (image_b3hw[..., :, :-1] - image_b3hw[..., :, 1:]).abs().mean(1, keepdim=True)
    iy = (image_b3hw[..., :-1, :] - image_b3hw[..., 1:, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def depth_consistency(
    depth_ref_b1hw: torch.Tensor, depth_src_b1hw: torch.Tensor, src_T_ref: torch.Tensor, K_b33: torch.Tensor
) -> torch.Tensor:
    """Multi-view consistency of two predicted depths: ``|z − d_src| / (z + d_src)`` over the co-visible pixels.

    Each reference pixel is lifted with its depth and moved into the source camera (its depth there is z); the
    source's predicted depth is sampled where it projects (:func:`videomvs.geometry.inverse_warp`).

    Args:
        depth_ref_b1hw, depth_src_b1hw: (B, 1, H, W) predicted depths (metres) of the two views.
        src_T_ref: (B, 4, 4) ``inv(world_T_src) @ world_T_ref``.
        K_b33: (B, 3, 3) intrinsics at (H, W).
    Returns:
        Scalar mean over the pixels that project inside the source with z > 0 (0 if there are none).
    """
    _check_map(depth_src_b1hw, "depth_src_b1hw", depth_ref_b1hw)
    points_ref = geometry.backproject_depth(depth_ref_b1hw, K_b33).permute(0, 2, 3, 1)  # B,H,W,3
    z = geometry.transform_points(src_T_ref[:, None], points_ref)[..., 2].unsqueeze(1)  # B,1,H,W
    ones = torch.ones_like(depth_src_b1hw)
    sampled = geometry.inverse_warp(torch.cat([depth_src_b1hw, ones], 1), depth_ref_b1hw, src_T_ref, K_b33)
    valid = (sampled[:, 1:2].detach() > VALID_COVERAGE) & (z.detach() > 0)
    diff = (z - sampled[:, :1]).abs() / (z + sampled[:, :1]).clamp(min=1e-6)
    return torch.where(valid, diff, torch.zeros_like(diff)).sum() / valid.sum().clamp(min=1)


def _at_full_resolution(inverse_b1hw: torch.Tensor, size_hw: tuple[int, int]) -> torch.Tensor:
    if tuple(inverse_b1hw.shape[-2:]) == tuple(size_hw):
        return inverse_b1hw
    return F.interpolate(inverse_b1hw, size=size_hw, mode="bilinear", align_corners=False)


def selfsup_loss(
    ref_image_b3hw: torch.Tensor,
    src_images_b3hw: Sequence[torch.Tensor],
    inverse_depths: Sequence[torch.Tensor],
    src_T_refs: Sequence[torch.Tensor],
    K_b33: torch.Tensor,
    weights: SelfSupWeights = SelfSupWeights(),
    identity_error_b1hw: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Photometric + smoothness loss of one prediction over its output scales (Monodepth2's multi-scale scheme).

    Each used scale's inverse depth is upsampled bilinearly to the image resolution and reprojected there
    (:func:`photometric_loss`); its smoothness is taken at its own resolution against the image resized to it,
    weighted by ``1/2^s`` at scale 1/2^s. Both terms are averaged over the scales.

    Args:
        ref_image_b3hw: (B, 3, H, W) reference RGB in 0..1.
        src_images_b3hw: M source RGB images (B, 3, H, W) in 0..1.
        inverse_depths: the decoder's inverse depths, coarsest first, finest (B, 1, H, W) last
            (``DepthOutput.inverse_depths``).
        src_T_refs: M poses (B, 4, 4) ``inv(world_T_src) @ world_T_ref``.
        K_b33: (B, 3, 3) intrinsics at (H, W).
        weights: the weights and options.
        identity_error_b1hw: :func:`identity_error` of these images if already known (computed here otherwise).
    Returns:
        ``(loss, terms)``: the weighted scalar sum and, detached, ``photometric``, ``smoothness`` and
        ``mask_fraction`` (kept pixels of the finest scale).
    """
    height, width = ref_image_b3hw.shape[-2:]
    used = list(inverse_depths)[::-1][: weights.scales]  # finest first
    photometric = ref_image_b3hw.new_zeros(())
    smoothness = ref_image_b3hw.new_zeros(())
    mask_fraction = ref_image_b3hw.new_zeros(())
    if weights.automask and identity_error_b1hw is None:
        identity_error_b1hw = identity_error(ref_image_b3hw, src_images_b3hw, weights.ssim_alpha)
    for s, inverse in enumerate(used):
        inverse = inverse.to(ref_image_b3hw.dtype)
        depth = 1.0 / _at_full_resolution(inverse, (height, width))
        loss, mask = photometric_loss(ref_image_b3hw, src_images_b3hw, depth, src_T_refs, K_b33,
                                      alpha=weights.ssim_alpha, automask=weights.automask,
                                      identity_error_b1hw=identity_error_b1hw)
        photometric = photometric + loss
        if s == 0:
            mask_fraction = mask.float().mean()
        if weights.smoothness > 0:
            image = ref_image_b3hw
            if tuple(inverse.shape[-2:]) != (height, width):
                image = F.interpolate(ref_image_b3hw, size=tuple(inverse.shape[-2:]), mode="area")
            smoothness = smoothness + edge_aware_smoothness(inverse, image) / 2**s
    photometric, smoothness = photometric / len(used), smoothness / len(used)
    total = weights.photometric * photometric + weights.smoothness * smoothness
    return total, {"photometric": photometric.detach(), "smoothness": smoothness.detach(),
                   "mask_fraction": mask_fraction.detach()}
