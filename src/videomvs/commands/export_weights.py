"""``videomvs export-weights RUN --out FILE [--fp16]``: a training run's weights as a project safetensors file.

The file's metadata records the network and the resolved architecture (so ``videomvs predict --weights FILE``
rebuilds the right network, whatever preset or ablation was trained) and, as provenance, the run, the checkpoint,
its step and stage, the preset and the validation results.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro


@dataclass
class ExportWeightsConfig:
    """Export the weights of a training run (its newest checkpoint by default) to a .safetensors file."""

    run: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="RUN")]]
    """Training run folder (or a checkpoint .pt file)."""
    out: Path
    """Output .safetensors file."""
    checkpoint: str = "last"
    """Which checkpoint of RUN: 'last' (newest numbered), 'best' (best validated, of the latest stage that has
    one), 'best:STAGE', or a path to a .pt file."""
    fp16: bool = False
    """Store floating-point tensors as float16 (half the size; predict loads them back as float32)."""
    overwrite: bool = False
    """Replace --out if it exists."""
    note: str | None = None
    """Free text stored as provenance 'note' (e.g. how far the run got and how good it is)."""
    recalibrate_bn: int = 0
    """Before exporting, re-estimate every BatchNorm's running statistics over N batches of the run's training
    data (its saved configuration; no gradient, weights unchanged). Needed for runs whose MnasNet started from
    random weights without --bn-recalibration-batches (videomvs.train.batchnorm). 0 = export as saved."""


BEST_ORDER: tuple[str, ...] = ("cell_finetune", "everything", "fpn_encoder", "cell_decoder", "all", "backbone_frozen")
"""Stages whose best_*.pt ``--checkpoint best`` looks for, latest stage first."""


def select_checkpoint(run: Path, which: str) -> Path:
    """The checkpoint file that ``--checkpoint`` names for ``run``."""
    from videomvs.train import checkpoint as ckpt_io

    if run.is_file():
        return run
    if not run.is_dir():
        raise ckpt_io.CheckpointError(f"training run not found: {run}")
    if which == "last":
        latest = ckpt_io.latest_checkpoint(run)
        if latest is None:
            raise ckpt_io.CheckpointError(f"{run}: no checkpoints/step_*.pt (is it a training run folder?)")
        return latest
    if which == "best" or which.startswith("best:"):
        stages = [which.split(":", 1)[1]] if ":" in which else list(BEST_ORDER)
        for stage in stages:
            path = ckpt_io.best_checkpoint_path(run, stage)
            if path.is_file():
                return path
        raise ckpt_io.CheckpointError(f"{run}: no best_*.pt checkpoint for {which!r} (was the run validated?)")
    path = Path(which)
    if not path.is_file():
        raise ckpt_io.CheckpointError(f"--checkpoint {which}: not 'last', 'best', 'best:STAGE' or an existing file")
    return path


def _inference_size(state: dict) -> list[int]:
    """Input (width, height) that ``videomvs predict`` uses by default for these weights
    (:func:`videomvs.models.presets.inference_size` of the training height)."""
    import json

    from videomvs.models.presets import TRAIN_SIZES, inference_size

    config = json.loads(state["config"]) if "config" in state else {}
    text = (config.get("data") or {}).get("image_size")
    if text:
        _, h = (int(v) for v in str(text).lower().split("x"))
    else:
        h = TRAIN_SIZES.get(str(state.get("preset", "")), (256, 256))[1]
    return list(inference_size(h))


def _recalibrate(model, state: dict, cfg: ExportWeightsConfig) -> int:
    """Re-estimate ``model``'s BatchNorm statistics over ``cfg.recalibrate_bn`` batches of its run's training data."""
    import dataclasses
    import json

    import torch

    from videomvs.train import checkpoint as ckpt_io
    from videomvs.train.config import FusionTrainConfig, PairTrainConfig, config_from_dict
    from videomvs.train.loop import build_datasets, recalibrate_bn
    from videomvs.train.runlog import saved_run_config
    from videomvs.train.objectives import make_objective

    if "config" in state:
        saved, where = json.loads(state["config"]), "the checkpoint"
    else:
        run = cfg.run if cfg.run.is_dir() else cfg.run.parent.parent
        run_config = saved_run_config(run)
        if run_config is None:
            raise ckpt_io.CheckpointError(f"--recalibrate-bn needs the run's training configuration: neither the "
                                          f"checkpoint nor {run / 'config.json'} has it")
        saved, where = run_config["config"], str(run / "config.json")
    kind = FusionTrainConfig if state["network"] == "fusion" else PairTrainConfig
    train_cfg = config_from_dict(kind, saved, where)
    train_cfg = dataclasses.replace(train_cfg, bn_recalibration_batches=cfg.recalibrate_bn, progress=False,
                                    data=dataclasses.replace(train_cfg.data, synthetic_val=0, val_split=None))
    train_ds, _, _ = build_datasets(train_cfg, progress=False)
    objective = make_objective(model, str(state["network"]))
    n = recalibrate_bn(objective, train_ds, train_cfg, torch.device("cpu"))
    model.eval()
    print(f"re-estimated the BatchNorm statistics over {n} training batches of {train_cfg.batch_size}")
    return n


def run(cfg: ExportWeightsConfig) -> int:
    import json

    import torch

    from videomvs.errors import ConfigError
    from videomvs.models import ArchConfig, build_network
    from videomvs.train import checkpoint as ckpt_io
    from videomvs.weights import load_state_dict_strict, save_weights

    if cfg.out.suffix != ".safetensors":
        raise ConfigError(f"--out must end in .safetensors, got {cfg.out}")
    if cfg.out.exists() and not cfg.overwrite:
        raise ConfigError(f"{cfg.out} exists; pass --overwrite to replace it")
    path = select_checkpoint(cfg.run, cfg.checkpoint)
    state = ckpt_io.load_checkpoint(path)
    try:
        arch = ArchConfig.from_dict(ckpt_io.checkpoint_arch(state))
    except (TypeError, ValueError) as exc:
        raise ckpt_io.CheckpointError(f"{path}: bad architecture in the checkpoint ({exc})") from None
    model = build_network(str(state["network"]), **arch.to_dict())
    load_state_dict_strict(model, state["model"], str(path))
    provenance = {
        "source": "trained with videomvs train",
        "run": str(cfg.run),
        "checkpoint": str(path),
        "step": int(state.get("step", -1)),
        "stage": str(state.get("stage_name", "")),
        "preset": str(state.get("preset", "")),
    }
    provenance["input_size"] = _inference_size(state)
    if cfg.note:
        provenance["note"] = cfg.note
    if "val" in state:
        provenance["validation"] = {k: float(v) for k, v in dict(state["val"]).items()}
    if "config" in state:
        provenance["config"] = json.loads(state["config"])
    if cfg.recalibrate_bn:
        provenance["bn_recalibration_batches"] = _recalibrate(model, state, cfg)
    save_weights(model, cfg.out, provenance=provenance, dtype=torch.float16 if cfg.fp16 else None)
    size = cfg.out.stat().st_size
    print(f"wrote {cfg.out} ({state['network']}net, step {provenance['step']}, {size / 1e6:.1f} MB) from {path}")
    return 0
