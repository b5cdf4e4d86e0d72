"""``videomvs bench``: time the online step per stage on synthetic input."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from videomvs.errors import ConfigError

STAGES = ("features", "cost_volume", "encoder", "state_warp_cell", "decoder")


@dataclass
class BenchConfig:
    """Time OnlineDepthPredictor.step on a synthetic stream in which every frame is a keyframe.

    After warm-up, reports the median per stage (features, cost volume, encoder, state warp + cell, decoder) and end
    to end over the measured keyframes, and the peak memory (process RSS; CUDA: peak allocated).
    """

    network: Literal["fusion", "pair"] = "fusion"
    """Network to time."""
    size: str = "320x256"
    """Network input WIDTHxHEIGHT (the paper's test size by default)."""
    measurement_frames: int = 2
    """Measurement frames per keyframe."""
    device: Literal["cpu", "cuda"] = "cpu"
    """Where to run."""
    dtype: Literal["float32", "float64"] = "float32"
    """Network precision."""
    weights: Path | None = None
    """Weights to load (default: the paper architecture with random weights; speed does not depend on values)."""
    keyframes: int = 20
    """Measured keyframes (≥ 20 for a stable median)."""
    warmup: int = 3
    """Keyframes run before measuring."""
    threads: int | None = None
    """CPU threads for torch (default: torch's choice)."""
    json: bool = False
    """Print one JSON object (ms_per_keyframe, peak_rss_mb, per-stage medians) instead of a table."""


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def run(cfg: BenchConfig) -> int:
    import numpy as np
    import torch

    from videomvs.commands.predict import parse_size
    from videomvs.models import build_network
    from videomvs.online import OnlineDepthPredictor, StageTimes
    from videomvs.weights import load_weights

    if cfg.keyframes < 1 or cfg.warmup < 0:
        raise ConfigError("--keyframes must be ≥ 1 and --warmup ≥ 0")
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was requested but torch sees no CUDA device")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    width, height = parse_size(cfg.size)
    dtype = torch.float64 if cfg.dtype == "float64" else torch.float32
    if cfg.weights is not None:
        model = load_weights(cfg.weights, network=cfg.network, device=cfg.device, dtype=dtype)
    else:
        torch.manual_seed(0)
        model = build_network(cfg.network).to(cfg.device, dtype).eval()
    K = np.array([[0.9 * width, 0, width / 2 - 0.5], [0, 0.9 * width, height / 2 - 0.5], [0, 0, 1]])
    timer = StageTimes()
    predictor = OnlineDepthPredictor(model, K, (width, height), network_size=(width, height),
                                     n_measurement=cfg.measurement_frames, device=cfg.device, dtype=dtype, timer=timer)
    rng = np.random.default_rng(0)
    total = cfg.warmup + cfg.keyframes + cfg.measurement_frames
    end_to_end: list[float] = []
    if cfg.device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    for i in range(total):
        image = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
        pose = np.eye(4)
        pose[:3, 3] = [0.12 * i, 0.02 * np.sin(i), 0.0]  # every frame ≥ 0.1 from the last: always a keyframe
        if i == cfg.warmup + cfg.measurement_frames:
            timer.totals.clear()
        start = time.perf_counter()
        pred = predictor.step(image, pose, index=i)
        if cfg.device == "cuda":
            torch.cuda.synchronize()
        if pred is not None and i >= cfg.warmup + cfg.measurement_frames:
            end_to_end.append(time.perf_counter() - start)
    medians = {stage: 1000.0 * float(np.median(timer.totals[stage])) for stage in STAGES if stage in timer.totals}
    result = {
        "network": cfg.network,
        "size": [width, height],
        "device": cfg.device,
        "dtype": cfg.dtype,
        "threads": torch.get_num_threads(),
        "measurement_frames": cfg.measurement_frames,
        "keyframes": len(end_to_end),
        "ms_per_keyframe": 1000.0 * float(np.median(end_to_end)),
        "stages_ms": medians,
        "peak_rss_mb": _peak_rss_mb(),
    }
    if cfg.device == "cuda":
        result["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    if cfg.json:
        print(json.dumps(result))
        return 0
    print(f"{cfg.network}net {width}x{height} on {cfg.device} ({cfg.dtype}, {result['threads']} threads), "
          f"{cfg.measurement_frames} measurement frames, median over {len(end_to_end)} keyframes:")
    for stage, ms in medians.items():
        print(f"  {stage:<16} {ms:8.1f} ms")
    print(f"  {'end to end':<16} {result['ms_per_keyframe']:8.1f} ms")
    print(f"  peak RSS {result['peak_rss_mb']:.0f} MB" +
          (f", peak CUDA {result['peak_cuda_mb']:.0f} MB" if "peak_cuda_mb" in result else ""))
    return 0
