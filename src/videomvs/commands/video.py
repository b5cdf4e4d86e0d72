"""``videomvs video PRED_DIR SCENE [--out FILE.mp4]``: an mp4 of input | prediction | ground truth | error."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

VIDEO_FILE = "video.mp4"

VIDEO_TAG = b"written by videomvs video\n"
"""Payload of the ISO-BMFF ``free`` box appended to every mp4 this command writes (players skip ``free`` boxes):
it marks the file as ours, so that a later run may replace it without --overwrite."""


@dataclass
class VideoConfig:
    """Write an H.264 mp4 with one strip per predicted keyframe: input | prediction | ground truth | |error|.

    All depth panels share one fixed colour range, written on their colour bars (by default 0 m to the 99th
    percentile of the predicted depth, rounded up to 0.5 m); the error panel maps 0 … --error-max metres.
    Without ground-truth depth the last two panels are blank.

    The file is written under a temporary name beside FILE.mp4 and renamed when complete. An existing file is
    replaced only if this command wrote it (or with --overwrite); FILE.mp4 may not lie in the scene's images/ or
    depth/; one run at a time per file (lock file .FILE.mp4.lock).
    """

    pred_dir: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="PRED_DIR")]]
    """Folder with predictions.npz (names, depth, K, world_T_cam), as written by videomvs predict."""
    scene: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="SCENE")]]
    """Scene folder (images/, poses.txt, K.txt; depth/ for the ground-truth panels)."""
    out: Annotated[Path | None, tyro.conf.arg(metavar="FILE.mp4")] = None
    """Output file (default: PRED_DIR/video.mp4)."""
    fps: float = 10.0
    """Frames per second."""
    depth_min: float = 0.0
    """Lower end of the depth colour map, metres."""
    depth_max: Annotated[float | None, tyro.conf.arg(metavar="M")] = None
    """Upper end of the depth colour map, metres (default: from the predictions, see above)."""
    error_max: float = 0.5
    """Upper end of the absolute-error colour map, metres."""
    cmap: str = "turbo"
    """matplotlib colour map of the depth panels."""
    error_cmap: str = "magma"
    """matplotlib colour map of the error panel."""
    max_frames: Annotated[int | None, tyro.conf.arg(metavar="N")] = None
    """Only the first N predicted keyframes."""
    overwrite: bool = False
    """Replace an existing FILE.mp4 that ``videomvs video`` did not write (without it such a file is refused)."""
    progress: bool = True
    """Show a progress bar (--no-progress for logs)."""


def default_depth_max(depth_phw: np.ndarray) -> float:
    """99th percentile of the valid (> 0, finite) depth values rounded up to a multiple of 0.5 m (at least
    0.5 m); 5 m when there is no valid value."""
    d = np.asarray(depth_phw, dtype=np.float64)
    step = max(1, d.size // 2_000_000)
    flat = d.reshape(-1)[::step]
    flat = flat[np.isfinite(flat) & (flat > 0)]
    if flat.size == 0:
        return 5.0
    return max(0.5, math.ceil(float(np.percentile(flat, 99)) / 0.5) * 0.5)


def _free_box(payload: bytes) -> bytes:
    import struct

    return struct.pack(">I", 8 + len(payload)) + b"free" + payload


def written_by_video(path: Path) -> bool:
    """Whether ``path`` ends with the ``free`` box this command appends (:data:`VIDEO_TAG`)."""
    box = _free_box(VIDEO_TAG)
    with open(path, "rb") as fh:
        fh.seek(0, 2)
        if fh.tell() < len(box):
            return False
        fh.seek(-len(box), 2)
        return fh.read() == box


def run(cfg: VideoConfig) -> int:
    from videomvs.errors import ConfigError
    from videomvs.outputs import output_file, refuse_overlap
    from videomvs.viz.colormap import colormap_lut

    if not cfg.fps > 0:
        raise ConfigError(f"--fps must be positive, got {cfg.fps}")
    if not cfg.error_max > 0:
        raise ConfigError(f"--error-max must be positive, got {cfg.error_max}")
    if cfg.max_frames is not None and cfg.max_frames < 1:
        raise ConfigError(f"--max-frames must be at least 1, got {cfg.max_frames}")
    for flag, name in (("--cmap", cfg.cmap), ("--error-cmap", cfg.error_cmap)):
        try:
            colormap_lut(name)
        except ValueError as exc:
            raise ConfigError(f"{flag}: {exc}") from None
    out = cfg.out if cfg.out is not None else cfg.pred_dir / VIDEO_FILE
    if out.is_dir():
        raise ConfigError(f"--out {out} is a folder; expected an .mp4 file name")
    if out.suffix.lower() != ".mp4":
        raise ConfigError(f"--out {out}: expected a file name ending in .mp4")

    refuse_overlap(out, scene=cfg.scene)
    from videomvs.formats.predictions import load_predictions, predictions_path

    if not predictions_path(cfg.pred_dir).is_file():  # its clear error, before FILE.mp4's folder is created
        load_predictions(cfg.pred_dir)
    # refused, locked and checked for writing before anything is loaded; written under a temporary name
    with output_file(out, command="video", overwrite=cfg.overwrite, is_ours=written_by_video) as tmp:
        writer, depth_max = _write_video(cfg, tmp)
        with open(tmp, "ab") as fh:
            fh.write(_free_box(VIDEO_TAG))
    assert writer.size_wh is not None
    print(f"wrote {writer.n_frames} frames ({writer.size_wh[0]}×{writer.size_wh[1]}, {cfg.fps:g} fps, depth "
          f"{cfg.depth_min:g}–{depth_max:g} m, error 0–{cfg.error_max:g} m) -> {out}")
    return 0


def _write_video(cfg: VideoConfig, path: Path):
    from videomvs.log import progress as progress_bar

    from videomvs.data.scene import load_scene
    from videomvs.errors import ConfigError
    from videomvs.formats.predictions import load_predictions
    from videomvs.viz.colormap import strip_image
    from videomvs.viz.video import Mp4Writer

    preds = load_predictions(cfg.pred_dir)
    scene = load_scene(cfg.scene, check_files=False)
    n = len(preds) if cfg.max_frames is None else min(cfg.max_frames, len(preds))
    if n == 0:
        raise ConfigError(f"{cfg.pred_dir}: predictions.npz holds no keyframe; there is nothing to show")
    indices = [scene.index_of(name) for name in preds.names[:n]]
    depth_max = cfg.depth_max if cfg.depth_max is not None else default_depth_max(preds.depth[:n])
    if not depth_max > cfg.depth_min:
        raise ConfigError(f"--depth-max ({depth_max}) must be larger than --depth-min ({cfg.depth_min})")

    with Mp4Writer(path, fps=cfg.fps) as writer:
        for k in progress_bar(range(n), desc="video", unit="frame", disable=not cfg.progress):
            idx = indices[k]
            gt = scene.depth(idx) if scene.has_depth else None
            strip = strip_image(
                scene.image(idx), preds.depth[k], gt, depth_range=(cfg.depth_min, depth_max),
                error_max=cfg.error_max, depth_cmap=cfg.cmap, error_cmap=cfg.error_cmap,
                title=preds.names[k],
            )
            writer.append(strip)
    return writer, depth_max
