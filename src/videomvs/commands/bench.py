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
    to end over the measured keyframes, and the peak memory (process RSS; CUDA: peak allocated). Without --dtype it
    times float32 and bfloat16 side by side (peak RSS is then the process's, both models included).
    """

    network: Literal["fusion", "pair"] = "fusion"
    """Network to time."""
    size: str | None = None
    """Network input WIDTHxHEIGHT. Default: with --weights the input size stored in the weights' provenance (as
    `videomvs predict`), else 320x256 (the paper's test size)."""
    measurement_frames: int = 2
    """Measurement frames per keyframe."""
    device: Literal["cpu", "cuda"] = "cpu"
    """Where to run."""
    dtype: Literal["float32", "float64", "bfloat16"] | None = None
    """Network precision. Default: float32 and bfloat16 side by side, run interleaved keyframe by keyframe so that
    both see the same machine load (with --json: float32)."""
    weights: Path | None = None
    """Weights to load (default: the paper architecture with random weights; speed does not depend on values)."""
    keyframes: int = 20
    """Measured keyframes (≥ 20 for a stable median)."""
    warmup: int = 3
    """Keyframes run before measuring."""
    threads: int | None = None
    """CPU threads for torch (default: torch's choice, one per core). The OpenMP wait policy is chosen at start:
    passive (waiting threads sleep) when other processes are busy on the cores, else spinning (faster when idle);
    OMP_WAIT_POLICY in the environment overrides it (docs/speed.md)."""
    json: bool = False
    """Print one JSON object (ms_per_keyframe, peak_rss_mb, per-stage medians) instead of a table."""


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _stream(width: int, height: int, total: int):
    """Random images on a straight track: every frame is ≥ 0.1 from the last, so always a keyframe."""
    import numpy as np

    rng = np.random.default_rng(0)
    for i in range(total):
        pose = np.eye(4)
        pose[:3, 3] = [0.12 * i, 0.02 * np.sin(i), 0.0]
        yield i, rng.integers(0, 256, (height, width, 3), dtype=np.uint8), pose


def run(cfg: BenchConfig) -> int:
    import numpy as np
    import torch

    from videomvs.commands.predict import parse_size
    from videomvs.models import build_network
    from videomvs.models.inference import full_dtype, torch_dtype
    from videomvs.online import OnlineDepthPredictor, StageTimes
    from videomvs.weights import default_input_size, load_weights, resolve_weights

    if cfg.keyframes < 1 or cfg.warmup < 0:
        raise ConfigError("--keyframes must be ≥ 1 and --warmup ≥ 0")
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was requested but torch sees no CUDA device")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    meta = resolve_weights(cfg.weights, cfg.network)[2] if cfg.weights is not None else {}
    width, height = parse_size(cfg.size or default_input_size(meta))  # the weights' size, as `videomvs predict`
    names = [cfg.dtype] if cfg.dtype is not None else (["float32"] if cfg.json else ["float32", "bfloat16"])
    if cfg.weights is not None:
        # float32 for float32/bfloat16 (bf16 is prepared from float32 weights), float64 for --dtype float64
        base = load_weights(cfg.weights, network=cfg.network, device=cfg.device,
                            dtype=full_dtype(torch_dtype(names[0])))
    else:
        torch.manual_seed(0)
        base = build_network(cfg.network).to(cfg.device).eval()
    K = np.array([[0.9 * width, 0, width / 2 - 0.5], [0, 0.9 * width, height / 2 - 0.5], [0, 0, 1]])
    timers = {name: StageTimes() for name in names}
    predictors = {
        name: OnlineDepthPredictor(base, K, (width, height), network_size=(width, height),
                                   n_measurement=cfg.measurement_frames, device=cfg.device, dtype=torch_dtype(name),
                                   timer=timers[name])
        for name in names
    }
    end_to_end: dict[str, list[float]] = {name: [] for name in names}
    first_measured = cfg.warmup + cfg.measurement_frames
    if cfg.device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    for i, image, pose in _stream(width, height, first_measured + cfg.keyframes):
        for name in names:
            if i == first_measured:
                timers[name].totals.clear()
            start = time.perf_counter()
            pred = predictors[name].step(image, pose, index=i)
            if cfg.device == "cuda":
                torch.cuda.synchronize()
            if pred is not None and i >= first_measured:
                end_to_end[name].append(time.perf_counter() - start)
    results = {name: _result(cfg, name, width, height, timers[name], end_to_end[name]) for name in names}
    if cfg.json:
        print(json.dumps(results[names[0]]))
        return 0
    _print_table(cfg, width, height, results)
    return 0


def _result(cfg: BenchConfig, dtype: str, width: int, height: int, timer, end_to_end: list[float]) -> dict:
    import numpy as np
    import torch

    result = {
        "network": cfg.network,
        "size": [width, height],
        "device": cfg.device,
        "dtype": dtype,
        "threads": torch.get_num_threads(),
        "measurement_frames": cfg.measurement_frames,
        "keyframes": len(end_to_end),
        "ms_per_keyframe": 1000.0 * float(np.median(end_to_end)),
        "stages_ms": {stage: 1000.0 * float(np.median(timer.totals[stage])) for stage in STAGES
                      if stage in timer.totals},
        "peak_rss_mb": _peak_rss_mb(),
    }
    if cfg.device == "cuda":
        result["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return result


def _print_table(cfg: BenchConfig, width: int, height: int, results: dict[str, dict]) -> None:
    first = next(iter(results.values()))
    names = list(results)
    print(f"{cfg.network}net {width}x{height} on {cfg.device} ({first['threads']} threads), "
          f"{cfg.measurement_frames} measurement frames, median over {first['keyframes']} keyframes (ms):")
    print(f"  {'stage':<16}" + "".join(f"{name:>10}" for name in names))
    for stage in first["stages_ms"]:
        print(f"  {stage:<16}" + "".join(f"{results[n]['stages_ms'].get(stage, float('nan')):10.1f}" for n in names))
    print(f"  {'end to end':<16}" + "".join(f"{results[n]['ms_per_keyframe']:10.1f}" for n in names))
    print(f"  peak RSS {first['peak_rss_mb']:.0f} MB" +
          (f", peak CUDA {first['peak_cuda_mb']:.0f} MB" if "peak_cuda_mb" in first else ""))
