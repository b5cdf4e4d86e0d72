"""Training forward passes: a batch in, the summed multi-scale loss (and what logging needs) out.

:class:`PairObjective` follows the supplementary's pair training: one measurement frame, both images predicted as
the reference in turn (``two_way``), with random horizontal flips of the reference features, cost volume, image
and ground truth. :class:`FusionObjective` runs a subsequence through the fusion network: frame 0 only serves as
the first measurement frame; frames 1 … L−1 are predicted in order with the previous frame as measurement frame,
carrying the recurrent state, and the hidden state is warped with ground-truth depth (``warp="gt"``, reduced to
1/32 by nearest sampling) or with the network's own previous prediction, detached (``warp="pred"``).

Both are ``nn.Module`` s wrapping the network so that :class:`torch.nn.parallel.DistributedDataParallel` can wrap
them. Both run the network's one step (:meth:`videomvs.models.PairNet.step`). Under mixed precision the
convolutions run in the autocast dtype, while the plane-sweep cost volume (the fused kernel; its sample positions
are float64), the hidden-state warp and the recurrent cell run in float32 (poses and pixel coordinates need it).
"""

from __future__ import annotations

import contextlib
from typing import Literal

import torch
from torch import nn

from videomvs import geometry
from videomvs.models import FusionState, PairNet
from videomvs.models.blocks import is_channels_last
from videomvs.models.networks import StepHooks
from videomvs.train.loss import cost_volume_matching_loss, inverse_depth_l1, multiscale_inverse_depth_loss


class _Objective(nn.Module):
    def __init__(self, model: PairNet, *, amp_dtype: torch.dtype | None = None, cost_loss_weight: float = 0.0
                 ) -> None:
        super().__init__()
        self.model = model
        self.amp_dtype = amp_dtype
        self.cost_loss_weight = float(cost_loss_weight)

    def cost_loss(self, cost_bdhw: torch.Tensor, depth_b1hw: torch.Tensor) -> torch.Tensor:
        """``cost_loss_weight`` × :func:`~videomvs.train.loss.cost_volume_matching_loss` (0 when the weight is 0)."""
        if self.cost_loss_weight == 0.0:
            return cost_bdhw.new_zeros((), dtype=torch.float32)
        arch = self.model.arch
        return self.cost_loss_weight * cost_volume_matching_loss(cost_bdhw, depth_b1hw, arch.min_depth, arch.max_depth)

    def _device_type(self, x: torch.Tensor) -> str:
        return x.device.type

    def autocast(self, like: torch.Tensor):
        """Autocast context for the convolutions (a no-op without AMP)."""
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self._device_type(like), dtype=self.amp_dtype)

    def full_precision(self, like: torch.Tensor):
        """Autocast switched off (geometry, cell, loss)."""
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self._device_type(like), enabled=False)

    def hooks(self, like: torch.Tensor) -> StepHooks:
        """Precision contexts of :meth:`~videomvs.models.PairNet.step`: autocast for the convolutions, off for the
        geometry and the recurrent cell."""
        return StepHooks(convs=lambda: self.autocast(like), geometry=lambda: self.full_precision(like))

    def batched_features(self, images_bl3hw: torch.Tensor) -> list[tuple[torch.Tensor, ...]]:
        """FPN features of every frame, computed in one batch; returns L tuples of (B, C, h, w) levels.

        A model in ``channels_last`` (CPU bfloat16 training) gets its images in that layout too."""
        b, length = images_bl3hw.shape[:2]
        flat = images_bl3hw.flatten(0, 1)
        if model_is_channels_last(self.model):
            flat = flat.contiguous(memory_format=torch.channels_last)
        with self.autocast(images_bl3hw):
            levels = self.model.features(flat)
        levels = [lv.view(b, length, *lv.shape[1:]) for lv in levels]
        return [tuple(lv[:, i] for lv in levels) for i in range(length)]


def model_is_channels_last(model: nn.Module) -> bool:
    """True when the model's first convolution weight is in ``channels_last`` layout."""
    conv = next((m for m in model.modules() if isinstance(m, nn.Conv2d)), None)
    return conv is not None and is_channels_last(conv.weight)


def _check_batch(images: torch.Tensor, depths: torch.Tensor, poses: torch.Tensor, K: torch.Tensor) -> None:
    if images.dim() != 5 or images.shape[2] != 3:
        raise ValueError(f"images must be (B, L, 3, H, W), got {tuple(images.shape)}")
    b, length, _, h, w = images.shape
    if tuple(depths.shape) != (b, length, 1, h, w):
        raise ValueError(f"depths must be {(b, length, 1, h, w)}, got {tuple(depths.shape)}")
    if tuple(poses.shape) != (b, length, 4, 4):
        raise ValueError(f"world_T_cam must be {(b, length, 4, 4)}, got {tuple(poses.shape)}")
    if tuple(K.shape) != (b, 3, 3):
        raise ValueError(f"K must be {(b, 3, 3)}, got {tuple(K.shape)}")


class PairObjective(_Objective):
    """Pair-network training loss of a batch of pairs.

    Args:
        model: a :class:`~videomvs.models.PairNet`.
        two_way: predict both images as the reference (else only the second, with the first as measurement).
        amp_dtype: autocast dtype, or None.
    """

    def __init__(self, model: PairNet, *, two_way: bool = True, amp_dtype: torch.dtype | None = None,
                 cost_loss_weight: float = 0.0) -> None:
        super().__init__(model, amp_dtype=amp_dtype, cost_loss_weight=cost_loss_weight)
        self.two_way = two_way

    def forward(
        self,
        images: torch.Tensor,
        depths: torch.Tensor,
        world_T_cam: torch.Tensor,
        K: torch.Tensor,
        flips: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Loss of a batch.

        Args:
            images: (B, 2, 3, H, W) normalised; depths: (B, 2, 1, H, W) metres; world_T_cam: (B, 2, 4, 4);
            K: (B, 3, 3) at the image resolution.
            flips: optional (2,) bool: flip the prediction with reference 0 / reference 1 horizontally.
        Returns:
            ``(loss, info)``: the summed loss (scalar) and, detached, ``depth`` (B, 1, H, W) prediction of
            reference 1 (un-flipped), ``l1_inv_sum`` / ``l1_inv_count`` at full resolution.
        """
        _check_batch(images, depths, world_T_cam, K)
        if images.shape[1] != 2:
            raise ValueError(f"pair training needs 2 frames per sample, got {images.shape[1]}")
        feats = self.batched_features(images)
        directions = [(0, 1), (1, 0)] if self.two_way else [(1, 0)]
        hooks = self.hooks(images)
        loss = images.new_zeros((), dtype=torch.float32)
        info: dict[str, torch.Tensor] = {}
        l1_sum = images.new_zeros((), dtype=torch.float32)
        l1_count = images.new_zeros((), dtype=torch.float32)
        for ref, src in directions:
            flipped = bool(flips[ref]) if flips is not None else False
            out = self.model.step(feats[ref], [feats[src][0]], world_T_cam[:, ref], [world_T_cam[:, src]], K,
                                  images[:, ref], flip=flipped, hooks=hooks)
            depth = torch.flip(depths[:, ref], dims=[-1]) if flipped else depths[:, ref]
            with self.full_precision(images):
                loss = loss + self.cost_loss(out.extras["cost_volume"].float(), depths[:, ref])
                inverse = [inv.float() for inv in out.depth.inverse_depths]
                loss = loss + multiscale_inverse_depth_loss(inverse, depth)
                s, n = inverse_depth_l1(inverse[-1].detach(), depth)
            l1_sum, l1_count = l1_sum + s, l1_count + n
            if ref == 1:
                pred = out.depth.depths[-1].detach().float()
                info["depth"] = torch.flip(pred, dims=[-1]) if flipped else pred
        info["l1_inv_sum"] = l1_sum
        info["l1_inv_count"] = l1_count
        return loss, info


class FusionObjective(_Objective):
    """Fusion-network training loss of a batch of subsequences.

    Args:
        model: a :class:`~videomvs.models.FusionNet`.
        warp: ``gt`` (ground-truth depth warps the hidden state) or ``pred`` (the detached previous prediction).
        amp_dtype: autocast dtype, or None.
    """

    def __init__(self, model: PairNet, *, warp: Literal["gt", "pred"] = "gt",
                 amp_dtype: torch.dtype | None = None, cost_loss_weight: float = 0.0) -> None:
        super().__init__(model, amp_dtype=amp_dtype, cost_loss_weight=cost_loss_weight)
        if warp not in ("gt", "pred"):
            raise ValueError(f"warp must be 'gt' or 'pred', got {warp!r}")
        self.warp = warp

    def forward(
        self,
        images: torch.Tensor,
        depths: torch.Tensor,
        world_T_cam: torch.Tensor,
        K: torch.Tensor,
        flips: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Loss of a batch, summed over frames 1 … L−1.

        Args:
            images: (B, L, 3, H, W); depths: (B, L, 1, H, W); world_T_cam: (B, L, 4, 4); K: (B, 3, 3).
            flips: ignored (accepted for a uniform call).
        Returns:
            ``(loss, info)`` with, detached, ``depth`` (B, 1, H, W) = the last frame's prediction and
            ``l1_inv_sum`` / ``l1_inv_count`` at full resolution over all predicted frames.
        """
        _check_batch(images, depths, world_T_cam, K)
        b, length, _, height, width = images.shape
        feats = self.batched_features(images)
        hooks = self.hooks(images)
        state: FusionState | None = None
        loss = images.new_zeros((), dtype=torch.float32)
        l1_sum = images.new_zeros((), dtype=torch.float32)
        l1_count = images.new_zeros((), dtype=torch.float32)
        pred = None
        for i in range(1, length):
            pose = world_T_cam[:, i]
            hypothesis = None
            if state is not None and self.warp == "gt":
                hypothesis = geometry.downsample_nearest(depths[:, i], 32)
            out = self.model.step(feats[i], [feats[i - 1][0]], pose, [world_T_cam[:, i - 1]], K, images[:, i], state,
                                  depth_hypothesis=hypothesis, hooks=hooks)
            with self.full_precision(images):
                loss = loss + self.cost_loss(out.extras["cost_volume"].float(), depths[:, i])
                inverse = [inv.float() for inv in out.depth.inverse_depths]
                loss = loss + multiscale_inverse_depth_loss(inverse, depths[:, i])
                s, n = inverse_depth_l1(inverse[-1].detach(), depths[:, i])
            l1_sum, l1_count = l1_sum + s, l1_count + n
            pred = out.depth.depths[-1].float()
            assert out.state is not None
            state = FusionState(hidden=out.state.hidden, cell=out.state.cell, depth_b1hw=pred.detach(),
                                world_T_cam=pose)
        assert pred is not None
        return loss, {"depth": pred.detach(), "l1_inv_sum": l1_sum, "l1_inv_count": l1_count}


def make_objective(model: PairNet, network: str, *, two_way: bool = True, warp: str = "gt",
                   amp_dtype: torch.dtype | None = None, cost_loss_weight: float = 0.0) -> _Objective:
    """The objective of ``network`` (``pair``/``fusion``); ``cost_loss_weight`` > 0 adds the cost-volume matching
    loss (:func:`~videomvs.train.loss.cost_volume_matching_loss`) of every cost volume."""
    if network == "pair":
        return PairObjective(model, two_way=two_way, amp_dtype=amp_dtype, cost_loss_weight=cost_loss_weight)
    if network == "fusion":
        return FusionObjective(model, warp=warp, amp_dtype=amp_dtype,  # type: ignore[arg-type]
                               cost_loss_weight=cost_loss_weight)
    raise ValueError(f"unknown network {network!r}")
