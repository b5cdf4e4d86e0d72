"""``videomvs predict SCENE --out DIR``: online depth prediction for a scene, with files, previews and metrics."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from videomvs.errors import ConfigError, WeightsError

PREVIEW_RANGE_M = (0.25, 5.0)
"""Fixed colour range of the preview PNGs (turbo colour map), metres."""


@dataclass
class PredictConfig:
    """Predict depth maps for every keyframe of SCENE, online (keyframe buffer + measurement frames + fusion state).

    Writes DIR/predictions.npz (names, depth P×H×W at network resolution, K, world_T_cam), DIR/depth/NAME.png (uint16
    mm at the original resolution), DIR/preview/NAME.png (turbo, 0.25–5 m), DIR/keyframes.txt (the index lines used),
    DIR/config.json, and, when the scene has ground truth, DIR/metrics.json and a printed table.
    """

    scene: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="SCENE")]]
    """Scene folder (images/, poses.txt, K.txt, optional depth/)."""
    out: Path
    """Output folder."""
    weights: Path | None = None
    """Weights file (.safetensors). Default: the bundled weights of --network."""
    network: Literal["fusion", "pair"] | None = None
    """Network; default: the one stored in --weights, else fusion."""
    measurement_frames: int = 2
    """Measurement frames per keyframe."""
    keyframes: Path | None = None
    """Official keyframe index file: predict exactly its lines (bulk mode) instead of the online buffer."""
    device: Literal["cpu", "cuda"] = "cpu"
    """Where the networks run."""
    dtype: Literal["float32", "float64", "bfloat16"] = "float32"
    """Network precision (images are preprocessed in float32, as the official). float32 and float64 run networks
    and geometry in that precision; bfloat16 runs the convolutions in bfloat16 channels-last (several times faster
    on CPUs with AMX/AVX512-BF16) and the geometry and recurrent state in float32."""
    size: str | None = None
    """Network input WIDTHxHEIGHT (multiples of 32). Default: the input size stored in the weights' provenance
    (``input_size``, e.g. the small bundled models' 160x128), else 320x256 (the paper's)."""
    crop: bool = False
    """Centre-crop images to the network aspect ratio before resizing (depth PNGs and metrics then cover the
    cropped region)."""
    max_frames: int | None = None
    """Only use the first N frames of the scene."""
    max_depth: float | None = None
    """Ignore ground truth beyond this depth (metres) in the metrics."""
    threads: int | None = None
    """CPU threads for torch (default: torch's choice, one per core). The OpenMP wait policy is chosen at start:
    passive (waiting threads sleep) when other processes are busy on the cores, else spinning (faster when idle);
    OMP_WAIT_POLICY in the environment overrides it (docs/speed.md)."""
    rerun: Path | None = None
    """Also write a rerun recording (.rrd) of the trajectory, images, depth and point clouds."""
    rerun_recording_id: str | None = None
    """Recording id of the .rrd (files with one id, e.g. this and `fuse --rerun`, open as one recording)."""
    progress: bool = True
    """Show a progress bar."""


def parse_size(text: str) -> tuple[int, int]:
    """``"320x256"`` → (320, 256); sizes must be positive multiples of 32."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--size must look like WIDTHxHEIGHT (e.g. 320x256), got {text!r}") from None
    if w <= 0 or h <= 0 or w % 32 or h % 32:
        raise ConfigError(f"--size {text}: width and height must be positive multiples of 32")
    return w, h


def resolve_weights(weights: Path | None, network: str | None) -> tuple[Path, str, dict]:
    """Pick the weights file (explicit or bundled), read its metadata, check the network; no model is built."""
    from videomvs.weights import bundled_weights, read_metadata

    if weights is None:
        net = network or "fusion"
        weights = bundled_weights(net)
        if weights is None:
            raise WeightsError(f"no bundled {net}net weights in this installation; pass --weights FILE.safetensors")
    meta = read_metadata(weights)
    if network is not None and meta["network"] != network:
        raise WeightsError(f"{weights} holds the {meta['network']!r} network, but --network {network} was given")
    return Path(weights), meta["network"], meta


def default_input_size(meta: dict) -> str:
    """The network input size recommended by a weights file (``provenance.input_size``), else ``"320x256"``."""
    size = meta.get("provenance", {}).get("input_size")
    if isinstance(size, (list, tuple)) and len(size) == 2:
        return f"{int(size[0])}x{int(size[1])}"
    return "320x256"


def describe_weights(path: Path, meta: dict) -> str:
    prov = meta.get("provenance", {})
    source = prov.get("source") or prov.get("description") or "unknown provenance"
    details = []
    if "step" in prov:
        details.append(f"step {prov['step']}" + (f", stage {prov['stage']}" if prov.get("stage") else ""))
    if prov.get("preset"):
        details.append(f"preset {prov['preset']}")
    text = f"{path} ({meta['network']}net; {source}{'; ' + ', '.join(details) if details else ''})"
    return text + (f"\n  note: {prov['note']}" if prov.get("note") else "")


def run(cfg: PredictConfig) -> int:
    import numpy as np
    import torch

    from videomvs.data.scene import load_scene
    from videomvs.models.inference import full_dtype, torch_dtype
    from videomvs.online import OnlineDepthPredictor, parse_index_lines
    from videomvs.weights import load_weights

    # 1. everything that can be checked without the model, before any output exists
    if cfg.size is not None:
        parse_size(cfg.size)
    if cfg.measurement_frames < 1:
        raise ConfigError(f"--measurement-frames must be at least 1, got {cfg.measurement_frames}")
    if cfg.max_frames is not None and cfg.max_frames < 2:
        raise ConfigError(f"--max-frames must be at least 2, got {cfg.max_frames}")
    scene = load_scene(cfg.scene, check_files=True, max_frames=cfg.max_frames)
    index_lines = None
    if cfg.keyframes is not None:
        if not cfg.keyframes.is_file():
            raise ConfigError(f"keyframe index file not found: {cfg.keyframes}")
        index_lines = parse_index_lines(
            cfg.keyframes.read_text(encoding="utf-8").splitlines(), scene.names, str(cfg.keyframes)
        )
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was requested but torch sees no CUDA device")
    weights_path, network, meta = resolve_weights(cfg.weights, cfg.network)
    size = parse_size(cfg.size or default_input_size(meta))
    if cfg.threads:
        torch.set_num_threads(cfg.threads)

    # 2. model
    dtype = torch_dtype(cfg.dtype)
    model = load_weights(weights_path, device=cfg.device, dtype=full_dtype(dtype))
    print(f"weights: {describe_weights(weights_path, meta)}")
    predictor = OnlineDepthPredictor(
        model, scene.K, scene.image_size, network_size=size, n_measurement=cfg.measurement_frames, crop=cfg.crop,
        device=cfg.device, dtype=dtype,
    )
    recording = None
    if cfg.rerun is not None:
        from videomvs.viz.rerun_log import log_trajectory, open_recording

        recording = open_recording(cfg.rerun, recording_id=cfg.rerun_recording_id)
        valid = np.isfinite(scene.world_T_cam).all(axis=(1, 2))
        log_trajectory(recording, scene.world_T_cam[valid])

    # 3. predict, writing per-keyframe files as they come
    out = cfg.out
    out.mkdir(parents=True, exist_ok=True)
    predictions = []
    used_lines: list[str] = []
    t0 = time.perf_counter()
    try:
        _predict_all(cfg, scene, predictor, index_lines, recording, out, predictions, used_lines)
    except BaseException:
        if recording is not None:
            recording.close(keep=False)
        raise
    elapsed = time.perf_counter() - t0
    _finish(cfg, scene, predictor, index_lines, recording, out, predictions, used_lines, elapsed, size,
            weights_path, network, meta)
    return 0


def _predict_all(cfg, scene, predictor, index_lines, recording, out, predictions, used_lines) -> None:
    import cv2
    import numpy as np

    from videomvs.io_utils import write_png_atomic
    from videomvs.online import predict_scene
    from videomvs.viz.colormap import add_colorbar, colorize_depth

    for pred in predict_scene(predictor, scene, index_lines=index_lines, max_frames=cfg.max_frames,
                              progress=cfg.progress):
        predictions.append(pred)
        used_lines.append(" ".join([pred.name or str(pred.index)] + [n or "?" for n in pred.measurement_names]))
        cx, cy = predictor.preprocessor.crop_x, predictor.preprocessor.crop_y
        w, h = scene.image_size[0] - 2 * cx, scene.image_size[1] - 2 * cy  # the (cropped) region the network saw
        depth_full = cv2.resize(pred.depth_hw, (w, h), interpolation=cv2.INTER_NEAREST)
        mm = np.clip(np.round(depth_full * 1000.0), 0, 65535).astype(np.uint16)
        stem = Path(pred.name or f"{pred.index:05d}").stem
        write_png_atomic(out / "depth" / f"{stem}.png", mm)
        preview = add_colorbar(colorize_depth(pred.depth_hw, *PREVIEW_RANGE_M), *PREVIEW_RANGE_M, "depth [m]")
        write_png_atomic(out / "preview" / f"{stem}.png", preview)
        if recording is not None:
            from videomvs.viz.rerun_log import log_frame

            gt = scene.depth(pred.index) if scene.has_depth else None
            log_frame(recording, pred.index, pred.name or "", scene.image(pred.index), pred.depth_hw,
                      predictor.network_K, pred.world_T_cam, gt_depth_hw=gt)


def _crop(image, crop_x: int, crop_y: int):
    """The centre region kept by ``--crop`` (the whole image without it)."""
    h, w = image.shape[:2]
    return image[crop_y:h - crop_y, crop_x:w - crop_x]


def _finish(cfg, scene, predictor, index_lines, recording, out, predictions, used_lines, elapsed, size,
            weights_path, network, meta) -> None:
    import numpy as np

    from videomvs.io_utils import json_safe, save_npz_atomic, write_json_atomic, write_text_atomic
    from videomvs.metrics import evaluate_predictions, format_table

    lost_seen = 0
    if index_lines is not None:
        lost_seen = sum(1 for line in index_lines if line is None)
    if not predictions:
        print("no keyframe was predicted (too little camera motion, or no valid poses)")

    # 4. outputs
    names = np.array([p.name or str(p.index) for p in predictions], dtype=str)
    depth = (np.stack([p.depth_hw for p in predictions]) if predictions
             else np.zeros((0, size[1], size[0]), np.float32)).astype(np.float32)
    save_npz_atomic(
        out / "predictions.npz",
        names=names,
        depth=depth,
        K=predictor.network_K.astype(np.float32),
        world_T_cam=np.stack([p.world_T_cam for p in predictions]) if predictions else np.zeros((0, 4, 4)),
        frame_index=np.array([p.index for p in predictions], dtype=np.int64),
        crop_xy=np.array([predictor.preprocessor.crop_x, predictor.preprocessor.crop_y], dtype=np.int64),
        measurement_index=np.array(
            [p.measurement_indices + [-1] * (cfg.measurement_frames - len(p.measurement_indices)) for p in predictions],
            dtype=np.int64,
        ).reshape(len(predictions), -1),
    )
    write_text_atomic(out / "keyframes.txt", "".join(line + "\n" for line in used_lines))
    resolved = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}
    resolved.update({"weights_resolved": str(weights_path), "network_resolved": network, "size_wh": list(size),
                     "weights_metadata": {"arch": meta["arch"], "provenance": meta["provenance"]}})
    write_json_atomic(out / "config.json", resolved)
    ms = 1000.0 * elapsed / max(len(predictions), 1)
    print(f"{len(predictions)} keyframes predicted in {elapsed:.1f} s ({ms:.0f} ms per keyframe incl. I/O)"
          + (f"; {lost_seen} tracking losses in the index file" if lost_seen else ""))
    if scene.has_depth and predictions:
        cx, cy = predictor.preprocessor.crop_x, predictor.preprocessor.crop_y
        gts = [_crop(scene.depth(p.index), cx, cy) for p in predictions]
        result = evaluate_predictions(list(depth), gts, names=list(names), max_depth=cfg.max_depth)
        write_json_atomic(out / "metrics.json", json_safe(result))
        print(format_table(result["mean"]))
    if recording is not None:
        recording.close()
        print(f"wrote {cfg.rerun}")
    print(f"wrote {out}/predictions.npz, depth/, preview/, keyframes.txt, config.json"
          + (", metrics.json" if scene.has_depth and predictions else ""))
