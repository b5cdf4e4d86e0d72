"""``videomvs bench``: time the online step per stage on synthetic input."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal, NamedTuple

from videomvs.errors import ConfigError

if TYPE_CHECKING:
    import contextlib

STAGES = ("features", "cost_volume", "encoder", "cost_grids", "cost_volume_encoder", "state_warp_cell", "decoder")
"""Stages of the torch backend and of the onnxruntime backend with the host's cost volume (features, cost_volume,
encoder, …), and of the onnxruntime backend with the cost volume in the graph (cost_grids: the host's plane-sweep
grids; cost_volume_encoder: the graph of both), in table order."""


class Column(NamedTuple):
    """One timed column: its ``label``, ``backend`` (torch / onnxruntime), ``dtype`` and, for onnxruntime, the
    cost-volume ``layout`` (host / graph; None for torch)."""

    label: str
    backend: str
    dtype: str
    layout: str | None = None


def ort_column(layout: str, dtype: str) -> Column:
    """The onnxruntime column of a cost-volume layout and graph precision, labelled ``ort LAYOUT DTYPE``."""
    return Column(f"ort {layout} {dtype}", "onnxruntime", dtype, layout)


@dataclass
class BenchConfig:
    """Time OnlineDepthPredictor.step on a synthetic stream in which every frame is a keyframe.

    After warm-up, reports the median per stage (features, cost volume, encoder, state warp + cell, decoder) and end
    to end over the measured keyframes, and the peak memory (process RSS; CUDA: peak allocated). Without --dtype it
    times float32 and bfloat16 side by side (peak RSS is then the process's, both models included). With --backend
    onnxruntime it times the ONNX graphs (float32 and float16, of the --cost-volume layouts, exported on the fly
    unless --onnx is given) beside the torch float32 step.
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
    dtype: Literal["auto", "float32", "float32-exact", "float64", "bfloat16", "float16"] | None = None
    """Network precision, as ``videomvs predict --dtype`` (auto: bfloat16 on CPUs with native bf16, float32
    elsewhere). Default: what auto picks, side by side with what it was chosen over — float32 and bfloat16 on CPUs
    with native bf16, float32-exact (the unprepared network) and float32 elsewhere — run interleaved keyframe by
    keyframe so that both see the same machine load (with --json: what auto picks). The CPU is named on the first
    line. With --backend onnxruntime: the graphs' precision, float32 or float16 (default: torch float32,
    onnxruntime float32 and float16 side by side)."""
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
    backend: Literal["torch", "onnxruntime"] = "torch"
    """torch (default), or onnxruntime: add columns for the ONNX graphs of the same network (docs/deployment.md)."""
    onnx: Path | None = None
    """With --backend onnxruntime: a `videomvs export-onnx` folder to time (its network, size, layout and weights)
    instead of graphs exported on the fly from --weights (or the random paper network) at --size."""
    cost_volume: Literal["host", "graph", "both"] | None = None
    """With --backend onnxruntime: the cost-volume layout of the graphs exported on the fly (`export-onnx
    --cost-volume`): host (default), graph, or both side by side. With --onnx: the folder's."""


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
    import contextlib
    import sys

    import numpy as np
    import torch

    from videomvs.config_utils import parse_network_size as parse_size
    from videomvs.models import build_network
    from videomvs.models.inference import full_dtype, resolve_precision, torch_dtype
    from videomvs.online import OnlineDepthPredictor, StageTimes
    from videomvs.weights import default_input_size, load_weights, resolve_weights

    if cfg.keyframes < 1 or cfg.warmup < 0:
        raise ConfigError("--keyframes must be ≥ 1 and --warmup ≥ 0")
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was requested but torch sees no CUDA device")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    meta = resolve_weights(cfg.weights, cfg.network)[2] if cfg.weights is not None else {}
    onnx_manifest = _onnx_manifest(cfg)
    if onnx_manifest is not None:
        meta = {"provenance": {"input_size": list(onnx_manifest.network_size)}}
    width, height = parse_size(cfg.size or default_input_size(meta))  # the weights' size, as `videomvs predict`
    columns = _columns(cfg, onnx_manifest)
    torch_columns = [c for c in columns if c.backend == "torch"]
    for column in torch_columns:
        warning = resolve_precision(column.dtype, cfg.device).warning
        if warning:
            print(warning, file=sys.stderr)
    base = None  # the torch network (also what graphs are exported from when --onnx is not given)
    if cfg.weights is not None and (torch_columns or onnx_manifest is None):
        # float32 for float32/bfloat16 (bf16 is prepared from float32 weights), float64 for --dtype float64
        base = load_weights(cfg.weights, network=cfg.network, device=cfg.device,
                            dtype=full_dtype(torch_dtype(torch_columns[0].dtype if torch_columns else "float32")))
    elif torch_columns or onnx_manifest is None:
        torch.manual_seed(0)
        base = build_network(cfg.network).to(cfg.device).eval()
    K = np.array([[0.9 * width, 0, width / 2 - 0.5], [0, 0.9 * width, height / 2 - 0.5], [0, 0, 1]])
    timers = {c.label: StageTimes() for c in columns}
    predictors = {
        c.label: OnlineDepthPredictor(base, K, (width, height), network_size=(width, height),
                                      n_measurement=cfg.measurement_frames, device=cfg.device,
                                      dtype=c.dtype, timer=timers[c.label])
        for c in torch_columns
    }
    with contextlib.ExitStack() as stack:
        for column in columns[len(torch_columns):]:
            network = _onnx_network(cfg, base, (width, height), column, stack)
            predictors[column.label] = OnlineDepthPredictor(network, K, (width, height), network_size=(width, height),
                                                            n_measurement=cfg.measurement_frames,
                                                            dtype="float32-exact", timer=timers[column.label])
        return _measure(cfg, columns, predictors, timers, width, height)


def _columns(cfg: BenchConfig, manifest) -> list[Column]:
    """The timed columns, torch ones first.

    Args:
        cfg: the options (--backend, --dtype, --cost-volume, --json, --weights).
        manifest: that of ``--onnx``, or None.

    Returns:
        torch precisions (labelled by dtype name), then onnxruntime ones (:func:`ort_column`) for every layout and
        dtype.

    Raises:
        ConfigError: options that do not go together (float16 on torch, onnxruntime on CUDA, a dtype onnxruntime
            does not run, --cost-volume without onnxruntime or other than the folder's, --json with two layouts).
    """
    if cfg.backend == "torch":
        if cfg.dtype == "float16":
            raise ConfigError("--dtype float16 is for --backend onnxruntime (the torch backend runs bfloat16)")
        if cfg.cost_volume is not None:
            raise ConfigError("--cost-volume is for --backend onnxruntime (the torch backend runs the fused kernel)")
        from videomvs.models.inference import resolve_precision

        auto = resolve_precision("auto", cfg.device).name
        if cfg.dtype is not None:
            dtypes = [resolve_precision(cfg.dtype, cfg.device).name]
        elif cfg.json:
            dtypes = [auto]
        else:
            dtypes = ["float32", "bfloat16"] if auto == "bfloat16" else ["float32-exact", "float32"]
        return [Column(dtype, "torch", dtype) for dtype in dtypes]
    if cfg.device != "cpu":
        raise ConfigError("--backend onnxruntime times onnxruntime's CPU provider: leave --device out")
    if cfg.dtype not in (None, "float32", "float16"):
        raise ConfigError(f"--backend onnxruntime runs float32 or float16 graphs, not --dtype {cfg.dtype}")
    if manifest is not None:  # its own weights: beside torch only when --weights names them (checked to match)
        torch_column = ([Column("float32", "torch", "float32")]
                        if cfg.weights is not None and cfg.dtype is None and not cfg.json else [])
        return torch_column + [ort_column(manifest.cost_volume, manifest.dtype)]
    layouts = {None: ["host"], "host": ["host"], "graph": ["graph"], "both": ["host", "graph"]}[cfg.cost_volume]
    if cfg.json:
        if len(layouts) > 1:
            raise ConfigError("--json prints one column: pass --cost-volume host or graph, not both")
        return [ort_column(layouts[0], cfg.dtype or "float32")]
    dtypes = [cfg.dtype] if cfg.dtype is not None else ["float32", "float16"]
    ort = [ort_column(layout, dtype) for layout in layouts for dtype in dtypes]
    return ([Column("float32", "torch", "float32")] if cfg.dtype is None else []) + ort


def _onnx_manifest(cfg: BenchConfig):
    """The manifest of ``--onnx`` (checked against --network, --size, --measurement-frames), or None."""
    if cfg.onnx is None:
        return None
    if cfg.backend != "onnxruntime":
        raise ConfigError("--onnx DIR is for --backend onnxruntime")
    from videomvs.config_utils import parse_network_size as parse_size
    from videomvs.deploy.manifest import read_manifest
    from videomvs.deploy.runtime import check_run_options

    manifest = read_manifest(cfg.onnx, verify_files=False)
    if manifest.network != cfg.network:
        raise ConfigError(f"the ONNX graphs in {cfg.onnx} are the {manifest.network} network, and bench times "
                          f"--network {cfg.network} (default fusion): pass --network {manifest.network}")
    check_run_options(manifest, cfg.onnx,
                      network_size=parse_size(cfg.size) if cfg.size else None,
                      measurement_frames=cfg.measurement_frames, weights=cfg.weights)
    if cfg.dtype is not None and cfg.dtype != manifest.dtype:
        raise ConfigError(f"the graphs in {cfg.onnx} are {manifest.dtype}, not --dtype {cfg.dtype}")
    if cfg.cost_volume is not None and cfg.cost_volume != manifest.cost_volume:
        raise ConfigError(f"the graphs in {cfg.onnx} have the cost volume {manifest.cost_volume!r} (export-onnx "
                          f"--cost-volume {manifest.cost_volume}), not --cost-volume {cfg.cost_volume}")
    return manifest


def _onnx_network(cfg: BenchConfig, base, size: tuple[int, int], column: Column, stack: contextlib.ExitStack):
    """An :class:`~videomvs.deploy.runtime.OnnxNetwork` of ``--onnx``, or of ``base`` exported into a temporary
    folder (removed when ``stack`` closes) at ``size`` in ``column``'s layout and dtype."""
    import tempfile

    from videomvs.deploy.runtime import OnnxNetwork

    if cfg.onnx is not None:
        return OnnxNetwork(cfg.onnx, threads=cfg.threads)
    from videomvs.deploy.export import export_onnx

    folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="videomvs-bench-onnx-")))
    source = str(cfg.weights) if cfg.weights is not None else "random weights (paper architecture)"
    frames = cfg.measurement_frames if column.layout == "graph" else None
    export_onnx(base, folder, network_size=size, weights={"file": source, "sha256": None, "provenance": {}},
                cost_volume=column.layout, measurement_frames=frames, dtype=column.dtype, compare=False)
    return OnnxNetwork(folder, threads=cfg.threads)


def _measure(cfg: BenchConfig, columns: list[Column], predictors: dict, timers: dict, width: int,
             height: int) -> int:
    """Run the synthetic stream through every predictor, interleaved keyframe by keyframe; print the results.

    Args:
        cfg: the options; columns: what is timed; predictors, timers: by column label; width, height: network size.

    Returns:
        0 (the exit status).
    """
    import torch

    names = [c.label for c in columns]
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
    results = {c.label: _result(cfg, c, width, height, timers[c.label], end_to_end[c.label]) for c in columns}
    if cfg.json:
        print(json.dumps(results[names[0]]))
        return 0
    _print_table(cfg, width, height, results)
    return 0


def _result(cfg: BenchConfig, column: Column, width: int, height: int, timer, end_to_end: list[float]) -> dict:
    """The JSON result of one column: medians of the stages and end to end (ms), peak memory, the settings."""
    import numpy as np
    import torch

    from videomvs import cpu

    result = {
        "network": cfg.network,
        "size": [width, height],
        "device": cfg.device,
        "backend": column.backend,
        "dtype": column.dtype,
        "threads": torch.get_num_threads(),
        "measurement_frames": cfg.measurement_frames,
        "keyframes": len(end_to_end),
        "ms_per_keyframe": 1000.0 * float(np.median(end_to_end)),
        "stages_ms": {stage: 1000.0 * float(np.median(timer.totals[stage])) for stage in STAGES
                      if stage in timer.totals},
        "peak_rss_mb": _peak_rss_mb(),
        "cpu": cpu.cpu_capabilities().describe(),
    }
    if column.layout is not None:
        result["cost_volume"] = column.layout
    if cfg.device == "cuda":
        result["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return result


def _print_table(cfg: BenchConfig, width: int, height: int, results: dict[str, dict]) -> None:
    """Print the stage medians and end to end of every column (``results``: label → :func:`_result`)."""
    from videomvs import cpu

    first = next(iter(results.values()))
    names = list(results)
    print(f"CPU: {cpu.cpu_capabilities().describe()}")
    print(f"{cfg.network}net {width}x{height} on {cfg.device} ({first['threads']} threads), "
          f"{cfg.measurement_frames} measurement frames, median over {first['keyframes']} keyframes (ms):")
    cell_width = max([12] + [len(name) + 2 for name in names])
    print(f"  {'stage':<20}" + "".join(f"{name:>{cell_width}}" for name in names))
    for stage in [st for st in STAGES if any(st in r["stages_ms"] for r in results.values())]:
        cells = [results[n]["stages_ms"].get(stage) for n in names]
        print(f"  {stage:<20}" + "".join(f"{'–':>{cell_width}}" if v is None else f"{v:{cell_width}.1f}"
                                         for v in cells))
    print(f"  {'end to end':<20}" + "".join(f"{results[n]['ms_per_keyframe']:{cell_width}.1f}" for n in names))
    print(f"  peak RSS {first['peak_rss_mb']:.0f} MB" +
          (f", peak CUDA {first['peak_cuda_mb']:.0f} MB" if "peak_cuda_mb" in first else ""))
