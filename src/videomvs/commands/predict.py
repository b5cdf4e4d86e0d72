"""``videomvs predict SCENE --out DIR``: online depth prediction for a scene, with files, previews and metrics."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from videomvs.config_utils import parse_network_size as parse_size
from videomvs.errors import ConfigError
from videomvs.formats.predictions import PREDICTIONS_FILE
from videomvs.weights import default_input_size, describe_weights, resolve_weights  # noqa: F401 (re-exported)

PREVIEW_RANGE_M = (0.25, 5.0)
"""Fixed colour range of the preview PNGs (turbo colour map), metres."""


@dataclass
class PredictConfig:
    """Predict depth maps for every keyframe of SCENE, online (keyframe buffer + measurement frames + fusion state).

    Writes DIR/predictions.npz (names, depth P×H×W at network resolution, K, world_T_cam), DIR/depth/NAME.png (uint16
    mm at the original resolution), DIR/preview/NAME.png (turbo, 0.25–5 m), DIR/keyframes.txt (the index lines used),
    DIR/config.json, and, when the scene has ground truth, DIR/metrics.json and a printed table.

    Everything is written into a temporary folder beside DIR and swapped in only when the run succeeded: an
    interrupted or failed run leaves DIR as it was, and a new run replaces the outputs of the previous one as a
    whole (other files in DIR are kept). DIR may not be the scene, contain it, or lie in its images/ or depth/; a
    second run into the same DIR fails at once (lock file .DIR.lock beside it). A run that predicts no keyframe, or a
    depth that is not finite and positive, is an error (exit 2) and writes nothing.
    """

    scene: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="SCENE")]]
    """Scene folder (images/, poses.txt, K.txt, optional depth/)."""
    out: Path
    """Output folder (created; replaced as a whole by each run, see above)."""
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
    dtype: Literal["auto", "float32", "float32-exact", "float64", "bfloat16"] = "auto"
    """Network precision (images are preprocessed in float32, as the official). auto: bfloat16 on CPUs with native
    bf16 (AMX-BF16 / AVX512-BF16), float32 elsewhere (AVX2-only CPUs such as AMD Zen 3, and CUDA); the choice is
    printed and stored in config.json. float32: BatchNorms folded, activations fused, weights pre-packed,
    channels-last (the official outputs to float32 rounding); float32-exact: the network as it is (what --adapt
    online uses); float64: networks and geometry in float64; bfloat16: the convolutions in bfloat16 channels-last
    (several times faster on CPUs with AMX/AVX512-BF16; emulated and slower than float32 elsewhere, with a
    warning), the geometry and recurrent state in float32 (docs/speed.md)."""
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
    overwrite: bool = False
    """Write into a non-empty --out that no earlier ``videomvs predict`` wrote (it has no .videomvs-predict.json):
    files named like predict's outputs are replaced, other files are kept. Without it such a folder is refused."""
    backend: Literal["torch", "onnxruntime"] = "torch"
    """Where the networks run: PyTorch, or onnxruntime on the ONNX graphs of --onnx (the same online pipeline:
    keyframe buffer, fusion state, measurement feature cache; docs/deployment.md)."""
    onnx: Path | None = None
    """Folder written by ``videomvs export-onnx`` (with --backend onnxruntime). Its network, network size and weights
    are used; --network, --size and --weights, when given, must match them."""
    adapt: Literal["off", "online", "offline"] = "off"
    """offline: first adapt the weights to the scene as `videomvs adapt` does (self-supervised, guarded by
    held-out keyframes: the base weights are kept when adaptation does not beat them there), write them to
    DIR/adapted.safetensors with their provenance, then predict with them. online: adapt the network to the scene while streaming, self-supervised (photometric reprojection of the
    measurement frames; no ground truth): each keyframe is predicted, the weights are pulled part of the way back
    to the base weights (--adapt-anchor), the keyframe is scored with the base weights too (they come back when
    they do better, --adapt-base-check), an Adam step is taken on the keyframe, and it is decoded again with the
    updated weights before it is written; a loss-spike guard restores the last good weights
    (docs/adaptation.md). float32/float64, online buffer only."""
    adapt_params: Literal["all", "decoder-cell", "norm"] = "decoder-cell"
    """With --adapt online: which parameters learn (decoder-cell: decoder and recurrent cell, the cheapest)."""
    adapt_lr: float = 1e-4
    """With --adapt online: Adam learning rate (constant after --adapt-warmup)."""
    adapt_anchor: float = 0.2
    """With --adapt online: before each keyframe's update the weights become base + (1 - anchor) x (weights -
    base): 0 lets the updates accumulate freely, 1 starts every keyframe from the base weights again."""
    adapt_warmup: int = 20
    """With --adapt online: the learning rate rises linearly over the first N updates (Adam's first steps move
    every weight by about the learning rate; 1 = no warm-up)."""
    adapt_base_check: bool = True
    """With --adapt online: score each keyframe with the base weights too, and go back to them when they give a
    lower self-supervised loss than the adapted ones."""
    adapt_every: int = 1
    """With --adapt online: adapt on every N-th keyframe (N > 1 lowers the cost per keyframe)."""
    adapt_steps: int = 1
    """With --adapt online: Adam steps per adapted keyframe (2 adapts more, at about twice the cost)."""
    adapt_force: bool = False
    """With --adapt offline: keep the last adapted weights even when the guard judged other ones (or the base
    weights) better on its held-out keyframes."""


PREDICT_OUTPUTS = (PREDICTIONS_FILE, "depth", "preview", "keyframes.txt", "config.json", "metrics.json",
                   "adapted.safetensors")
"""Top-level names ``videomvs predict`` writes into --out (replaced as a whole by each run)."""

_DEPTH_RAW = ".depth.f32"
"""Per-keyframe network-resolution depth, appended as raw float32 in the temporary folder while predicting."""
_FRAMES_JSONL = ".frames.jsonl"
"""Per-keyframe name, pose, indices and metrics, one JSON line each, in the temporary folder while predicting."""


def run(cfg: PredictConfig) -> int:
    from videomvs.outputs import output_folder, refuse_overlap, relative_inside

    # 1. everything that can be checked without reading anything, before any output exists
    if cfg.size is not None:
        parse_size(cfg.size)
    if cfg.measurement_frames < 1:
        raise ConfigError(f"--measurement-frames must be at least 1, got {cfg.measurement_frames}")
    if cfg.max_frames is not None and cfg.max_frames < 2:
        raise ConfigError(f"--max-frames must be at least 2, got {cfg.max_frames}")
    if cfg.backend == "onnxruntime":
        _check_onnx_options(cfg)
    elif cfg.onnx is not None:
        raise ConfigError("--onnx DIR runs the networks on onnxruntime: add --backend onnxruntime")
    if cfg.adapt != "off":
        from videomvs.adapt import check_predict_adapt

        check_predict_adapt(cfg)
    refuse_overlap(cfg.out, scene=cfg.scene)
    rerun_in_out = None  # the recording's path relative to --out when it is written inside it
    if cfg.rerun is not None:
        refuse_overlap(cfg.rerun, scene=cfg.scene, flag="--rerun")
        rerun_in_out = relative_inside(cfg.out, cfg.rerun, "--rerun", "recording.rrd")

    # 2. the output folder (refused, locked and checked for writing before the scene or the model is loaded);
    # everything is written into its temporary folder and swapped in at the end
    with output_folder(cfg.out, command="predict", overwrite=cfg.overwrite, outputs=PREDICT_OUTPUTS) as tmp:
        summary = _predict_into(cfg, tmp, tmp / rerun_in_out if rerun_in_out is not None else cfg.rerun)
    if cfg.rerun is not None:
        print(f"wrote {cfg.rerun}")
    print(f"wrote {cfg.out}/{PREDICTIONS_FILE}, depth/, preview/, keyframes.txt, config.json"
          + (", metrics.json" if summary["metrics"] else "")
          + (", adapted.safetensors" if cfg.adapt == "offline" else ""))
    return 0


def _predict_into(cfg: PredictConfig, folder: Path, rerun_path: Path | None) -> dict:
    """Load, predict and write every output into ``folder`` (the temporary folder).

    Args:
        cfg: the command's options.
        folder: the temporary output folder.
        rerun_path: where to write the rerun recording, or None for none.

    Returns:
        A summary: ``{"keyframes": count, "metrics": whether metrics.json was written}``.
    """
    from videomvs.io_utils import write_json_atomic
    from videomvs.online import OnlineDepthPredictor

    scene, index_lines = _load_scene(cfg)
    precision, loaded, offline = _load_network(cfg, folder)
    predictor = OnlineDepthPredictor(
        loaded.model, scene.K, scene.image_size, network_size=loaded.network_size,
        n_measurement=cfg.measurement_frames, crop=cfg.crop, device=cfg.device, dtype=precision,
    )
    stepper = predictor  # what predict_scene streams through (with --adapt online, an adapting wrapper)
    if cfg.adapt == "online":
        from videomvs.adapt import online_adapter_for

        stepper = online_adapter_for(predictor, cfg)
    recording = writer = None
    if rerun_path is not None:
        from videomvs.viz.rerun_log import open_recording

        recording = open_recording(rerun_path, recording_id=cfg.rerun_recording_id)
    try:
        # predict, writing each keyframe's files as it comes (nothing is kept in memory but small per-frame data)
        writer = PredictionWriter(folder, scene, predictor, n_measurement=cfg.measurement_frames,
                                  max_depth=cfg.max_depth)
        elapsed = _stream(cfg, scene, index_lines, stepper, writer, recording)
        if writer.count == 0:
            raise _no_keyframe_error(cfg, scene, index_lines)
        metrics = writer.finish()
        write_json_atomic(folder / "config.json", _resolved_config(cfg, loaded, precision, offline, stepper))
        _print_summary(writer.count, elapsed, index_lines, metrics)
        if recording is not None:
            recording.close()
    except BaseException:
        if writer is not None:
            writer.close()
        if recording is not None:
            recording.close(keep=False)
        raise
    return {"keyframes": writer.count, "metrics": metrics is not None}


def _load_scene(cfg: PredictConfig):
    """The scene of ``cfg.scene`` and the lines of ``--keyframes`` (None without it), after checking the device and
    setting the thread count.

    Args:
        cfg: the command's options.

    Returns:
        ``(scene, index_lines)``.
    """
    import torch

    from videomvs.data.scene import load_scene
    from videomvs.formats.index_files import parse_index_lines

    scene = load_scene(cfg.scene, check_files=True, max_frames=cfg.max_frames, progress=cfg.progress)
    index_lines = None
    if cfg.keyframes is not None:
        if not cfg.keyframes.is_file():
            raise ConfigError(f"keyframe index file not found: {cfg.keyframes}")
        index_lines = parse_index_lines(
            cfg.keyframes.read_text(encoding="utf-8").splitlines(), scene.names, str(cfg.keyframes)
        )
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was requested but torch sees no CUDA device")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    return scene, index_lines


def _load_network(cfg: PredictConfig, folder: Path):
    """The network of ``--backend`` (the ONNX graphs of ``--onnx``, or the torch weights, adapted first with
    ``--adapt offline``), announced on stdout.

    Args:
        cfg: the command's options.
        folder: the temporary output folder (``--adapt offline`` writes its weights there).

    Returns:
        ``(precision, loaded network, offline adaptation report or None)``.
    """
    from videomvs.models.inference import resolve_precision
    from videomvs.online import load_network

    precision = resolve_precision(_predict_dtype(cfg), cfg.device)
    offline = None
    if cfg.backend == "onnxruntime":
        from videomvs.deploy.manifest import manifest_summary
        from videomvs.deploy.runtime import load_onnx_network

        loaded = load_onnx_network(cfg.onnx, threads=cfg.threads, verify_files=False)  # by _check_onnx_options
        print(f"graphs: {cfg.onnx} ({manifest_summary(loaded.model.manifest)})")
        return precision, loaded, offline
    loaded = load_network(cfg.weights, cfg.network, device=cfg.device, precision=precision,
                          network_size=parse_size(cfg.size) if cfg.size else None)
    print(f"weights: {describe_weights(loaded.weights, loaded.metadata)}")
    if cfg.adapt == "offline":  # adapted (guarded) first; the file goes into the output folder
        from videomvs.adapt import adapt_for_predict

        offline = adapt_for_predict(cfg, loaded.model, loaded.weights, loaded.metadata, loaded.network_size,
                                    folder, log=print)
    announce_precision(precision)
    return precision, loaded, offline


def _stream(cfg: PredictConfig, scene, index_lines, stepper, writer: PredictionWriter, recording) -> float:
    """Predict the scene through ``stepper`` and hand each keyframe to ``writer`` (and to the rerun recording).

    Args:
        cfg: the command's options.
        scene: the loaded scene; index_lines: the ``--keyframes`` lines, or None.
        stepper: the predictor (or its online-adapting wrapper).
        writer: where the keyframes' files go.
        recording: the rerun recording, or None.

    Returns:
        The wall time of the prediction loop, seconds.
    """
    import numpy as np

    from videomvs.online import predict_scene

    if recording is not None:
        from videomvs.viz.rerun_log import log_frame, log_trajectory

        valid = np.isfinite(scene.world_T_cam).all(axis=(1, 2))
        log_trajectory(recording, scene.world_T_cam[valid])
    t0 = time.perf_counter()
    for pred in predict_scene(stepper, scene, index_lines=index_lines, max_frames=cfg.max_frames,
                              progress=cfg.progress):
        writer.add(pred)
        if recording is not None:
            gt = scene.depth(pred.index) if scene.has_depth else None
            log_frame(recording, pred.index, pred.name or "", scene.image(pred.index), pred.depth_hw,
                      writer.predictor.network_K, pred.world_T_cam, gt_depth_hw=gt)
    return time.perf_counter() - t0


def _no_keyframe_error(cfg: PredictConfig, scene, index_lines):
    """The error of a run that predicted no keyframe, saying why.

    Args:
        cfg: the command's options; scene: the loaded scene; index_lines: the ``--keyframes`` lines, or None.

    Returns:
        The :class:`~videomvs.errors.SceneError` to raise.
    """
    import numpy as np

    from videomvs.errors import SceneError

    if index_lines is not None:
        why = f"the keyframe index file {cfg.keyframes} has no keyframe line (only TRACKING LOST lines)"
    else:
        n = len(scene) if cfg.max_frames is None else min(cfg.max_frames, len(scene))
        n_valid = int(np.isfinite(scene.world_T_cam[:n]).all(axis=(1, 2)).sum())
        why = (f"of its {n} frames ({n_valid} with a valid pose) fewer than two became keyframes: a "
               "prediction needs a second keyframe, which needs the camera to move (pose distance 0.1, "
               "about 10 cm) since the first one, with valid poses")
    return SceneError(f"{cfg.scene}: no keyframe was predicted: {why}. Nothing was written")


def _resolved_config(cfg: PredictConfig, loaded, precision, offline, stepper) -> dict:
    """What config.json records: the options, the resolved weights, network, size and precision, and the
    adaptation's settings and results.

    Args:
        cfg: the command's options; loaded: the :class:`~videomvs.online.LoadedNetwork`; precision: the resolved
            precision; offline: the ``--adapt offline`` report, or None; stepper: the predictor, or its online
            adapter.

    Returns:
        The JSON-ready record.
    """
    from videomvs.models.inference import precision_record
    from videomvs.online import OnlineDepthPredictor

    resolved = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}
    meta = loaded.metadata
    resolved.update({"weights_resolved": str(loaded.weights), "network_resolved": loaded.network,
                     "size_wh": list(loaded.network_size),
                     "weights_metadata": {"arch": meta["arch"], "provenance": meta["provenance"]}})
    if cfg.backend == "torch":
        resolved["precision"] = precision_record(precision)
    if cfg.backend == "onnxruntime":
        resolved["onnx_manifest"] = {k: v for k, v in loaded.model.manifest.to_dict().items() if k != "graphs"}
    if cfg.adapt == "offline":
        resolved["offline_adaptation"] = {"file": "adapted.safetensors", **offline.to_dict()}
    if not isinstance(stepper, OnlineDepthPredictor):
        resolved["online_adaptation"] = {"settings": stepper.settings.to_dict(), **stepper.stats.to_dict()}
    return resolved


def _print_summary(count: int, elapsed: float, index_lines, metrics: dict | None) -> None:
    """Print the keyframe count and timing (and the index file's tracking losses), then the metrics table.

    Args:
        count: keyframes predicted; elapsed: seconds of the prediction loop; index_lines: the ``--keyframes``
            lines, or None; metrics: :meth:`PredictionWriter.finish`'s result, or None.
    """
    lost_seen = sum(1 for line in index_lines if line is None) if index_lines is not None else 0
    ms = 1000.0 * elapsed / max(count, 1)
    print(f"{count} keyframes predicted in {elapsed:.1f} s ({ms:.0f} ms per keyframe incl. I/O)"
          + (f"; {lost_seen} tracking losses in the index file" if lost_seen else ""))
    if metrics is not None:
        from videomvs.metrics import format_table

        print(format_table(metrics["mean"]))


def _predict_dtype(cfg: PredictConfig) -> str:
    """The ``--dtype`` to resolve: with ``--adapt online`` the unprepared float32 network (``auto`` / ``float32`` →
    ``float32-exact``: the adapter trains the predictor's network in place); with ``--backend onnxruntime``
    ``float32-exact`` (the graphs run as exported, there is no torch network to prepare)."""
    if cfg.backend == "onnxruntime" or (cfg.adapt == "online" and cfg.dtype in ("auto", "float32")):
        return "float32-exact"
    return cfg.dtype


def announce_precision(precision) -> None:
    """Print the resolved precision once (``precision: float32 (auto: …)``) and its warning, if any, on stderr."""
    import sys

    print(f"precision: {precision.name} ({precision.reason})")
    if precision.warning:
        print(precision.warning, file=sys.stderr)


def _check_onnx_options(cfg: PredictConfig) -> None:
    """``--backend onnxruntime``: onnxruntime installed, the folder's manifest readable, and the options fitting the
    graphs (network, size, measurement frames, weights) — checked before any output exists."""
    from videomvs.deploy import require_onnxruntime
    from videomvs.deploy.manifest import read_manifest
    from videomvs.deploy.runtime import check_run_options

    if cfg.onnx is None:
        raise ConfigError("--backend onnxruntime needs --onnx DIR (a folder written by `videomvs export-onnx`)")
    if cfg.dtype not in ("auto", "float32"):
        raise ConfigError(f"--dtype {cfg.dtype} is for the torch backend: the onnxruntime backend runs the graphs "
                          "in the precision they were exported in (videomvs export-onnx --dtype); leave --dtype out")
    if cfg.device != "cpu":
        raise ConfigError("--backend onnxruntime runs on onnxruntime's CPU provider: leave --device out")
    require_onnxruntime()
    size = parse_size(cfg.size) if cfg.size is not None else None
    check_run_options(read_manifest(cfg.onnx, verify_files=True), cfg.onnx, network=cfg.network,
                      network_size=size, measurement_frames=cfg.measurement_frames, weights=cfg.weights)


def _crop(image, crop_x: int, crop_y: int):
    """The centre region kept by ``--crop`` (the whole image without it)."""
    h, w = image.shape[:2]
    return image[crop_y:h - crop_y, crop_x:w - crop_x]


class PredictionWriter:
    """Writes ``videomvs predict``'s outputs into a folder keyframe by keyframe, so that memory stays flat.

    :meth:`add` writes ``depth/NAME.png`` and ``preview/NAME.png`` and the ``keyframes.txt`` line, appends the
    network-resolution depth to a raw float32 file (``.depth.f32``), scores the frame against its ground truth
    (:func:`videomvs.metrics.depth_metrics`, the ground truth read for that frame only) and appends the frame's
    small data (name, pose, indices, metrics) as a JSON line to ``.frames.jsonl``: nothing grows in memory with the
    number of keyframes (not even small objects, which would fragment the heap between the large transient
    buffers of the network). :meth:`finish` writes ``predictions.npz`` (the depth copied from the raw file in
    chunks) and ``metrics.json`` from these files and removes them.

    Args:
        folder: where to write (the temporary folder of :func:`videomvs.outputs.output_folder`).
        scene: the :class:`~videomvs.data.scene.Scene` (ground truth read per frame when it has depth).
        predictor: the :class:`~videomvs.online.OnlineDepthPredictor` (network K, crop).
        n_measurement: measurement frames per keyframe (width of ``measurement_index``, −1 padded).
        max_depth: ignore ground truth beyond this depth in the metrics.
        previews: write ``preview/NAME.png``.
    """

    def __init__(self, folder: Path, scene, predictor, *, n_measurement: int, max_depth: float | None = None,
                 previews: bool = True) -> None:
        self.folder = Path(folder)
        self.scene = scene
        self.predictor = predictor
        self.n_measurement = n_measurement
        self.max_depth = max_depth
        self.previews = previews
        self.count = 0  # keyframes written so far
        self.shape: tuple[int, int] | None = None
        (self.folder / "depth").mkdir(parents=True, exist_ok=True)
        if previews:
            (self.folder / "preview").mkdir(exist_ok=True)
        self._raw_path = self.folder / _DEPTH_RAW
        self._frames_path = self.folder / _FRAMES_JSONL
        self._raw = open(self._raw_path, "wb")
        self._frames = open(self._frames_path, "w", encoding="utf-8")
        self._lines = open(self.folder / "keyframes.txt", "w", encoding="utf-8")

    def add(self, pred) -> None:
        """Write one keyframe's files and append its small data."""
        import json

        import cv2
        import numpy as np

        from videomvs.io_utils import write_png_atomic
        from videomvs.metrics import depth_metrics
        from videomvs.viz.colormap import add_colorbar, colorize_depth

        depth = np.ascontiguousarray(pred.depth_hw, dtype=np.float32)
        if self.shape is None:
            self.shape = depth.shape
        elif depth.shape != self.shape:
            raise ValueError(f"keyframe {pred.name}: depth {depth.shape}, expected {self.shape}")
        name = pred.name or str(pred.index)
        cx, cy = self.predictor.preprocessor.crop_x, self.predictor.preprocessor.crop_y
        w, h = self.scene.image_size[0] - 2 * cx, self.scene.image_size[1] - 2 * cy  # the region the network saw
        depth_full = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        mm = np.clip(np.round(depth_full * 1000.0), 0, 65535).astype(np.uint16)
        stem = Path(pred.name or f"{pred.index:05d}").stem
        write_png_atomic(self.folder / "depth" / f"{stem}.png", mm)
        if self.previews:
            preview = add_colorbar(colorize_depth(depth, *PREVIEW_RANGE_M), *PREVIEW_RANGE_M, "depth [m]")
            write_png_atomic(self.folder / "preview" / f"{stem}.png", preview)
        metrics = None
        if self.scene.has_depth:
            gt = _crop(self.scene.depth(pred.index), cx, cy)
            try:
                metrics = depth_metrics(depth, gt, max_depth=self.max_depth)
            except ValueError as exc:  # as videomvs.metrics.evaluate_predictions reports it
                raise ValueError(f"{name}: {exc}") from None
        record = {
            "name": name,
            "index": int(pred.index),
            "measurement": [int(i) for i in pred.measurement_indices]
            + [-1] * (self.n_measurement - len(pred.measurement_indices)),
            "pose": np.asarray(pred.world_T_cam, dtype=np.float64).reshape(-1).tolist(),  # exact through JSON
            "metrics": metrics,
        }
        self._raw.write(depth.tobytes())
        self._frames.write(json.dumps(record) + "\n")
        self._lines.write(" ".join([pred.name or str(pred.index)] + [n or "?" for n in pred.measurement_names])
                          + "\n")
        self.count += 1

    def finish(self) -> dict | None:
        """Write predictions.npz and (with ground truth) metrics.json; returns the metrics, or None without them."""
        import json
        import math

        import numpy as np

        from videomvs.formats.predictions import write_predictions
        from videomvs.io_utils import json_safe, write_json_atomic
        from videomvs.metrics import mean_metrics
        from videomvs.outputs import RawArray

        self.close()
        names: list[str] = []
        poses: list[list[float]] = []
        frame_index: list[int] = []
        measurement_index: list[list[int]] = []
        per_frame: list[dict] = []
        with open(self._frames_path, encoding="utf-8") as fh:
            for line in fh:
                record = json.loads(line)
                names.append(record["name"])
                poses.append(record["pose"])
                frame_index.append(record["index"])
                measurement_index.append(record["measurement"])
                if record["metrics"] is not None:
                    per_frame.append({"name": record["name"], **record["metrics"]})
        p = self.count
        shape = self.shape if self.shape is not None else tuple(self.predictor.preprocessor.new_size[::-1])
        write_predictions(
            self.folder, names=names, depth=RawArray(self._raw_path, np.dtype(np.float32), (p, *shape)),
            K=self.predictor.network_K, world_T_cam=poses, frame_index=frame_index,
            crop_xy=(self.predictor.preprocessor.crop_x, self.predictor.preprocessor.crop_y),
            measurement_index=measurement_index)
        self._raw_path.unlink()
        self._frames_path.unlink()
        if not (self.scene.has_depth and p):
            return None
        n_scored = sum(1 for f in per_frame if not math.isnan(f["abs"]))
        result = {"mean": mean_metrics(per_frame), "per_frame": per_frame, "n_frames": len(per_frame),
                  "n_scored": n_scored}
        write_json_atomic(self.folder / "metrics.json", json_safe(result))
        return result

    def close(self) -> None:
        """Close the files written keyframe by keyframe (also after an error)."""
        for fh in (self._raw, self._frames, self._lines):
            fh.close()
