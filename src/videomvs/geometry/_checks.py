"""Shape and dtype checks at the public boundaries of the geometry functions."""

from __future__ import annotations

from typing import Sequence

import torch


def check_tensor(x: object, name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {x.dtype}")
    return x


def check_shape(x: object, name: str, shape: Sequence[int | str | None]) -> torch.Tensor:
    """Check ``x.shape`` against ``shape``: ints must match, strings name free dims, ``...`` not supported.

    A leading ``"*"`` entry admits any number of leading dimensions.
    """
    x = check_tensor(x, name)
    want = list(shape)
    got = list(x.shape)
    if want and want[0] == "*":
        want = want[1:]
        if len(got) < len(want):
            raise ValueError(f"{name} must have shape (..., {', '.join(map(str, want))}), got {tuple(got)}")
        got = got[len(got) - len(want):]
    if len(got) != len(want) or any(isinstance(w, int) and w != g for w, g in zip(want, got)):
        raise ValueError(f"{name} must have shape ({', '.join(map(str, shape))}), got {tuple(x.shape)}")
    return x


def check_same(ref: torch.Tensor, *others: tuple[torch.Tensor, str]) -> None:
    for t, name in others:
        if t.dtype != ref.dtype:
            raise TypeError(f"{name} has dtype {t.dtype}, expected {ref.dtype} (all inputs must share one dtype)")
        if t.device != ref.device:
            raise ValueError(f"{name} is on {t.device}, expected {ref.device}")


def check_frame_count(src_features: Sequence[object], world_T_srcs: Sequence[object]) -> None:
    """At least one measurement frame, and one pose per frame."""
    if len(src_features) == 0 or len(src_features) != len(world_T_srcs):
        raise ValueError(
            f"need ≥ 1 measurement frame and one pose per frame, got {len(src_features)} features and "
            f"{len(world_T_srcs)} poses"
        )
