"""A training run's folder: its saved configuration (``RUN/config.json``, what ``--resume`` continues) and its
log (``RUN/metrics.jsonl``, TensorBoard scalars and preview images) for :mod:`videomvs.train.loop`."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from videomvs.errors import ConfigError, MissingDependencyError
from videomvs.io_utils import write_json_atomic, write_text_atomic
from videomvs.train import checkpoint as ckpt_io
from videomvs.train.config import (
    RESUME_MUTABLE,
    FusionTrainConfig,
    PairTrainConfig,
    config_differences,
    config_from_dict,
    config_to_dict,
)
from videomvs.train.data import denormalize_image
from videomvs.train.distributed import DistInfo
from videomvs.train.stages import Stage

AnyTrainConfig = PairTrainConfig | FusionTrainConfig

# ---------------------------------------------------------------------------------------------------------------
# configuration in the run folder


def saved_run_config(run: Path) -> dict[str, Any] | None:
    """The parsed ``RUN/config.json`` of a training run, or None when the run has none.

    Raises:
        ConfigError: the file is not valid JSON.
    """
    path = run / "config.json"
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc})") from None


def resolve_run_config(cfg: AnyTrainConfig) -> tuple[AnyTrainConfig, bool]:
    """The configuration to run and whether this continues an existing run.

    Without ``--resume`` the run folder must not hold a run. With it the saved configuration is used; options of
    :data:`RESUME_MUTABLE` given on the command line replace the saved ones, any other difference from the saved
    configuration is a :class:`ConfigError`.
    """
    run = Path(cfg.out)
    saved = saved_run_config(run)
    if not cfg.resume:
        if saved is not None or ckpt_io.list_checkpoints(run):
            raise ConfigError(f"{run} already holds a training run; pass --resume to continue it, or another --out")
        return cfg, False
    if saved is None:
        raise ConfigError(f"--resume: {run / 'config.json'} not found (no run to continue in {run})")
    if saved.get("network") != cfg.network:
        raise ConfigError(f"--resume: {run} holds a {saved.get('network')} training run, not {cfg.network}")
    saved_cfg = config_from_dict(type(cfg), saved["config"], str(run / "config.json"))
    defaults = type(cfg)(out=cfg.out)
    given = {name for name, _, _ in config_differences(defaults, cfg)}  # options set on the command line
    problems = []
    merged = config_to_dict(saved_cfg)
    for name, saved_value, new_value in config_differences(saved_cfg, cfg):
        if name in ("out", "resume"):
            continue
        if name not in given:
            continue  # not given: keep the saved value
        if name in RESUME_MUTABLE:
            node = merged
            *parents, leaf = name.split(".")
            for p in parents:
                node = node[p]
            node[leaf] = new_value
        else:
            problems.append(f"--{name.replace('_', '-')} (saved {saved_value!r}, given {new_value!r})")
    if problems:
        raise ConfigError(
            f"--resume continues {run} with its saved configuration; these options differ: {'; '.join(problems)}"
        )
    merged["resume"] = True
    merged["out"] = str(cfg.out)
    merged["stop_after"] = cfg.stop_after  # a limit of this invocation only, never inherited
    return config_from_dict(type(cfg), merged, "resumed configuration"), True


def write_run_config(cfg: AnyTrainConfig, stages: list[Stage], dist_info: DistInfo) -> None:
    """``RUN/config.json``: the configuration, the resolved architecture, image size and stages."""
    from videomvs import __version__

    payload = {
        "network": cfg.network,
        "config": config_to_dict(dataclasses.replace(cfg, resume=False, stop_after=None)),
        "resolved": {
            "arch": cfg.arch_config().to_dict(),
            "image_size": list(cfg.image_size()),
            "stages": [dataclasses.asdict(s) for s in stages],
            "world_size": dist_info.world_size,
            "global_batch_size": cfg.batch_size * dist_info.world_size,
            "videomvs_version": __version__,
            "torch_version": torch.__version__,
        },
    }
    write_json_atomic(Path(cfg.out) / "config.json", payload)


# ---------------------------------------------------------------------------------------------------------------
# logging


class RunLog:
    """TensorBoard writer and ``metrics.jsonl`` of the main process (no-ops elsewhere)."""

    def __init__(self, run: Path, *, enabled: bool, tensorboard: bool, purge_step: int | None) -> None:
        self.enabled = enabled
        self.path = run / "metrics.jsonl"
        self.writer = None
        if not enabled:
            return
        if purge_step is not None and self.path.is_file():  # drop what was logged after the checkpoint
            kept = []
            for line in self.path.read_text(encoding="utf-8").splitlines():
                try:
                    if json.loads(line).get("step", 0) <= purge_step:
                        kept.append(line)
                except json.JSONDecodeError:  # a line cut short when the process was killed
                    continue
            write_text_atomic(self.path, "".join(line + "\n" for line in kept))
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as exc:
                raise MissingDependencyError(
                    f"TensorBoard logging needs the tensorboard package ({exc}); install it with "
                    "pip install 'videomvs[train]' (or pip install tensorboard), or pass --no-tensorboard"
                ) from None
            self.writer = SummaryWriter(str(run / "tb"), purge_step=purge_step)

    def scalars(self, step: int, values: dict[str, float], record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        if self.writer is not None:
            for tag, v in values.items():
                if v is not None and math.isfinite(v):
                    self.writer.add_scalar(tag, v, step)
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps({"step": step, **record}) + "\n")

    def image(self, tag: str, image_hw3: np.ndarray, step: int) -> None:
        if self.enabled and self.writer is not None:
            self.writer.add_image(tag, image_hw3, step, dataformats="HWC")

    def close(self) -> None:
        if self.writer is not None:
            self.writer.flush()
            self.writer.close()


def preview_image(image_3hw: torch.Tensor, gt_1hw: torch.Tensor, pred_1hw: torch.Tensor) -> np.ndarray:
    """Input | ground truth | prediction, side by side, depth colour-mapped over the ground truth's range."""
    rgb = denormalize_image(image_3hw)
    gt = gt_1hw[0].detach().float().cpu().numpy()
    pred = pred_1hw[0].detach().float().cpu().numpy()
    valid = gt[gt > 0]
    lo, hi = (float(valid.min()), float(valid.max())) if valid.size else (0.25, 5.0)
    hi = max(hi, lo + 1e-3)
    try:
        from videomvs.viz.colormap import colorize_depth

        gt_rgb, pred_rgb = colorize_depth(gt, lo, hi), colorize_depth(pred, lo, hi)
    except ImportError:  # matplotlib missing: grey levels
        def grey(d: np.ndarray) -> np.ndarray:
            g = np.clip((d - lo) / (hi - lo), 0, 1) * 255
            return np.repeat(np.where(d > 0, g, 0).astype(np.uint8)[..., None], 3, axis=2)

        gt_rgb, pred_rgb = grey(gt), grey(pred)
    return np.concatenate([rgb, gt_rgb, pred_rgb], axis=1)
