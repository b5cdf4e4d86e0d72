"""Fused plane-sweep cost volume on the CPU: the warp and the dot product in one pass, forward and backward.

:func:`fused_cost_volume` computes what :func:`videomvs.geometry.cost_volume` computes with ``method="reference"``
(``grid_sample`` of every plane, dot product with the reference features, mean over measurement frames) without
materialising the C×D×H×W warped features: a Numba kernel walks every reference pixel and plane, finds the four
bilinear corners in each measurement frame and accumulates their weighted dot products. Gradients flow to both
feature maps (the poses, intrinsics and planes are constants). Conventions: ``docs/conventions.md``.

Features of any floating dtype are accepted; the kernel runs in float64 for float64 features and in float32
otherwise (bfloat16/float16 features are widened), with sample positions always in float64. The result has the
features' dtype and channels-last strides (its memory is B×H×W×D), which is what the encoder's channels-last
convolutions want; ``.contiguous()`` gives NCHW.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Sequence

import numpy as np
import torch

from videomvs.geometry._checks import check_frame_count, check_same, check_shape


@lru_cache(maxsize=1)
def _kernels():
    from videomvs.geometry import _cost_kernels

    return _cost_kernels


@lru_cache(maxsize=1)
def fused_available() -> bool:
    """True when the Numba kernels import (``numba`` installed); asked once per process."""
    try:
        _kernels()
    except ImportError:
        return False
    return True


def _homographies(
    world_T_ref: torch.Tensor, world_T_srcs: Sequence[torch.Tensor], K_b33: torch.Tensor
) -> tuple[np.ndarray, np.ndarray]:
    """``A = K R K⁻¹`` (M, B, 3, 3) and ``b = K t`` (M, B, 3) in float64 from ``src_T_ref`` of every frame (all
    formed in float64 from the given poses and intrinsics)."""
    K = K_b33.detach().double().cpu()
    K_inv = torch.inverse(K)
    world_T_ref = world_T_ref.detach().double().cpu()
    A, b = [], []
    for world_T_src in world_T_srcs:
        src_T_ref = torch.inverse(world_T_src.detach().double().cpu()).bmm(world_T_ref)
        A.append(K.bmm(src_T_ref[:, :3, :3]).bmm(K_inv))
        b.append(K.bmm(src_T_ref[:, :3, 3:4])[..., 0])
    return torch.stack(A).numpy(), torch.stack(b).numpy()


def _scale(height: int, width: int, official_grid: bool) -> np.ndarray:
    """Per-axis factor from the divided pixel position to ``grid_sample(align_corners=True)``'s sample position."""
    if official_grid:  # ((x − W/2)/(W/2) + 1)/2 · (W − 1)
        return np.array([(width - 1) / width, (height - 1) / height], dtype=np.float64)
    return np.array([1.0 if width > 1 else 0.0, 1.0 if height > 1 else 0.0], dtype=np.float64)


class _FusedCost(torch.autograd.Function):
    """(B, H, W, C) reference, (M, B, H, W, C) sources → (B, H, W, D) cost; float32 or float64, contiguous."""

    @staticmethod
    def forward(ctx, ref_bhwc, srcs_mbhwc, A, b, depths, scale):  # type: ignore[override]
        kernels = _kernels()
        kernels.set_threads(torch.get_num_threads())
        batch, height, width, _ = ref_bhwc.shape
        # outputs come from torch's allocator (64-byte aligned, as every other tensor): oneDNN's kernels downstream
        # may take alignment-dependent code paths, and bit-exact resumes need the same path in every process
        out = ref_bhwc.new_empty((batch, height, width, depths.shape[0]))
        kernels.cost_forward(ref_bhwc.numpy(), srcs_mbhwc.numpy(), A, b, depths, scale, out.numpy())
        ctx.save_for_backward(ref_bhwc, srcs_mbhwc)
        ctx.params = (A, b, depths, scale)  # depths: 1 / plane depth
        return out

    @staticmethod
    def backward(ctx, grad_bhwd):  # type: ignore[override]
        kernels = _kernels()
        kernels.set_threads(torch.get_num_threads())
        ref_bhwc, srcs_mbhwc = ctx.saved_tensors
        A, b, depths, scale = ctx.params
        ref, srcs = ref_bhwc.numpy(), srcs_mbhwc.numpy()
        grad = grad_bhwd.to(ref_bhwc.dtype).contiguous().numpy()
        grad_ref = torch.empty_like(ref_bhwc)
        chunks = srcs_mbhwc.new_empty((kernels.N_CHUNKS, *srcs.shape))  # zeroed inside the kernel
        kernels.cost_backward(grad, ref, srcs, A, b, depths, scale, grad_ref.numpy(), chunks.numpy())
        return grad_ref, chunks.sum(0), None, None, None, None


def fused_cost_volume(
    ref_features_bchw: torch.Tensor,
    src_features: Sequence[torch.Tensor],
    world_T_ref: torch.Tensor,
    world_T_srcs: Sequence[torch.Tensor],
    K_b33: torch.Tensor,
    depths_d: torch.Tensor,
    *,
    official_grid: bool = True,
) -> torch.Tensor:
    """Cost volume averaged over the measurement frames, fused (CPU tensors only).

    Args:
        ref_features_bchw: (B, C, H, W) reference features at the cost-volume resolution (any memory format).
        src_features: M tensors (B, C, H, W), the measurement features.
        world_T_ref: (B, 4, 4) reference pose; world_T_srcs: M poses (B, 4, 4) (constants: no gradient).
        K_b33: (B, 3, 3) intrinsics at the feature resolution.
        depths_d: (D,) plane depths.
        official_grid: the official grid normalisation quirk (see :func:`videomvs.geometry.plane_sweep_grid`).
    Returns:
        (B, D, H, W) in the features' dtype, channels-last strides.
    """
    check_frame_count(src_features, world_T_srcs)
    check_shape(ref_features_bchw, "ref_features_bchw", ["B", "C", "H", "W"])
    batch, _, height, width = ref_features_bchw.shape
    for j, (features, pose) in enumerate(zip(src_features, world_T_srcs)):
        check_shape(features, f"src_features[{j}]", list(ref_features_bchw.shape))
        check_shape(pose, f"world_T_srcs[{j}]", [batch, 4, 4])
    check_shape(world_T_ref, "world_T_ref", [batch, 4, 4])
    check_shape(K_b33, "K_b33", [batch, 3, 3])
    check_shape(depths_d, "depths_d", ["D"])
    check_same(ref_features_bchw, *((f, "src_features") for f in src_features))
    if ref_features_bchw.device.type != "cpu":
        raise ValueError(f"the fused cost volume runs on the CPU, got features on {ref_features_bchw.device}")
    dtype = ref_features_bchw.dtype
    kernel_dtype = torch.float64 if dtype == torch.float64 else torch.float32
    ref = ref_features_bchw.permute(0, 2, 3, 1).to(kernel_dtype).contiguous()
    srcs = torch.stack([f.permute(0, 2, 3, 1).to(kernel_dtype) for f in src_features]).contiguous()
    A, b = _homographies(world_T_ref, world_T_srcs, K_b33)
    inv_depths = 1.0 / depths_d.detach().double().cpu().numpy()
    cost_bhwd = _FusedCost.apply(ref, srcs, A, b, inv_depths, _scale(height, width, official_grid))
    return cost_bhwd.permute(0, 3, 1, 2).to(dtype)
