"""``videomvs evaluate-suite ROOT``: every scene under ROOT/DATASET/SCENE, paper-style tables (docs/evaluation.md)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro


@dataclass
class EvaluateSuiteConfig:
    """Predict and score every scene under ROOT/DATASET/SCENE; write tables shaped like the paper's Table 1.

    For every setting (each --keyframes selection × each --measurement-frames count) it writes
    OUT/SETTING/table1.{md,csv} (rows: abs, abs_rel, abs_inv, sq_rel, rmse, delta1..3, n_keyframes; columns: the
    datasets, plus "all" when there are several), OUT/SETTING/scenes.{md,csv}, OUT/SETTING/frames.csv and
    OUT/SETTING/abs_rel.png (per-keyframe abs-rel along each sequence), and over all settings OUT/study.{md,csv}
    (the paper's Tables 2 and 3). Dataset values are pooled over keyframes (each keyframe of the dataset weighs
    the same). Predictions are cached in OUT/cache per scene, keyed by the weights file's SHA-256 and the settings,
    so a rerun with the same settings reuses them. Official index files: ROOT/indices/keyframe+DATASET+SCENE+nmeas+N
    (DATASET and SCENE are the folder names), or a single SCENE/indices/keyframe+*+nmeas+N.
    """

    root: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="ROOT")]]
    """Suite root: ROOT/DATASET/SCENE/ (images/, depth/, poses.txt, K.txt), optional ROOT/indices/."""
    datasets: tuple[str, ...] = ()
    """Only these dataset folders, in this column order (default: all, sorted)."""
    network: Literal["fusion", "pair"] | None = None
    """Network; default: the one stored in --weights, else fusion."""
    weights: Path | None = None
    """Weights file (.safetensors). Default: the bundled weights of --network."""
    measurement_frames: tuple[int, ...] = (2,)
    """Measurement frames per keyframe; several values (e.g. 1 2 3) give one setting each (paper Table 2)."""
    keyframes: tuple[Literal["online", "indices", "every-10", "every-20"], ...] = ("online",)
    """Keyframe selection(s): online (the keyframe buffer), indices (official index files), every-10, every-20 (a
    keyframe every K frames, measured against the previous keyframes; paper Table 3). Several give one setting each."""
    out: Path = Path("evaluation")
    """Output folder (tables, plots, cache)."""
    cache: Path | None = None
    """Prediction cache folder (default: OUT/cache)."""
    max_frames: int | None = None
    """Only use the first N frames of every scene."""
    size: str | None = None
    """Network input WIDTHxHEIGHT (multiples of 32). Default: the input size stored in the weights' provenance
    (as `videomvs predict`), else 320x256."""
    crop: bool = False
    """Centre-crop images to the network aspect ratio before resizing."""
    device: Literal["cpu", "cuda"] = "cpu"
    """Where the networks run."""
    dtype: Literal["auto", "float32", "float32-exact", "float64", "bfloat16"] = "auto"
    """Network precision, as ``videomvs predict --dtype`` (auto: bfloat16 on CPUs with native bf16, float32
    elsewhere; the resolved precision is printed and is part of the prediction cache's key)."""
    min_depth: float = 0.5
    """Ignore ground truth nearer than this (metres), 0.5 as the official evaluation."""
    max_depth: Annotated[float | None, tyro.conf.arg(metavar="X")] = None
    """Ignore ground truth farther than this (metres); no limit by default."""
    score_at: Literal["network", "full"] = "network"
    """Score at the network resolution (ground truth nearest-resized, as the official evaluation and the paper) or
    at the full ground-truth resolution (prediction nearest-upsampled, as videomvs predict/evaluate)."""
    recompute: bool = False
    """Predict again even when cached predictions exist (they are replaced)."""
    threads: int | None = None
    """CPU threads for torch (default: torch's choice)."""
    progress: bool = True
    """Show progress bars."""


def run(cfg: EvaluateSuiteConfig) -> int:
    from videomvs.commands.predict import announce_precision
    from videomvs.config_utils import parse_network_size as parse_size
    from videomvs.errors import ConfigError
    from videomvs.models.inference import resolve_precision
    from videomvs.suite import Setting, SuiteOptions, run_suite
    from videomvs.weights import default_input_size, describe_weights, resolve_weights

    if cfg.size is not None:
        parse_size(cfg.size)
    if not cfg.measurement_frames:
        raise ConfigError("--measurement-frames needs at least one value")
    if not cfg.keyframes:
        raise ConfigError("--keyframes needs at least one value")
    if any(n < 1 for n in cfg.measurement_frames):
        raise ConfigError(f"--measurement-frames must be at least 1, got {list(cfg.measurement_frames)}")
    if cfg.max_frames is not None and cfg.max_frames < 2:
        raise ConfigError(f"--max-frames must be at least 2, got {cfg.max_frames}")
    if cfg.max_depth is not None and cfg.max_depth <= cfg.min_depth:
        raise ConfigError(f"--max-depth {cfg.max_depth} must be larger than --min-depth {cfg.min_depth}")
    if cfg.out.exists() and not cfg.out.is_dir():
        raise ConfigError(f"--out {cfg.out} exists and is not a folder")
    import torch

    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was requested but torch sees no CUDA device")
    settings = [Setting(k, n) for k in dict.fromkeys(cfg.keyframes) for n in dict.fromkeys(cfg.measurement_frames)]
    weights_path, network, meta = resolve_weights(cfg.weights, cfg.network)
    size = parse_size(cfg.size or default_input_size(meta))
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    print(f"weights: {describe_weights(weights_path, meta)}")
    precision = resolve_precision(cfg.dtype, cfg.device)
    announce_precision(precision)
    options = SuiteOptions(
        network_size=size, crop=cfg.crop, device=cfg.device, dtype=precision.name, max_frames=cfg.max_frames,
        min_depth=cfg.min_depth, max_depth=cfg.max_depth, score_at=cfg.score_at, recompute=cfg.recompute,
        progress=cfg.progress,
    )
    result = run_suite(cfg.root, cfg.out, weights_path=weights_path, network=network, settings=settings,
                       options=options, datasets=list(cfg.datasets) or None, cache_dir=cfg.cache, log=print)
    for setting in result.by_setting:
        print()
        print(result.files[f"{setting.label}/table1_md"].read_text(encoding="utf-8").rstrip())
    if len(result.by_setting) > 1:
        print()
        print(result.files["study_md"].read_text(encoding="utf-8").rstrip())
    print(f"\n{result.n_predicted} scene run(s) predicted, {result.n_cached} read from the cache; wrote {cfg.out}/"
          f"{{{','.join(s.label for s in result.by_setting)}}}/ and {cfg.out}/study.md")
    return 0
