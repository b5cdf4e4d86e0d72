"""Distributed set-up (torchrun process groups, collectives, replica checksums) and the training device and
precision (``--device``, ``--amp``) of :mod:`videomvs.train.loop`."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from typing import Any

import torch

from videomvs.errors import ConfigError

# ---------------------------------------------------------------------------------------------------------------
# distributed set-up


@dataclass(frozen=True)
class DistInfo:
    """Process group facts: ``rank``, ``world_size``, ``local_rank``; ``enabled`` when there are several processes."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device_kind: str) -> DistInfo:
    """Join the process group torchrun describes (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``); single process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", rank))
    if not dist.is_initialized():
        backend = "nccl" if device_kind == "cuda" else "gloo"
        if device_kind == "cuda":
            torch.cuda.set_device(local_rank)
        dist.init_process_group(backend=backend)
    return DistInfo(rank=rank, world_size=world, local_rank=local_rank)


def all_reduce_max(values: list[float], dist_info: DistInfo, device: torch.device) -> list[float]:
    """The element-wise maximum of ``values`` over the processes (``values`` itself in a single process)."""
    if not dist_info.enabled:
        return values
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return t.tolist()


def all_reduce_mean(values: list[float], dist_info: DistInfo, device: torch.device) -> list[float]:
    """The element-wise mean of ``values`` over the processes (``values`` itself in a single process)."""
    if not dist_info.enabled:
        return values
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return (t / dist_info.world_size).tolist()


def barrier(dist_info: DistInfo) -> None:
    """Wait for every process (nothing in a single process)."""
    if dist_info.enabled:
        import torch.distributed as dist

        dist.barrier()


def gather_objects(obj: Any, dist_info: DistInfo) -> list[Any]:
    """``obj`` of every process, by rank (``[obj]`` in a single process)."""
    if not dist_info.enabled:
        return [obj]
    import torch.distributed as dist

    out: list[Any] = [None] * dist_info.world_size
    dist.all_gather_object(out, obj)
    return out


def parameter_checksum(model: torch.nn.Module) -> str:
    """SHA-256 of every parameter (names, shapes and bytes), for comparing replicas bit for bit.

    Buffers (BatchNorm statistics) are left out: under DDP each process updates them with its own batch during
    the forward pass, and rank 0's are broadcast at the start of the next one (rank 0's are the ones saved).
    """
    h = hashlib.sha256()
    for name, t in sorted(model.named_parameters()):
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().to("cpu").contiguous().numpy().tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------------------------
# device and precision


def resolve_device(kind: str, dist_info: DistInfo) -> torch.device:
    """``auto`` → CUDA when available; under torchrun on CUDA the GPU of ``LOCAL_RANK``."""
    if kind == "auto":
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    if kind == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError("--device cuda was requested but torch sees no CUDA device")
        return torch.device("cuda", dist_info.local_rank if dist_info.enabled else torch.cuda.current_device())
    return torch.device("cpu")


def resolve_amp(amp: str, device: torch.device) -> tuple[torch.dtype | None, bool]:
    """(autocast dtype or None, whether a loss scaler is needed) for ``--amp``.

    ``auto``: bf16 on CUDA (fp16 + loss scaling where bf16 is unsupported); on the CPU bf16 when the CPU has native
    bf16 instructions (AMX-BF16 / AVX512-BF16, :func:`videomvs.cpu.bf16_supported`, the one capability probe),
    else off."""
    if amp == "off":
        return None, False
    if amp == "auto" and device.type != "cuda":
        from videomvs import cpu

        return (torch.bfloat16, False) if cpu.bf16_supported() else (None, False)
    if amp == "auto":
        return (torch.bfloat16, False) if torch.cuda.is_bf16_supported() else (torch.float16, True)
    if amp == "bf16":
        return torch.bfloat16, False
    return torch.float16, device.type == "cuda"


def describe_amp(amp: str, amp_dtype: torch.dtype | None, device: torch.device) -> str:
    """How the run's precision was chosen, for the log (:func:`videomvs.cpu.amp_text`)."""
    from videomvs import cpu

    chosen = {torch.bfloat16: "bf16", torch.float16: "fp16"}.get(amp_dtype, "off") if amp_dtype is not None else "off"
    return cpu.amp_text(amp, chosen, device.type)
