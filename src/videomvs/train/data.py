"""Training data: frame sources, sample crawling by pose distance, datasets with augmentation, the data order.

**Sources** give posed RGB-D frames: :class:`SceneFolderSource` (a scene folder in the project's layout, e.g. a
converted dataset; folders are listed by a split file, :func:`read_split`) and :class:`SyntheticSource` (a
:class:`videomvs.synthetic.SyntheticScene` rendered on the fly, in memory, with an LRU frame cache).

**Samples** are chosen as the official pipeline does (``docs/training.md``):

* pairs (:func:`crawl_pairs`): passes over the sequence with threshold multipliers 1.0 (forward), 0.666
  (backward), 1.5 (forward); in each pass every frame looks for a partner first among earlier frames, then among
  later ones, with pose distance in ``[m·0.125, m·0.325]`` and translation ≥ 0.05 m, loosening the thresholds by
  ×/÷1.1 when it finds none; a pair and a measurement frame are used once.
* subsequences (:func:`crawl_subsequences`): ten passes (multipliers 1.0, 0.666, 1.5, 0.8, 1.25, alternately
  forward and backward, start offsets 0…9 mod ``crawl_step``); from every ``crawl_step``-th start frame the
  subsequence grows greedily by the next frame whose pose distance to the previous chosen frame is in
  ``[m·0.125, m·0.325]`` with translation ≥ 0.5·m·0.125, never reusing a consecutive pair and no frame more than
  twice; subsequences that run off the end are dropped.

**Augmentation** (:class:`TrainingDataset`, training only): random reversal of the frame order; a random
geometric scale factor from ``[0.666, 1.5]`` (or, for half of the samples, ``[0.8, 1.25]``) narrowed to
``[0.25/min_gt, 20/max_gt]`` so the scaled ground truth stays inside the plane range, multiplied into the depths
and the pose translations; colour jitter (gamma, contrast ×[0.8, 1.2], brightness ±0.03, random order, the same for
all frames, only for images of mean grey level in (55, 200)). Each sample's randomness comes from
``numpy.random.default_rng([seed, epoch, index])``: the data are the same for any number of workers, processes
and for resumed runs.

**Order** (:class:`StreamBatchSampler`): batch ``k`` of the run is batch ``k mod n`` of epoch ``k div n`` of a
per-epoch permutation (seeded by ``[seed, epoch]``), split between the processes of a distributed run.
"""

from __future__ import annotations

import itertools
import math
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Iterator, Protocol, Sequence

import numpy as np
import torch

from videomvs.data.preprocess import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB, RGB_SCALE, Preprocessor
from videomvs.errors import ConfigError, SceneError
from videomvs.keyframes import pose_distance_np

PAIR_PASSES: tuple[tuple[float, bool], ...] = ((1.0, False), (0.666, True), (1.5, False))
"""(threshold multiplier, backward) of the pair crawl passes (official ``crawl_subprocess_short``)."""

SUBSEQUENCE_PASSES: tuple[tuple[int, float, bool], ...] = (
    (0, 1.0, False), (1, 0.666, True), (2, 1.5, False), (3, 0.8, True), (4, 1.25, False),
    (5, 1.0, True), (6, 0.666, False), (7, 1.5, True), (8, 0.8, False), (9, 1.25, True),
)
"""(start offset before ``mod crawl_step``, threshold multiplier, backward) of the subsequence crawl passes
(official ``crawl_subprocess_long``)."""

PAIR_EDGE_FRAMES = 5
"""The pair crawl never picks partners among the first/last 5 frames' search limits (official)."""

LOOSEN_FACTOR = 1.1
"""Pair crawl: thresholds are divided/multiplied by this when a frame finds no partner."""

SUBSEQUENCE_MAX_USES = 2
"""A frame takes part in at most this many subsequences (official usage threshold 1, checked with ``<=``)."""

COLOR_JITTER_GREY_RANGE = (55.0, 200.0)
"""Colour jitter is applied only when the sample's mean grey level (0–255) is strictly inside this range."""


# ---------------------------------------------------------------------------------------------------------------
# sources


class FrameSource(Protocol):
    """A posed RGB-D sequence: ``name``, ``world_T_cam`` (N, 4, 4) float64, ``K_33`` (3, 3), ``image_size`` (w, h),
    and ``frame(i) -> (image_hw3 uint8 RGB, depth_hw float32 metres)``."""

    name: str
    world_T_cam: np.ndarray
    K_33: np.ndarray
    image_size: tuple[int, int]

    def frame(self, i: int) -> tuple[np.ndarray, np.ndarray]: ...


class SceneFolderSource:
    """A scene folder (``images/``, ``depth/``, ``poses.txt``, ``K.txt``) read lazily frame by frame.

    Args:
        path: the scene folder; it must have ground-truth depth.
        check_files: decode every file up front (slow for big datasets; converted scenes were validated already).
    Raises:
        SceneError: the folder is malformed or lacks depth.
    """

    def __init__(self, path: str | os.PathLike, *, check_files: bool = False) -> None:
        from videomvs.data.scene import load_scene

        self.scene = load_scene(path, require_depth=True, check_files=check_files)
        self.name = str(self.scene.root)
        self.world_T_cam = self.scene.world_T_cam
        self.K_33 = self.scene.K
        self.image_size = self.scene.image_size

    def __len__(self) -> int:
        return len(self.scene)

    def frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``i``: (H, W, 3) uint8 RGB and (H, W) float32 depth in metres."""
        image = self.scene.image(i)
        depth = self.scene.depth(i)
        if image.shape[:2] != depth.shape[:2]:
            raise SceneError(
                f"{self.scene.depth_paths[i]}: depth is {depth.shape[1]}x{depth.shape[0]} but its image is "
                f"{image.shape[1]}x{image.shape[0]}"
            )
        if (image.shape[1], image.shape[0]) != tuple(self.image_size):
            raise SceneError(
                f"{self.scene.image_paths[i]}: image is {image.shape[1]}x{image.shape[0]}, expected "
                f"{self.image_size[0]}x{self.image_size[1]} like the scene's first image"
            )
        return image, depth


class SyntheticSource:
    """A synthetic scene (``videomvs.synthetic``) rendered on demand; frames are cached in memory (LRU, at most
    ``cache_frames`` frames per process over all sources together).

    Only the poses and intrinsics are kept after construction: the scene object (meshes, textures: about 0.1 GB for
    a rooms scene) is built again, in each process, when a frame is first rendered there, so a process that only
    samples (the trainer's main process with data workers) holds none. At most :attr:`max_live_scenes` scene
    objects stay alive per process (least recently used are dropped; 0: no limit); rendering is a pure function of
    the configuration, so rebuilding changes no frame. With an on-disk frame cache the poses and intrinsics are
    stored there too, so a scene whose frames are all cached is never built.

    Args:
        config: a :class:`videomvs.synthetic.SyntheticConfig`.
        cache_frames: frames kept in memory by the process, over all sources together (0: this source caches
            none). A frame is about 0.57 MB at 320x256; a limit per source would grow with the number of scenes.
        frame_cache: a folder of rendered frames on disk (:mod:`videomvs.train.frame_cache`) read before rendering
            and written after it (None: none).
    """

    max_live_scenes: ClassVar[int] = 0
    """Scene objects kept alive per process (``--data.live-scenes``; 0: all)."""
    _live: ClassVar[OrderedDict[int, "SyntheticSource"]] = OrderedDict()
    _frames: ClassVar[OrderedDict[tuple[int, int], tuple[np.ndarray, np.ndarray]]] = OrderedDict()
    """The process's in-memory frames of all sources, keyed by (source token, frame index); least recent first."""
    _tokens: ClassVar[itertools.count] = itertools.count()

    def __init__(self, config, *, cache_frames: int = 2048,
                 frame_cache: str | os.PathLike | None = None) -> None:  # config: SyntheticConfig
        self.config = config
        self._scene = None
        self.name = f"synthetic(seed={config.seed})"
        self._disk = None
        if frame_cache is not None:
            from videomvs.train.frame_cache import FrameCache

            self._disk = FrameCache(frame_cache, config)
        cameras = self._disk.load_cameras() if self._disk is not None else None
        if cameras is None:
            from videomvs.synthetic import SyntheticScene

            scene = SyntheticScene(config)
            cameras = (np.asarray(scene.world_T_cam, dtype=np.float64), np.asarray(scene.K_33, dtype=np.float64))
            del scene
            if self._disk is not None:
                self._disk.store_cameras(*cameras)
        self.world_T_cam, self.K_33 = cameras
        self.image_size = (int(config.width), int(config.height))
        self.cache_frames = int(cache_frames)
        self._token = next(SyntheticSource._tokens)

    def __len__(self) -> int:
        return len(self.world_T_cam)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_scene"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._token = next(SyntheticSource._tokens)  # a copy in another process: its own key in that process

    def frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``i``: (H, W, 3) uint8 RGB and (H, W) float32 depth in metres."""
        key, frames = (self._token, i), SyntheticSource._frames
        if key in frames:
            frames.move_to_end(key)
            return frames[key]
        out = self._disk.load(i) if self._disk is not None else None
        if out is None:
            out = self._render(i)
            if self._disk is not None:
                self._disk.store(i, *out)
        if self.cache_frames > 0:
            frames[key] = out
            while len(frames) > self.cache_frames:
                frames.popitem(last=False)
        return out

    def cached_on_disk(self, i: int) -> bool:
        """Whether frame ``i`` is in the on-disk frame cache (False without one)."""
        return self._disk is not None and self._disk.path(i).is_file()

    def _render(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        if self._scene is None:
            from videomvs.synthetic import SyntheticScene

            self._scene = SyntheticScene(self.config)
        if SyntheticSource.max_live_scenes > 0:  # without a limit nothing is registered: a source owns its scene
            live = SyntheticSource._live
            live[id(self)] = self
            live.move_to_end(id(self))
            while len(live) > SyntheticSource.max_live_scenes:
                _, oldest = live.popitem(last=False)
                oldest._scene = None
        image, depth = self._scene.render(i)
        return np.ascontiguousarray(image), np.ascontiguousarray(depth, dtype=np.float32)


def read_split(path: str | os.PathLike, root: str | os.PathLike | None = None) -> list[Path]:
    """Scene folders listed in a split file.

    One scene per line; blank lines and text after ``#`` are ignored; relative entries resolve against ``root``
    (default: the split file's folder).

    Raises:
        ConfigError: the file is missing or empty, or a listed folder does not exist (file and line named).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"split file not found: {path}")
    base = Path(root) if root is not None else path.parent
    scenes: list[Path] = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        entry = line.split("#", 1)[0].strip()
        if not entry:
            continue
        folder = Path(entry) if Path(entry).is_absolute() else base / entry
        if not folder.is_dir():
            raise ConfigError(f"{path}, line {number}: scene folder {folder} does not exist")
        scenes.append(folder)
    if not scenes:
        raise ConfigError(f"{path}: lists no scenes")
    return scenes


# ---------------------------------------------------------------------------------------------------------------
# crawling


def _finite(world_T_cam: np.ndarray) -> np.ndarray:
    return np.isfinite(world_T_cam.reshape(len(world_T_cam), -1)).all(axis=1)


def is_valid_pair(
    world_T_a: np.ndarray, world_T_b: np.ndarray, min_distance: float, max_distance: float, min_translation: float
) -> bool:
    """Whether two finite poses are ``min_distance ≤ pose distance ≤ max_distance`` apart with translation
    ``≥ min_translation`` (the official ``is_valid_pair``; distance from :func:`videomvs.keyframes.pose_distance_np`)."""
    combined, _, t = pose_distance_np(world_T_a, world_T_b)
    return min_distance <= combined <= max_distance and t >= min_translation


def gather_pairs(
    world_T_cam: np.ndarray,
    used_pairs: set[tuple[int, int]],
    *,
    backward: bool,
    min_distance: float,
    max_distance: float,
    min_translation: float = 0.05,
) -> list[tuple[int, int]]:
    """One pass of the official pair crawl (``gather_pairs_train``); updates ``used_pairs`` (both orders).

    Walking the frames forwards (or backwards), each reference frame ``i`` searches a partner first among the
    frames behind it (down to the 5th from the start of the walk), then ahead of it (up to 5 frames before its
    end); a partner must not have been a partner before and the pair must be new. When neither search succeeds
    the thresholds are loosened (÷1.1, ×1.1) and the search repeated; after the second loosening the walk moves
    on (thresholds reset only when a pair is found).

    Args:
        world_T_cam: (N, 4, 4) camera-to-world poses (frames with non-finite poses are never chosen).
    Returns:
        ``(reference, measurement)`` index pairs in the order found.
    """
    n = len(world_T_cam)
    finite = _finite(world_T_cam)
    if backward:
        i, step, ahead_limit, behind_limit = n - 1, -1, PAIR_EDGE_FRAMES, n - PAIR_EDGE_FRAMES
    else:
        i, step, ahead_limit, behind_limit = 0, 1, n - PAIR_EDGE_FRAMES, PAIR_EDGE_FRAMES
    lo, hi = min_distance, max_distance
    used_measurements: set[int] = set()
    pairs: list[tuple[int, int]] = []
    look_ahead = False
    loosened = 0
    while 0 <= i < n:
        found = -1
        candidates = range(i + step, ahead_limit, step) if look_ahead else range(i - step, behind_limit, -step)
        if finite[i]:
            for j in candidates:
                if j in used_measurements or (i, j) in used_pairs or not finite[j]:
                    continue
                if is_valid_pair(world_T_cam[i], world_T_cam[j], lo, hi, min_translation):
                    found = j
                    break
        if found >= 0:
            pairs.append((i, found))
            used_pairs.add((i, found))
            used_pairs.add((found, i))
            used_measurements.add(found)
            lo, hi = min_distance, max_distance
            i += step
            look_ahead = False
            loosened = 0
        elif look_ahead:
            lo, hi = lo / LOOSEN_FACTOR, hi * LOOSEN_FACTOR
            look_ahead = False
            loosened += 1
            if loosened > 1:
                i += step
                loosened = 0
        else:
            look_ahead = True
    return pairs


def crawl_pairs(
    world_T_cam: np.ndarray,
    *,
    min_distance: float = 0.125,
    max_distance: float = 0.325,
    min_translation: float = 0.05,
    passes: Sequence[tuple[float, bool]] = PAIR_PASSES,
) -> list[tuple[int, int]]:
    """Training pairs of one sequence: :func:`gather_pairs` for each ``(multiplier, backward)`` pass, sharing the
    set of used pairs (the official ``crawl_subprocess_short``). The translation threshold is not multiplied."""
    used: set[tuple[int, int]] = set()
    out: list[tuple[int, int]] = []
    for multiplier, backward in passes:
        out += gather_pairs(
            world_T_cam, used, backward=backward, min_distance=multiplier * min_distance,
            max_distance=multiplier * max_distance, min_translation=min_translation,
        )
    return out


def crawl_subsequences(
    world_T_cam: np.ndarray,
    length: int = 8,
    *,
    min_distance: float = 0.125,
    max_distance: float = 0.325,
    translation_ratio: float = 0.5,
    crawl_step: int = 3,
    passes: Sequence[tuple[int, float, bool]] = SUBSEQUENCE_PASSES,
) -> list[tuple[int, ...]]:
    """Training subsequences of ``length`` frames in which each consecutive pair obeys the pose thresholds.

    The official ``crawl_subprocess_long``: for each ``(offset, multiplier, backward)`` pass, start frames are
    ``offset mod crawl_step`` + k·``crawl_step`` (from the end when backward); from a start frame used at most once
    so far, the walk takes the next frame (in the walking direction) that has been used at most once, does not repeat
    an already used consecutive pair and lies ``[m·min_distance, m·max_distance]`` from the last chosen frame with
    translation ≥ ``translation_ratio·m·min_distance``. Complete subsequences mark their frames and consecutive
    pairs used; walks that reach the end of the sequence are dropped.

    Returns:
        Tuples of ``length`` frame indices, in walking order.
    """
    if length < 2:
        raise ValueError(f"length must be >= 2, got {length}")
    n = len(world_T_cam)
    finite = _finite(world_T_cam)
    uses = np.zeros(n, dtype=np.int64)
    used_pairs: set[tuple[int, int]] = set()
    out: list[tuple[int, ...]] = []
    for offset, multiplier, backward in passes:
        offset = offset % crawl_step
        lo, hi = multiplier * min_distance, multiplier * max_distance
        min_t = multiplier * min_distance * translation_ratio
        if backward:
            starts = range(n - 1 - offset, length, -crawl_step)
        else:
            starts = range(offset, n - length + 1, crawl_step)
        direction = -1 if backward else 1
        for start in starts:
            if uses[start] >= SUBSEQUENCE_MAX_USES or not finite[start]:
                continue
            chosen = [start]
            j = start + direction
            while len(chosen) < length and 0 <= j < n:
                prev = chosen[-1]
                if (
                    uses[j] < SUBSEQUENCE_MAX_USES
                    and (prev, j) not in used_pairs
                    and finite[j]
                    and is_valid_pair(world_T_cam[prev], world_T_cam[j], lo, hi, min_t)
                ):
                    chosen.append(j)
                j += direction
            if len(chosen) < length:
                continue
            for a, b in zip(chosen[:-1], chosen[1:]):
                used_pairs.add((a, b))
                used_pairs.add((b, a))
            uses[chosen] += 1
            out.append(tuple(chosen))
    return out


@dataclass(frozen=True)
class Sample:
    """One training sample: frames ``indices`` (in order) of source number ``source``."""

    source: int
    indices: tuple[int, ...]


def crawl_samples(
    sources: Sequence[FrameSource],
    length: int,
    *,
    min_distance: float = 0.125,
    max_distance: float = 0.325,
    pair_min_translation: float = 0.05,
    translation_ratio: float = 0.5,
    crawl_step: int = 3,
    progress: bool = False,
) -> list[Sample]:
    """Samples of every source: pairs (:func:`crawl_pairs`) for ``length == 2``, else subsequences."""
    from videomvs.log import progress as progress_bar

    samples: list[Sample] = []
    for s, source in enumerate(progress_bar(sources, desc="crawling", unit="scene", disable=not progress,
                                    leave=False)):
        if length == 2:
            found = crawl_pairs(source.world_T_cam, min_distance=min_distance, max_distance=max_distance,
                                min_translation=pair_min_translation)
        else:
            found = crawl_subsequences(source.world_T_cam, length, min_distance=min_distance,
                                       max_distance=max_distance, translation_ratio=translation_ratio,
                                       crawl_step=crawl_step)
        samples += [Sample(s, tuple(int(i) for i in idx)) for idx in found]
    return samples


# ---------------------------------------------------------------------------------------------------------------
# augmentation


@dataclass(frozen=True)
class Augmentation:
    """Which training augmentations are on, and the geometric scale intervals."""

    color_jitter: bool = True
    random_reverse: bool = True
    scale_augmentation: bool = True
    scale_range: tuple[float, float] = (0.666, 1.5)
    scale_range_narrow: tuple[float, float] | None = (0.8, 1.25)


def scale_interval(
    min_gt: float, max_gt: float, interval: tuple[float, float], plane_min: float, plane_max: float
) -> tuple[float, float]:
    """``interval`` narrowed to ``[plane_min/min_gt, plane_max/max_gt]`` so every scaled ground-truth depth stays
    inside ``[plane_min, plane_max]``. When no factor can (the depth range is wider than the planes'), (1, 1)."""
    lo = max(interval[0], plane_min / min_gt)
    hi = min(interval[1], plane_max / max_gt)
    if lo > hi:
        return 1.0, 1.0
    return float(lo), float(hi)


def draw_scale(aug: Augmentation | None, rng: np.random.Generator, gt_range: tuple[float, float] | None,
               plane_range: tuple[float, float]) -> float:
    """The geometric scale factor of one sample (1 without scale augmentation).

    Half of the samples use ``aug.scale_range_narrow`` (when set), the others ``aug.scale_range``; the interval is
    narrowed with :func:`scale_interval` to keep ``gt_range`` (min, max valid ground-truth depth; None = no valid
    pixel) inside ``plane_range``, then the factor is drawn uniformly from it.
    """
    if aug is None or not aug.scale_augmentation:
        return 1.0
    interval = aug.scale_range
    if aug.scale_range_narrow is not None and rng.random() > 0.5:
        interval = aug.scale_range_narrow
    lo, hi = interval if gt_range is None else scale_interval(gt_range[0], gt_range[1], interval, *plane_range)
    return float(rng.uniform(lo, hi))


def color_jitter(images_lhw3: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random gamma ∈ [0.8, 1.2], contrast ×[0.8, 1.2] and brightness ±0.03 in random order, each clipped to [0, 1].

    Args:
        images_lhw3: (L, H, W, 3) float32 in [0, 1]; all frames get the same transform.
    Returns:
        The transformed copy.
    """
    gamma = rng.uniform(0.8, 1.2)
    contrast = rng.uniform(0.8, 1.2)
    brightness = rng.uniform(-0.03, 0.03)
    ops = [("gamma", gamma), ("contrast", contrast), ("brightness", brightness)]
    order = rng.permutation(3)
    out = images_lhw3.astype(np.float32, copy=True)
    for k in order:
        kind, value = ops[int(k)]
        if kind == "gamma":
            out = np.power(out, np.float32(value))
        elif kind == "contrast":
            out = out * np.float32(value)
        else:
            out = out + np.float32(value)
        out = np.clip(out, 0.0, 1.0)
    return out.astype(np.float32)


def normalize_rgb01(images_lhw3: np.ndarray) -> np.ndarray:
    """[0, 1] RGB → ImageNet-normalised float32, (L, H, W, 3) → (L, 3, H, W)."""
    mean = np.asarray(IMAGENET_MEAN_RGB, dtype=np.float32)
    std = np.asarray(IMAGENET_STD_RGB, dtype=np.float32)
    return np.ascontiguousarray(((images_lhw3 - mean) / std).transpose(0, 3, 1, 2), dtype=np.float32)


def denormalize_image(image_3hw: torch.Tensor) -> np.ndarray:
    """A normalised (3, H, W) network image back to (H, W, 3) uint8 RGB (for previews)."""
    mean = torch.tensor(IMAGENET_MEAN_RGB, dtype=torch.float32).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD_RGB, dtype=torch.float32).view(3, 1, 1)
    rgb = (image_3hw.detach().float().cpu() * std + mean).clamp(0, 1) * 255.0
    return rgb.round().to(torch.uint8).permute(1, 2, 0).numpy()


# ---------------------------------------------------------------------------------------------------------------
# dataset and order


class TrainingDataset(torch.utils.data.Dataset):
    """Preprocessed (and, for training, augmented) samples.

    ``dataset[(epoch, index)]`` (or ``dataset[index]`` = epoch 0) returns a dict of tensors:
    ``images`` (L, 3, H, W) normalised float32, ``depths`` (L, 1, H, W) float32 metres (0 = no value),
    ``world_T_cam`` (L, 4, 4) float32, ``K`` (3, 3) float32 at the network resolution, ``scale`` () the geometric
    scale factor, ``reversed`` () bool, ``source`` () and ``indices`` (L,) int64.

    Args:
        sources: frame sources.
        samples: samples over ``sources``.
        image_size: (width, height) of the network input.
        crop: centre-crop to the target aspect ratio before resizing.
        augmentation: training augmentations, or None (validation / overfitting: nothing random).
        plane_range: (min_depth, max_depth) of the depth planes, for the scale narrowing.
        seed: base seed of the per-sample randomness.
    """

    def __init__(
        self,
        sources: Sequence[FrameSource],
        samples: Sequence[Sample],
        image_size: tuple[int, int],
        *,
        crop: bool = True,
        augmentation: Augmentation | None = None,
        plane_range: tuple[float, float] = (0.25, 20.0),
        seed: int = 0,
    ) -> None:
        self.sources = list(sources)
        self.samples = list(samples)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.crop = bool(crop)
        self.augmentation = augmentation
        self.plane_range = (float(plane_range[0]), float(plane_range[1]))
        self.seed = int(seed)
        self._preprocessors: dict[int, Preprocessor] = {}

    def __len__(self) -> int:
        return len(self.samples)

    def preprocessor(self, source: int) -> Preprocessor:
        """The (cached) :class:`Preprocessor` of a source."""
        if source not in self._preprocessors:
            src = self.sources[source]
            self._preprocessors[source] = Preprocessor(src.K_33, src.image_size, self.image_size, crop=self.crop)
        return self._preprocessors[source]

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        import cv2

        epoch, index = (0, int(key)) if isinstance(key, (int, np.integer)) else (int(key[0]), int(key[1]))
        sample = self.samples[index]
        source = self.sources[sample.source]
        aug = self.augmentation
        rng = np.random.default_rng([self.seed, epoch, index])
        indices = list(sample.indices)
        reversed_ = bool(aug is not None and aug.random_reverse and rng.random() > 0.5)
        if reversed_:
            indices.reverse()
        pre = self.preprocessor(sample.source)
        width, height = self.image_size
        images, depths = [], []
        for i in indices:
            rgb, depth = source.frame(i)
            rgb = rgb[pre.crop_y : rgb.shape[0] - pre.crop_y, pre.crop_x : rgb.shape[1] - pre.crop_x]
            images.append(cv2.resize(rgb.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR))
            depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
            depths.append(pre.depth(depth))
        images_lhw3 = np.stack(images) / np.float32(RGB_SCALE)
        depths_lhw = np.stack(depths).astype(np.float32)
        poses = np.stack([source.world_T_cam[i] for i in indices]).astype(np.float64)

        valid = depths_lhw[depths_lhw > 0]
        gt_range = (float(valid.min()), float(valid.max())) if valid.size else None
        scale = draw_scale(aug, rng, gt_range, self.plane_range)
        if aug is not None and aug.color_jitter:
            grey = float(images_lhw3.mean()) * RGB_SCALE
            jittered = color_jitter(images_lhw3, rng)  # always draw, so the stream does not depend on the test
            if COLOR_JITTER_GREY_RANGE[0] < grey < COLOR_JITTER_GREY_RANGE[1]:
                images_lhw3 = jittered
        depths_lhw = depths_lhw * np.float32(scale)
        poses[:, :3, 3] *= scale
        return {
            "images": torch.from_numpy(normalize_rgb01(images_lhw3)),
            "depths": torch.from_numpy(np.ascontiguousarray(depths_lhw[:, None])),
            "world_T_cam": torch.from_numpy(poses.astype(np.float32)),
            "K": torch.from_numpy(np.asarray(pre.K_33, dtype=np.float32).copy()),
            "scale": torch.tensor(scale, dtype=torch.float32),
            "reversed": torch.tensor(reversed_),
            "source": torch.tensor(sample.source, dtype=torch.int64),
            "indices": torch.tensor(indices, dtype=torch.int64),
        }


class StreamBatchSampler(torch.utils.data.Sampler):
    """Endless batches of ``(epoch, index)`` keys, starting at batch ``start``; deterministic in the seed.

    Each epoch is a permutation of the samples (``numpy.random.default_rng([seed, epoch])``); in a run with
    ``world_size`` processes, process ``rank`` takes every ``world_size``-th sample of it, and every process has
    ``len(samples) // world_size // batch_size`` batches per epoch (the remainder is dropped). With
    ``repeat_batches = n`` only the first ``n`` batches of epoch 0 are served, over and over.

    Raises:
        ConfigError: fewer samples than one batch on every process.
    """

    def __init__(
        self,
        n_samples: int,
        batch_size: int,
        *,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        start: int = 0,
        repeat_batches: int = 0,
    ) -> None:
        self.n_samples = int(n_samples)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.start = int(start)
        self.batches_per_epoch = self.n_samples // self.world_size // self.batch_size
        if self.batches_per_epoch < 1:
            raise ConfigError(
                f"{self.n_samples} training samples are fewer than batch size {self.batch_size} × "
                f"{self.world_size} process(es); add data or lower --batch-size"
            )
        self.repeat_batches = int(repeat_batches)
        if self.repeat_batches > self.batches_per_epoch:
            raise ConfigError(
                f"--overfit-batches {self.repeat_batches} exceeds the {self.batches_per_epoch} batches of an epoch"
            )
        self._perm_epoch = -1
        self._perm: np.ndarray | None = None

    def _epoch_order(self, epoch: int) -> np.ndarray:
        if epoch != self._perm_epoch:
            perm = np.random.default_rng([self.seed, epoch]).permutation(self.n_samples)
            self._perm = perm[self.rank :: self.world_size][: self.batches_per_epoch * self.batch_size]
            self._perm_epoch = epoch
        assert self._perm is not None
        return self._perm

    def batch(self, k: int) -> list[tuple[int, int]]:
        """The keys of global batch number ``k``."""
        if self.repeat_batches:
            k = k % self.repeat_batches
        epoch, pos = divmod(k, self.batches_per_epoch)
        order = self._epoch_order(epoch)
        return [(epoch, int(i)) for i in order[pos * self.batch_size : (pos + 1) * self.batch_size]]

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        k = self.start
        while True:
            yield self.batch(k)
            k += 1


def worker_init(worker_id: int) -> None:
    """DataLoader worker setup: one torch thread, and python/numpy/torch seeded from the worker's torch seed."""
    import random

    torch.set_num_threads(1)
    seed = torch.initial_seed() % (2**32)
    random.seed(seed)
    np.random.seed(seed)


def evenly_spaced(samples: Sequence[Sample], count: int) -> list[Sample]:
    """At most ``count`` samples spread evenly over ``samples`` (all of them if there are fewer)."""
    if count <= 0 or len(samples) <= count:
        return list(samples)
    picks = np.linspace(0, len(samples) - 1, count).round().astype(int)
    return [samples[int(i)] for i in picks]


def build_sources(
    split: str | os.PathLike | None,
    root: str | os.PathLike | None,
    n_synthetic: int,
    synthetic_seed: int,
    *,
    synthetic_frames: int = 200,
    synthetic_size: tuple[int, int] = (320, 256),
    synthetic_objects: int | None = None,
    synthetic_texture_size: int = 256,
    synthetic_fps: float = 30.0,
    synthetic_world: str = "procedural",
    rooms_fraction: float = 0.5,
    synthetic_options: Sequence[str] = (),
    cache_frames: int = 2048,
    frame_cache: str | os.PathLike | None = None,
    live_scenes: int = 0,
    max_scenes: int | None = None,
    progress: bool = False,
) -> list[FrameSource]:
    """Scene folders of a split file followed by ``n_synthetic`` synthetic scenes (seeds ``synthetic_seed + i``).

    ``synthetic_world`` is "procedural", "rooms" or "mix"; with "mix", scene ``i`` comes from the rooms world when
    ``floor((i + 1)·rooms_fraction) > floor(i·rooms_fraction)``, so the two worlds interleave evenly at that ratio.
    ``synthetic_options`` names world options (:meth:`videomvs.synthetic.SyntheticConfig.with_options`);
    ``frame_cache`` is an on-disk folder of rendered frames (:mod:`videomvs.train.frame_cache`); ``live_scenes``
    sets :attr:`SyntheticSource.max_live_scenes` for this process (and the data workers it forks).
    """
    from videomvs.log import progress as progress_bar

    sources: list[FrameSource] = []
    if split is not None:
        folders = read_split(split, root)
        if max_scenes is not None:
            folders = folders[:max_scenes]
        for folder in progress_bar(folders, desc="reading scenes", unit="scene", disable=not progress, leave=False):
            sources.append(SceneFolderSource(folder))
    if n_synthetic:
        from videomvs.synthetic import SyntheticConfig

        SyntheticSource.max_live_scenes = int(live_scenes)
        count = n_synthetic if max_scenes is None else min(n_synthetic, max_scenes)
        from videomvs.synthetic.world_registry import get_world

        worlds = [scene_world(synthetic_world, i, rooms_fraction) for i in range(count)]
        for name in dict.fromkeys(worlds):
            get_world(name).check_available()  # fails early, naming the packages, when the assets are missing
        for i in progress_bar(range(count), desc="generating synthetic scenes", unit="scene",
                              disable=not progress, leave=False):
            cfg = SyntheticConfig(seed=synthetic_seed + i, world=worlds[i], n_frames=synthetic_frames,
                                  width=synthetic_size[0], height=synthetic_size[1], n_objects=synthetic_objects,
                                  texture_size=synthetic_texture_size, fps=synthetic_fps)
            if synthetic_options:
                cfg = cfg.with_options(tuple(synthetic_options))
            sources.append(SyntheticSource(cfg, cache_frames=cache_frames, frame_cache=frame_cache))
    return sources


def source_options(d, progress: bool = False) -> dict:  # d: videomvs.train.config.DataConfig
    """The keyword arguments of :func:`build_sources` that a :class:`DataConfig` sets (all but the split, root,
    count and seed, which differ between the training and the validation sources)."""
    from videomvs.config_utils import parse_size

    return dict(synthetic_frames=d.synthetic_frames,
                synthetic_size=parse_size(d.synthetic_size, "--data.synthetic-size", multiple=1),
                synthetic_objects=d.synthetic_objects, synthetic_texture_size=d.synthetic_texture_size,
                synthetic_fps=d.synthetic_fps, synthetic_world=d.world, rooms_fraction=d.rooms_fraction,
                cache_frames=d.cache_frames, frame_cache=d.frame_cache, live_scenes=d.live_scenes,
                synthetic_options=tuple(d.synthetic_options),
                max_scenes=d.max_scenes, progress=progress)


def crawl_options(d, progress: bool = False) -> dict:  # d: videomvs.train.config.DataConfig
    """The keyword arguments of :func:`crawl_samples` that a :class:`DataConfig` sets (all but the length)."""
    return dict(min_distance=d.min_pose_distance, max_distance=d.max_pose_distance,
                pair_min_translation=d.pair_min_translation, translation_ratio=d.subsequence_translation_ratio,
                crawl_step=d.crawl_step, progress=progress)


def scene_world(world: str, i: int, rooms_fraction: float) -> str:
    """The world of synthetic scene ``i`` for ``--data.world`` (see :func:`build_sources`)."""
    if world != "mix":
        return world
    return "rooms" if math.floor((i + 1) * rooms_fraction) > math.floor(i * rooms_fraction) else "procedural"


def samples_summary(samples: Sequence[Sample], sources: Sequence[FrameSource]) -> str:
    """``"N samples from M scenes"``."""
    used = len({s.source for s in samples})
    return f"{len(samples)} samples from {used} of {len(sources)} scene(s)"

