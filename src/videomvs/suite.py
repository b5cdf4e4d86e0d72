"""The evaluation suite: every scene under ``ROOT/DATASET/SCENE``, paper-style tables (see ``docs/evaluation.md``).

The suite runs the online predictor (:mod:`videomvs.online`) over each scene with one or more *settings* (a
keyframe selection × a number of measurement frames), caches the predictions per scene, scores every predicted
keyframe with the official metrics (:mod:`videomvs.metrics`) and writes

* a table shaped like the paper's Table 1 per setting (rows: the eight metrics, columns: datasets),
* the per-scene and per-keyframe tables, and a plot of per-keyframe abs-rel along each sequence,
* a study table over all settings (the paper's Tables 2 and 3: measurement frames, keyframe selection).

Dataset numbers are **pooled over keyframes**: the mean over all scored keyframes of all scenes of a dataset, each
keyframe weighing the same (not the mean of the scene means). Keyframe selections:

``online``
    the official keyframe buffer, run online (:func:`videomvs.online.predict_scene`).
``indices``
    an official keyframe index file per scene (:func:`find_index_file`).
``every-K``
    the paper's "every K-th frame" baseline (Table 3, the official ``SimpleBuffer``): a keyframe every K frames,
    its measurement frames are the previous N keyframes (:func:`every_k_lines`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from videomvs.errors import ConfigError, SceneError, VideomvsError
from videomvs.formats.index_files import (
    INDICES_DIR,
    TRACKING_LOST_LINE,
    index_file_name,
    index_line,
    index_text,
    parse_index_lines,
)
from videomvs.io_utils import sha256_file
from videomvs.log import logger
from videomvs.metrics import depth_metrics, mean_metrics
from videomvs.suite_report import _fmt, study_tables, write_setting_outputs

KEYFRAME_MODES: tuple[str, ...] = ("online", "indices", "every-10", "every-20")
"""Accepted keyframe selections (``every-K`` accepts any K ≥ 1 through :class:`Setting`)."""

CACHE_VERSION = 1
"""Bumped whenever the cached prediction format or its meaning changes."""

LOST_AFTER = 30
"""Consecutive frames without a pose after which tracking counts as lost (the official value)."""

SCORE_AT: tuple[str, ...] = ("network", "full")
"""Where keyframes are scored: ``network`` = ground truth cropped and nearest-resized to the network resolution (the
official test scripts' ``apply_depth``, the paper's protocol); ``full`` = the prediction nearest-upsampled to the
ground truth's resolution (as ``videomvs predict`` and ``videomvs evaluate`` do)."""

SCORE_AT: tuple[str, ...] = ("network", "full")
"""Where keyframes are scored: ``network`` = ground truth cropped and nearest-resized to the network resolution (the
official test scripts' ``apply_depth``, the paper's protocol); ``full`` = the prediction nearest-upsampled to the
ground truth's resolution (as ``videomvs predict`` / ``videomvs evaluate``)."""


class SuiteError(VideomvsError):
    """The suite cannot run as asked (no scenes, a requested dataset missing, a prediction that cannot be scored)."""


# ----------------------------------------------------------------------------------------------------------------
# scenes and settings


@dataclass(frozen=True)
class SceneRef:
    """One scene of the suite: ``ROOT/dataset/scene`` (``path`` may be a symlink)."""

    dataset: str
    scene: str
    path: Path

    @property
    def label(self) -> str:
        """``"dataset/scene"``."""
        return f"{self.dataset}/{self.scene}"


@dataclass(frozen=True)
class Setting:
    """A keyframe selection (``online``, ``indices`` or ``every-K``) with a number of measurement frames."""

    keyframes: str
    n_measurement: int

    def __post_init__(self) -> None:
        if self.keyframes not in ("online", "indices") and self.every is None:
            raise ConfigError(
                f"unknown keyframe selection {self.keyframes!r}: expected online, indices or every-K (e.g. every-10)"
            )
        if self.n_measurement < 1:
            raise ConfigError(f"the number of measurement frames must be at least 1, got {self.n_measurement}")

    @property
    def every(self) -> int | None:
        """K of ``every-K``, else None."""
        head, _, tail = self.keyframes.partition("-")
        if head == "every" and tail.isdigit() and int(tail) >= 1:
            return int(tail)
        return None

    @property
    def label(self) -> str:
        """Folder and row name, e.g. ``online-nmeas2``, ``every-10-nmeas1``."""
        return f"{self.keyframes}-nmeas{self.n_measurement}"


def _is_scene_dir(path: Path) -> bool:
    return path.is_dir() and ((path / "poses.txt").is_file() or (path / "images").is_dir())


def _subdirs(path: Path) -> list[Path]:
    return sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))


def discover_scenes(
    root: str | os.PathLike, datasets: Sequence[str] | None = None, *, exclude: Iterable[str | os.PathLike] = ()
) -> list[SceneRef]:
    """List the scenes under ``ROOT/DATASET/SCENE``.

    A dataset is a folder directly under ``root`` (not hidden, not ``indices/``, not one of ``exclude``) holding at
    least one scene folder; a scene folder is one with a ``poses.txt`` or an ``images/`` folder. Symlinks are
    followed. Scenes are only located here; :func:`videomvs.data.scene.load_scene` validates them.

    Args:
        root: the suite root.
        datasets: only these dataset folder names, in this order (default: all, sorted by name).
        exclude: folders to skip (e.g. the output folder when it lies inside ``root``).

    Returns:
        The scenes, grouped by dataset, sorted by scene name within a dataset.

    Raises:
        SuiteError: ``root`` is missing, is itself a scene or a dataset folder, holds no scene, or a requested
            dataset is missing or empty.
    """
    root = Path(root)
    if not root.is_dir():
        raise SuiteError(f"{root}: suite root folder does not exist (expected ROOT/DATASET/SCENE/)")
    if _is_scene_dir(root):
        raise SuiteError(f"{root} is a scene folder; pass the folder two levels up (ROOT in ROOT/DATASET/SCENE/)")
    skip = {Path(p).resolve() for p in exclude}
    candidates = [p for p in _subdirs(root) if p.name != INDICES_DIR and p.resolve() not in skip]
    found: dict[str, list[SceneRef]] = {}
    for ds in candidates:
        scenes = [SceneRef(ds.name, sc.name, sc) for sc in _subdirs(ds) if _is_scene_dir(sc)]
        if scenes:
            found[ds.name] = scenes
    if not found and any(_is_scene_dir(p) for p in candidates):
        raise SuiteError(
            f"{root}: its sub-folders are scenes, so it looks like a dataset folder; pass its parent as ROOT "
            "(expected ROOT/DATASET/SCENE/)"
        )
    if datasets:
        missing = [d for d in datasets if d not in found]
        if missing:
            have = ", ".join(found) or "none"
            raise SuiteError(f"{root}: no scenes for dataset(s) {', '.join(missing)} (datasets found: {have})")
        order = list(dict.fromkeys(datasets))
    else:
        order = list(found)
    if not order:
        raise SuiteError(f"{root}: no scene folders found (expected ROOT/DATASET/SCENE/ with images/ and poses.txt)")
    return [ref for name in order for ref in found[name]]


def find_index_file(root: str | os.PathLike, ref: SceneRef, n_measurement: int) -> Path:
    """The official keyframe index file of a scene.

    Looks for ``ROOT/indices/keyframe+DATASET+SCENE+nmeas+N`` (DATASET and SCENE are the folder names, the
    official test scripts' rule); failing that, for exactly one ``SCENE/indices/keyframe+*+nmeas+N`` inside the
    scene folder (how ``shared/data/hololens-000`` ships its files).

    Raises:
        SceneError: no such file, or several candidates inside the scene folder.
    """
    primary = Path(root) / INDICES_DIR / index_file_name(ref.dataset, ref.scene, n_measurement)
    if primary.is_file():
        return primary
    local_dir = ref.path / INDICES_DIR
    local = sorted(local_dir.glob(f"keyframe+*+nmeas+{n_measurement}")) if local_dir.is_dir() else []
    local = [p for p in local if p.is_file()]
    if len(local) == 1:
        return local[0]
    if len(local) > 1:
        raise SceneError(
            f"{local_dir}: {len(local)} index files match keyframe+*+nmeas+{n_measurement} "
            f"({', '.join(p.name for p in local)}); put the right one at {primary}"
        )
    raise SceneError(
        f"{ref.label}: no keyframe index file with {n_measurement} measurement frame(s): expected {primary} "
        f"(or a single {local_dir}/keyframe+*+nmeas+{n_measurement})"
    )


def every_k_lines(
    world_T_cam: np.ndarray, names: Sequence[str], k: int, n_measurement: int, *, lost_after: int = LOST_AFTER
) -> list[str]:
    """Index lines of the "every K-th frame" selection (paper Table 3; the official ``SimpleBuffer``).

    Walking the frames: a frame with a pose becomes a keyframe and the walk jumps K frames ahead; its measurement
    frames are the previous ``n_measurement`` keyframes (oldest first; fewer right after the start). The first
    keyframe (at the start, or after a loss of tracking) only opens the buffer and gives no line. A frame without
    a pose moves the walk one frame ahead; after more than ``lost_after`` such frames in a row the buffer is
    cleared and a ``TRACKING LOST`` line is written.

    Args:
        world_T_cam: ``(N, 4, 4)`` camera-to-world poses (non-finite = no pose).
        names: the N frame names.
        k: the step K ≥ 1; n_measurement: N ≥ 1.

    Returns:
        Lines ``"REF M1 … Mn"`` / ``"TRACKING LOST"``, in the format of the official index files.
    """
    poses = np.asarray(world_T_cam, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"world_T_cam must have shape (N, 4, 4), got {poses.shape}")
    if len(names) != len(poses):
        raise ValueError(f"{len(names)} names for {len(poses)} poses")
    if k < 1 or n_measurement < 1:
        raise ValueError(f"k and n_measurement must be at least 1, got {k} and {n_measurement}")
    buffer: deque[int] = deque(maxlen=n_measurement + 1)
    lines: list[str] = []
    lost = 0
    i = 0
    while i < len(poses):
        if np.isfinite(poses[i]).all():
            lost = 0
            buffer.append(i)
            if len(buffer) > 1:
                lines.append(index_line(names[i], [names[j] for j in list(buffer)[:-1]]))
            i += k
            continue
        lost += 1
        if lost > lost_after and buffer:
            buffer.clear()
            lines.append(TRACKING_LOST_LINE)
        i += 1
    return lines


# ----------------------------------------------------------------------------------------------------------------
# cache


def scene_fingerprint(scene) -> str:
    """Hex SHA-256 of what identifies a scene's input: image names, image size, ``poses.txt`` rows and ``K``.

    The image and depth bytes are not hashed (too slow for large datasets): replacing images under the same
    names needs ``--recompute``.
    """
    digest = hashlib.sha256()
    digest.update("\n".join(scene.names).encode())
    digest.update(repr(tuple(scene.image_size)).encode())
    digest.update(np.ascontiguousarray(scene.world_T_cam, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(scene.K, dtype=np.float64).tobytes())
    return digest.hexdigest()


@dataclass(frozen=True)
class SuiteOptions:
    """Settings shared by all scenes (see the ``evaluate-suite`` options)."""

    network_size: tuple[int, int] = (320, 256)
    crop: bool = False
    device: str = "cpu"
    dtype: str = "float32"
    """A resolved ``--dtype`` (``float32``, ``float32-exact``, ``float64``, ``bfloat16``; the command resolves
    ``auto``), part of the cache key."""
    max_frames: int | None = None
    min_depth: float = 0.5
    max_depth: float | None = None
    score_at: str = "network"
    recompute: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if self.score_at not in SCORE_AT:
            raise ConfigError(f"score_at must be one of {', '.join(SCORE_AT)}, got {self.score_at!r}")
        if self.score_at == "full" and self.crop:
            raise ConfigError("scoring at the full ground-truth resolution needs uncropped predictions (no --crop)")


@dataclass
class ScenePredictions:
    """The predicted keyframes of one scene and setting.

    Attributes:
        names: P keyframe names; frame_index: (P,) int64 frame indices in the scene.
        depth: (P, h, w) float32 metres at network resolution.
        measurement_index: (P, M) int64 measurement frame indices, −1 padded.
        from_cache: whether they were read from the cache.
    """

    names: list[str]
    frame_index: np.ndarray
    depth: np.ndarray
    measurement_index: np.ndarray
    from_cache: bool = False


def cache_key(
    *, weights_sha256: str, network: str, setting: Setting, options: SuiteOptions, scene, index_text: str | None
) -> dict[str, Any]:
    """Everything the predictions of a scene depend on (the cache file is named by its hash)."""
    from videomvs import __version__

    return {
        "cache_version": CACHE_VERSION,
        "videomvs": __version__,
        "weights_sha256": weights_sha256,
        "network": network,
        "keyframes": setting.keyframes,
        "n_measurement": setting.n_measurement,
        "network_size": list(options.network_size),
        "crop": options.crop,
        "dtype": options.dtype,
        "device": options.device,
        "max_frames": options.max_frames,
        "scene": scene_fingerprint(scene),
        "index_lines_sha256": None if index_text is None else hashlib.sha256(index_text.encode()).hexdigest(),
    }


def cache_path(cache_dir: Path, ref: SceneRef, setting: Setting, key: dict[str, Any]) -> Path:
    """``cache_dir/DATASET/SCENE/SETTING-HASH16.npz``."""
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return Path(cache_dir) / ref.dataset / ref.scene / f"{setting.label}-{digest}.npz"


def load_cached(path: Path, key: dict[str, Any]) -> ScenePredictions | None:
    """The cached predictions at ``path`` if the file exists, is readable and was made with ``key``; else None."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if json.loads(str(data["key"])) != key:
                return None
            names = [str(n) for n in data["names"]]
            frame_index = data["frame_index"].astype(np.int64)
            depth = data["depth"].astype(np.float32)
            measurement = data["measurement_index"].astype(np.int64)
    except Exception:  # a damaged cache file is recomputed, never trusted
        return None
    p = len(names)
    if frame_index.shape != (p,) or depth.ndim != 3 or len(depth) != p:
        return None
    if measurement.ndim != 2 or len(measurement) != p:
        return None
    return ScenePredictions(names, frame_index, depth, measurement, from_cache=True)


def save_cached(path: Path, key: dict[str, Any], preds: ScenePredictions) -> None:
    """Write predictions and their key to the cache (atomically)."""
    from videomvs.io_utils import save_npz_atomic

    save_npz_atomic(
        path,
        key=np.array(json.dumps(key, sort_keys=True)),
        names=np.array(preds.names, dtype=str),
        frame_index=preds.frame_index.astype(np.int64),
        depth=preds.depth.astype(np.float32),
        measurement_index=preds.measurement_index.astype(np.int64),
    )


# ----------------------------------------------------------------------------------------------------------------
# predicting and scoring one scene


@dataclass
class ScenePlan:
    """A validated scene with, for index-driven settings, the index lines to predict."""

    ref: SceneRef
    setting: Setting
    scene: Any  # videomvs.data.scene.Scene
    index_lines: list[list[str] | None] | None
    index_text: str | None
    index_source: str | None


def plan_scene(root: Path, ref: SceneRef, setting: Setting, options: SuiteOptions, scene=None) -> ScenePlan:
    """Validate a scene (with ground truth) and work out the keyframe lines of ``setting``.

    For ``indices``, the lines of the scene's index file are checked against all of its image names, then only
    those lines whose frames are all among the first ``max_frames`` frames are kept.

    Raises:
        SceneError: a malformed scene, a scene without ``depth/``, a missing or malformed index file.
    """
    from videomvs.data.scene import load_scene

    if scene is None:
        scene = load_scene(ref.path, require_depth=True, check_files=False, max_frames=options.max_frames)
    if setting.keyframes == "online":
        return ScenePlan(ref, setting, scene, None, None, None)
    if setting.every is not None:
        text_lines = every_k_lines(scene.world_T_cam, scene.names, setting.every, setting.n_measurement)
        source = f"every {setting.every}th frame"
    else:
        path = find_index_file(root, ref, setting.n_measurement)
        try:
            text_lines = path.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise SceneError(f"{path}: cannot read the keyframe index file ({exc})") from None
        if options.max_frames is not None:
            full = load_scene(ref.path, require_depth=True, check_files=False)
            parse_index_lines(text_lines, full.names, str(path))  # report bad names against the whole scene
            kept = set(scene.names)
            text_lines = [
                line for line in text_lines
                if line.strip() and (line.strip() == TRACKING_LOST_LINE or all(n in kept for n in line.split()))
            ]
        source = str(path)
    parsed = parse_index_lines(text_lines, scene.names, source)
    text = index_text(line.strip() for line in text_lines if line.strip())
    return ScenePlan(ref, setting, scene, parsed, text, source)


def predict_plan(model, plan: ScenePlan, options: SuiteOptions) -> ScenePredictions:
    """Run the online predictor over a planned scene (a fresh predictor: no state carries across scenes)."""
    from videomvs.online import OnlineDepthPredictor, predict_scene

    scene = plan.scene
    predictor = OnlineDepthPredictor(
        model, scene.K, scene.image_size, network_size=options.network_size, n_measurement=plan.setting.n_measurement,
        crop=options.crop, device=options.device, dtype=options.dtype,
    )
    preds = list(predict_scene(predictor, scene, index_lines=plan.index_lines, max_frames=options.max_frames,
                               progress=options.progress))
    w, h = options.network_size
    width = max([len(p.measurement_indices) for p in preds] + [1])
    measurement = np.full((len(preds), width), -1, dtype=np.int64)
    for row, p in enumerate(preds):
        measurement[row, : len(p.measurement_indices)] = p.measurement_indices
    return ScenePredictions(
        names=[p.name or scene.names[p.index] for p in preds],
        frame_index=np.array([p.index for p in preds], dtype=np.int64),
        depth=(np.stack([p.depth_hw for p in preds]) if preds else np.zeros((0, h, w))).astype(np.float32),
        measurement_index=measurement,
    )


@dataclass
class SceneResult:
    """The scores of one scene under one setting.

    Attributes:
        per_frame: one dict per predicted keyframe: ``index``, ``name`` and the eight metrics (NaN when the keyframe
            has no valid ground truth).
        mean: the scene's mean of each metric over its scored keyframes.
        n_keyframes / n_scored: predicted keyframes / keyframes with valid ground truth.
    """

    ref: SceneRef
    setting: Setting
    per_frame: list[dict[str, Any]]
    mean: dict[str, float]
    n_keyframes: int
    n_scored: int
    from_cache: bool = False


def score_scene(plan: ScenePlan, preds: ScenePredictions, options: SuiteOptions) -> SceneResult:
    """Score each predicted keyframe against the scene's ground truth (:func:`videomvs.metrics.depth_metrics`).

    With ``options.score_at == "network"`` the ground truth is first cropped and nearest-resized to the network
    resolution (:meth:`videomvs.data.preprocess.Preprocessor.depth`), as the official evaluation; with ``"full"``
    the prediction is nearest-upsampled to the ground truth instead.
    """
    from videomvs.data.preprocess import Preprocessor

    scene = plan.scene
    to_network = None
    if options.score_at == "network":
        to_network = Preprocessor(scene.K, scene.image_size, options.network_size, crop=options.crop).depth
    per_frame = []
    for name, index, depth_hw in zip(preds.names, preds.frame_index, preds.depth):
        gt_hw = scene.depth(int(index))
        if to_network is not None:
            gt_hw = to_network(gt_hw)
        try:
            metrics = depth_metrics(depth_hw, gt_hw, min_depth=options.min_depth, max_depth=options.max_depth)
        except ValueError as exc:
            raise SuiteError(f"{plan.ref.label}, keyframe {name}: cannot be scored ({exc})") from None
        per_frame.append({"index": int(index), "name": name, **metrics})
    n_scored = sum(1 for f in per_frame if not math.isnan(f["abs"]))
    return SceneResult(plan.ref, plan.setting, per_frame, mean_metrics(per_frame), len(per_frame), n_scored,
                       preds.from_cache)


# ----------------------------------------------------------------------------------------------------------------
# the whole suite


@dataclass
class SuiteResult:
    """Everything a suite run produced: the scene results per setting and the written files."""

    by_setting: dict[Setting, list[SceneResult]] = field(default_factory=dict)
    files: dict[str, Path] = field(default_factory=dict)
    n_cached: int = 0
    n_predicted: int = 0


def run_suite(
    root: str | os.PathLike,
    out: str | os.PathLike,
    *,
    weights_path: Path,
    network: str,
    settings: Sequence[Setting],
    options: SuiteOptions,
    datasets: Sequence[str] | None = None,
    cache_dir: str | os.PathLike | None = None,
    model=None,
    log: Callable[[str], None] = logger.info,
) -> SuiteResult:
    """Evaluate every scene under ``root`` with every setting and write the tables and plots into ``out``.

    Every scene and index file is validated before anything is predicted or written. Predictions are cached per
    scene and setting in ``cache_dir`` (default ``out/cache``) under a key of the weights file's SHA-256, the
    settings and the scene's fingerprint; a rerun with the same key reads them back (``options.recompute`` forces
    a new prediction).

    Args:
        root: ``ROOT`` of ``ROOT/DATASET/SCENE``.
        out: output folder: ``out/SETTING/{table1,scenes}.{md,csv}``, ``frames.csv``, ``abs_rel.png``,
            ``out/study.{md,csv}``, ``out/suite.json``.
        weights_path, network: the weights file and its network (``pair``/``fusion``).
        settings: the settings to run (at least one).
        options: shared options.
        datasets: only these dataset folders (default: all).
        model: an already loaded network (default: loaded from ``weights_path`` when first needed).
        log: where progress lines go (default: the ``videomvs`` logger, INFO; the command passes ``print``).

    Raises:
        SuiteError, SceneError, WeightsError: bad input, before any output is written.
    """
    from videomvs.data.scene import load_scene

    root, out = Path(root), Path(out)
    cache_dir = Path(cache_dir) if cache_dir is not None else out / "cache"
    if not settings:
        raise ConfigError("at least one setting (keyframe selection × measurement frames) is needed")
    settings = list(dict.fromkeys(settings))
    refs = discover_scenes(root, datasets, exclude=[out])

    # 1. validate everything up front
    scenes = {ref: load_scene(ref.path, require_depth=True, check_files=False, max_frames=options.max_frames)
              for ref in refs}
    plans = {(s, ref): plan_scene(root, ref, s, options, scene=scenes[ref]) for s in settings for ref in refs}
    weights_sha = sha256_file(weights_path)

    # 2. predict (or read back) and score
    result = SuiteResult()
    _predict_and_score(result, settings, refs, plans, cache_dir=cache_dir, weights_path=weights_path,
                       weights_sha=weights_sha, network=network, options=options, model=model, log=log)

    # 3. tables and plots
    _write_suite_outputs(result, root, out, weights_path=weights_path, weights_sha=weights_sha, network=network,
                         settings=settings, refs=refs, plans=plans, options=options)
    return result


def _predict_and_score(result: SuiteResult, settings: Sequence[Setting], refs: Sequence[SceneRef],
                       plans: dict[tuple[Setting, SceneRef], ScenePlan], *, cache_dir: Path, weights_path: Path,
                       weights_sha: str, network: str, options: SuiteOptions, model, log) -> None:
    """Predict (or read back from the cache) and score every scene with every setting, into ``result``.

    Args:
        result: filled in place (``by_setting``, ``n_cached``, ``n_predicted``).
        settings, refs, plans: the settings, the scenes and their plans (:func:`plan_scene`).
        cache_dir: the prediction cache; weights_path, weights_sha, network: the weights and their SHA-256.
        options: shared options; model: an already loaded network, or None (loaded when first needed).
        log: where progress lines go.
    """
    from videomvs.log import progress as progress_bar

    bar = progress_bar(total=len(plans), desc="scenes", unit="scene", disable=not options.progress)
    for setting in settings:
        result.by_setting[setting] = []
        for ref in refs:
            plan = plans[(setting, ref)]
            key = cache_key(weights_sha256=weights_sha, network=network, setting=setting, options=options,
                            scene=plan.scene, index_text=plan.index_text)
            path = cache_path(cache_dir, ref, setting, key)
            preds = None if options.recompute else load_cached(path, key)
            if preds is None:
                if model is None:
                    from videomvs.models.inference import full_dtype, torch_dtype
                    from videomvs.weights import load_weights

                    dtype = full_dtype(torch_dtype(options.dtype))
                    model = load_weights(weights_path, network=network, device=options.device, dtype=dtype)
                bar.set_postfix_str(f"{setting.label} {ref.label}")
                preds = predict_plan(model, plan, options)
                save_cached(path, key, preds)
                result.n_predicted += 1
            else:
                result.n_cached += 1
            scene_result = score_scene(plan, preds, options)
            result.by_setting[setting].append(scene_result)
            bar.update(1)
            log(f"{setting.label} {ref.label}: {scene_result.n_keyframes} keyframes"
                f" ({'cached' if preds.from_cache else 'predicted'}), abs-rel {_fmt(scene_result.mean['abs_rel'])}")
    bar.close()


def _write_suite_outputs(result: SuiteResult, root: Path, out: Path, *, weights_path: Path, weights_sha: str,
                         network: str, settings: Sequence[Setting], refs: Sequence[SceneRef],
                         plans: dict[tuple[Setting, SceneRef], ScenePlan], options: SuiteOptions) -> None:
    """Write the per-setting tables and plots, ``study.{md,csv}`` and ``suite.json`` into ``out``; their paths go
    into ``result.files``.

    Args:
        result: the scored scenes (:func:`_predict_and_score`); its ``files`` are filled in.
        root, out: the suite's root and output folder.
        weights_path, weights_sha, network: the weights, their SHA-256 and network.
        settings, refs, plans: the settings, the scenes and their plans.
        options: shared options.
    """
    from videomvs.io_utils import write_json_atomic, write_text_atomic

    for setting, results in result.by_setting.items():
        for kind, path in write_setting_outputs(out / setting.label, setting, results).items():
            result.files[f"{setting.label}/{kind}"] = path
    s_md, s_csv = study_tables(result.by_setting)
    write_text_atomic(out / "study.md", "# Settings compared (keyframes of all datasets pooled)\n\n" + s_md)
    write_text_atomic(out / "study.csv", s_csv)
    result.files["study_md"] = out / "study.md"
    result.files["study_csv"] = out / "study.csv"
    write_json_atomic(out / "suite.json", {
        "root": str(root),
        "weights": str(weights_path),
        "weights_sha256": weights_sha,
        "network": network,
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in options.__dict__.items()},
        "settings": [s.label for s in settings],
        "averaging": "pooled over keyframes: each scored keyframe of a dataset weighs the same",
        "scenes": [
            {"dataset": ref.dataset, "scene": ref.scene, "path": str(ref.path),
             "index_files": {s.label: plans[(s, ref)].index_source for s in settings if s.keyframes == "indices"}}
            for ref in refs
        ],
    })
    result.files["suite_json"] = out / "suite.json"
