"""``videomvs adapt SCENE --weights W --out ADAPTED.safetensors``: self-supervised fine-tuning on one scene.

The network is fine-tuned on the scene's own keyframes and measurement frames (chosen as the online buffer chooses
them) with losses that need no depth: photometric reprojection of the measurement frames into each keyframe with the
predicted depth and the known poses, and edge-aware smoothness (:mod:`videomvs.adapt`, :mod:`videomvs.train.selfsup`,
``docs/adaptation.md``). The scene's ``depth/`` folder is never opened. Then ``videomvs predict SCENE --weights
ADAPTED.safetensors``.

A guard that needs no ground truth holds out blocks of keyframes, scores them at step 0 (the base weights) and every
--guard-every steps, and keeps the best weights it saw (:mod:`videomvs.adapt_guard`): when the adapted weights do
not beat the base ones on the held-out keyframes, the base weights are written, and one line and the provenance say
so (``--force`` keeps the last weights). The steps scale with the scene (--steps-per-window, --time-budget,
--short-budget), and scenes below the floor (--min-keyframes) are not adapted.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from videomvs.errors import ConfigError


@dataclass
class AdaptConfig:
    """Adapt weights to SCENE from its images and poses alone (self-supervised; the ground truth is never read).

    Writes ADAPTED.safetensors (atomically), whose provenance records the base weights (path and SHA-256), the scene,
    the settings and loss weights, the steps, the loss before and after, the guard's checks and decision, the wall
    time and the date. When the guard finds no weights better than the base ones on its held-out keyframes (or the
    scene is below the floor), the file holds the base weights and says so. Run it at the
    network's input size stored in the weights; then `videomvs predict SCENE --weights ADAPTED.safetensors`.
    """

    scene: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="SCENE")]]
    """Scene folder (images/, poses.txt, K.txt; a depth/ folder is ignored)."""
    out: Path
    """Output .safetensors file (the adapted weights)."""
    weights: Path | None = None
    """Weights to start from (.safetensors). Default: the bundled weights of --network."""
    network: Literal["fusion", "pair"] | None = None
    """Network; default: the one stored in --weights, else fusion."""
    steps: int = 480
    """Adam steps at most (one window of --subsequence consecutive keyframes each); --steps-per-window and
    --time-budget may give fewer. On the 373-frame HoloLens scene, 2 threads: all 480 fit in 5 minutes on a 2-core AMX Xeon (bf16, 294
    s); on a 2-core AVX2-only AMD EPYC (float32 channels-last, 0.73 s per step) the budget stops them at about 390
    (docs/adaptation.md)."""
    time_budget: float | None = 290.0
    """Wall-clock budget of the run in seconds (frames loaded, losses measured and steps): the steps stop when the
    next one and the final loss measurement would not fit, whatever the CPU; the log and the provenance say so.
    Pass a large value for exactly --steps steps."""
    steps_per_window: float = 16.0
    """Steps per training window (0 = always --steps): short scenes get fewer steps."""
    short_budget: float | None = 45.0
    """Time budget in seconds of scenes with at most 25 keyframes (instead of --time-budget)."""
    min_keyframes: int = 10
    """The floor: scenes with fewer keyframes are not adapted (the base weights are written, with the reason)."""
    guard: bool = True
    """Hold out keyframes and keep the best weights seen on them, the base weights included (--no-guard: the
    last weights, unchecked)."""
    guard_every: int = 10
    """Steps between the guard's checks of the held-out keyframes."""
    guard_max_scale: float | None = None
    """Largest |log median(D / D_base)| of the held-out keyframes' predictions for weights to be kept (e.g. 0.2);
    default: no bound."""
    guard_max_change: float | None = None
    """Largest mean per-pixel |D - D_base| / D_base of the held-out keyframes' predictions for weights to be kept;
    default: no bound."""
    force: bool = False
    """Write the last weights even when the guard judged earlier ones, or the base weights, better."""
    lr: float = 5e-5
    """Adam learning rate (after a 10-step linear warm-up)."""
    params: Literal["all", "decoder-cell", "norm"] = "all"
    """Which parameters learn: all; decoder-cell (decoder and recurrent cell); norm (BatchNorm statistics
    re-estimated on the scene, then the BatchNorm scales and shifts)."""
    subsequence: int = 4
    """Consecutive keyframes per window (the fusion network carries its state through them)."""
    measurement_frames: int = 2
    """Measurement frames per keyframe, as predict --measurement-frames."""
    smoothness: float = 1e-3
    """Weight of the edge-aware smoothness of the inverse depth."""
    consistency: float = 0.0
    """Weight of the multi-view consistency of consecutive keyframes' predicted depths (0 = off)."""
    scales: int = 1
    """Decoder output scales used by the photometric loss (1 = full resolution only, 5 = all)."""
    amp: Literal["auto", "off", "bf16"] = "auto"
    """The precision of the steps (what --dtype is for predict): auto = bf16 autocast where the CPU has native bf16
    (AMX-BF16 / AVX512-BF16) and on CUDA, float32 channels-last elsewhere (AVX2-only CPUs); the choice is printed.
    bf16 on a CPU without native bf16 is emulated and several times slower."""
    size: str | None = None
    """Network input WIDTHxHEIGHT; default: the size stored in the weights (as predict)."""
    crop: bool = False
    """Centre-crop images to the network aspect ratio (as predict --crop)."""
    max_frames: int | None = None
    """Only use the first N frames of the scene."""
    seed: int = 0
    """Seed of the window order."""
    device: Literal["cpu", "cuda"] = "cpu"
    """Where the network runs."""
    threads: int | None = None
    """CPU threads for torch (default: torch's choice)."""
    progress: bool = True
    """Show a progress bar."""
    overwrite: bool = False
    """Replace --out if it exists and was not written by videomvs adapt."""


def _is_adapted_weights(path: Path) -> bool:
    from videomvs.errors import WeightsError
    from videomvs.weights import read_metadata

    try:
        return "adaptation" in read_metadata(path)["provenance"]
    except WeightsError:
        return False


def settings_from(cfg: AdaptConfig, loss):
    """The :class:`videomvs.adapt.AdaptSettings` of the command's options (``loss``: its loss weights)."""
    from videomvs.adapt import AdaptSettings

    return AdaptSettings(steps=cfg.steps, lr=cfg.lr, params=cfg.params, subsequence=cfg.subsequence,
                         measurement_frames=cfg.measurement_frames, loss=loss, amp=cfg.amp, seed=cfg.seed,
                         time_budget=cfg.time_budget, steps_per_window=cfg.steps_per_window,
                         short_budget=cfg.short_budget, min_keyframes=cfg.min_keyframes, guard=cfg.guard,
                         guard_every=cfg.guard_every, guard_max_scale=cfg.guard_max_scale,
                         guard_max_change=cfg.guard_max_change, force=cfg.force)


def run(cfg: AdaptConfig) -> int:
    import torch

    from videomvs.adapt import adapt_model, adapted_provenance, load_scene_without_depth
    from videomvs.config_utils import parse_network_size as parse_size
    from videomvs.outputs import output_file, refuse_overlap
    from videomvs.train.selfsup import SelfSupWeights
    from videomvs.weights import default_input_size, describe_weights, load_weights, resolve_weights, save_weights

    # everything that can be checked without reading anything
    if cfg.out.suffix != ".safetensors":
        raise ConfigError(f"--out must end in .safetensors, got {cfg.out}")
    if cfg.steps < 1 or cfg.subsequence < 1 or cfg.measurement_frames < 1:
        raise ConfigError("--steps, --subsequence and --measurement-frames must be at least 1")
    if not cfg.lr > 0:
        raise ConfigError(f"--lr must be positive, got {cfg.lr}")
    for flag, value in (("--time-budget", cfg.time_budget), ("--short-budget", cfg.short_budget)):
        if value is not None and not value > 0:
            raise ConfigError(f"{flag} must be a positive number of seconds, got {value}")
    if cfg.steps_per_window < 0 or cfg.min_keyframes < 1 or cfg.guard_every < 1:
        raise ConfigError("--steps-per-window must be >= 0, --min-keyframes and --guard-every at least 1")
    if not all(b > 0 for b in (cfg.guard_max_scale, cfg.guard_max_change) if b is not None):
        raise ConfigError("--guard-max-scale and --guard-max-change must be positive")
    if cfg.max_frames is not None and cfg.max_frames < 2:
        raise ConfigError(f"--max-frames must be at least 2, got {cfg.max_frames}")
    try:
        loss = SelfSupWeights(smoothness=cfg.smoothness, consistency=cfg.consistency, scales=cfg.scales)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if cfg.size is not None:
        parse_size(cfg.size)
    refuse_overlap(cfg.out, scene=cfg.scene, inputs=[cfg.weights])
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was requested but torch sees no CUDA device")

    with output_file(cfg.out, command="adapt", overwrite=cfg.overwrite, is_ours=_is_adapted_weights) as tmp:
        scene = load_scene_without_depth(cfg.scene, max_frames=cfg.max_frames)
        weights_path, _, meta = resolve_weights(cfg.weights, cfg.network)
        size = parse_size(cfg.size or default_input_size(meta))
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        model = load_weights(weights_path, device=cfg.device)
        print(f"weights: {describe_weights(weights_path, meta)}")
        report = adapt_model(model, scene, settings_from(cfg, loss), network_size=size, crop=cfg.crop,
                             progress=cfg.progress, log=print)
        provenance = adapted_provenance(weights_path, meta, cfg.scene, settings_from(cfg, loss), report, size)
        save_weights(model, tmp, provenance=provenance)
    what = {"base": "the base weights (the guard fired)", "refused": "the base weights (not adapted)"}
    losses = ("" if report.outcome == "refused" else
              f"; self-supervised loss {report.loss_before:.4f} -> {report.loss_after:.4f}")
    print(f"wrote {cfg.out}: {what.get(report.outcome, 'adapted weights')} ({report.steps} steps in "
          f"{report.seconds:.0f} s{losses}); predict with: videomvs predict {cfg.scene} --weights {cfg.out} --out DIR")
    return 0
