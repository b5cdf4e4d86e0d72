"""Training throughput on this machine: seconds per optimiser step, float32 (as it is and channels-last) vs the bf16
fast CPU path (bf16 autocast, channels-last model, fused cost volume), in one run, interleaved step by step so that
all see the same machine load; the CPU is named on the first line.

Each configuration runs the project's training objective (:mod:`videomvs.train.objectives`) + backward + Adam on
random images with a plausible pose pair / subsequence and constant-ish depth (throughput does not depend on the
values). Rows: small pair (batch 8, 128²), paper pair (batch 4, 256²), and one fusion subsequence step of each preset
(batch 1 × 8 frames at the preset's training size; the paper's official batch is 4 on a GPU).

    .venv/bin/python benchmarks/bench_train.py            # all rows, median of 5 steps after 2 warm-up steps
    .venv/bin/python benchmarks/bench_train.py --rows small-pair --steps 10 --variants fp32 fp32-cl
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from videomvs.models import build_network
from videomvs.models.presets import PRESETS
from videomvs.train.objectives import make_objective

ROWS = {
    "small-pair": ("small", "pair", 8, 2, 128),
    "paper-pair": ("paper", "pair", 4, 2, 256),
    "small-fusion": ("small", "fusion", 1, 8, 128),
    "paper-fusion": ("paper", "fusion", 1, 8, 256),
}
"""name → (preset, network, batch, frames per sample, square size)."""


def _batch(batch: int, frames: int, size: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    gen = torch.Generator().manual_seed(seed)
    images = torch.randn(batch, frames, 3, size, size, generator=gen)
    depths = 1.0 + 3.0 * torch.rand(batch, frames, 1, size, size, generator=gen)
    poses = torch.eye(4).repeat(batch, frames, 1, 1)
    poses[:, :, 0, 3] = 0.1 * torch.arange(frames, dtype=torch.float32)
    f = 0.9 * size
    K = torch.tensor([[f, 0, size / 2 - 0.5], [0, f, size / 2 - 0.5], [0, 0, 1]]).repeat(batch, 1, 1)
    return images, depths, poses, K


VARIANTS = {"fp32": (False, None), "fp32-cl": (True, None), "bf16": (True, torch.bfloat16)}
"""name → (channels-last model, autocast dtype): float32 as it is, float32 channels-last (what ``--amp off`` trains
with on the CPU), the bf16 fast path."""


def _setup(row: str, variant: str):
    preset, network, batch, frames, size = ROWS[row]
    channels_last, amp_dtype = VARIANTS[variant]
    torch.manual_seed(0)
    model = build_network(network, **PRESETS[preset]).train()
    if channels_last:
        model.to(memory_format=torch.channels_last)
    objective = make_objective(model, network, amp_dtype=amp_dtype)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    return objective, optimizer, _batch(batch, frames, size)


def _step(objective, optimizer, data) -> float:
    start = time.perf_counter()
    loss, _ = objective(*data)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", nargs="+", choices=list(ROWS), default=list(ROWS))
    parser.add_argument("--steps", type=int, default=5, help="measured steps per variant")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS),
                        help="what to time side by side (bf16 is emulated, and slow, on CPUs without native bf16)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from videomvs import cpu

    print(f"CPU: {cpu.cpu_capabilities().describe()}")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; median s/step over {args.steps} steps")
    print("| configuration | " + " | ".join(f"{n} s/step" for n in args.variants) + " |")
    print("|---|" + "---|" * len(args.variants))
    for row in args.rows:
        variants = {name: _setup(row, name) for name in args.variants}
        times: dict[str, list[float]] = {name: [] for name in variants}
        for i in range(args.warmup + args.steps):
            for name, (objective, optimizer, data) in variants.items():
                t = _step(objective, optimizer, data)
                if i >= args.warmup:
                    times[name].append(t)
        preset, network, batch, frames, size = ROWS[row]
        what = f"{preset} {network}, batch {batch}" + (f" × {frames} frames" if frames > 2 else " pairs") + f", {size}²"
        print(f"| {what} | " + " | ".join(f"{float(np.median(times[n])):.2f}" for n in args.variants) + " |",
              flush=True)
        del variants


if __name__ == "__main__":
    main()
