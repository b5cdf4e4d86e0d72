"""Online depth prediction on a posed video stream, exactly the way DeepVideoMVS runs its networks.

:class:`OnlineDepthPredictor` takes one frame at a time (image + camera-to-world pose). It runs the keyframe
buffer (:mod:`videomvs.keyframes`); for every new keyframe it computes the FPN features once and keeps the
half-resolution ones in the buffer, builds the cost volume from the best N buffered measurement frames, and — for
the fusion network — carries the ConvLSTM state from keyframe to keyframe (the hidden state warped with the
previous prediction projected into the current view), resetting it when tracking is lost. The pair network uses the
same API without state. :func:`predict_scene` runs a whole scene, online or driven by an official keyframe index
file. Conventions: ``docs/conventions.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Iterator, Sequence

import numpy as np
import torch

from videomvs.data.preprocess import Preprocessor, image_to_tensor
from videomvs.errors import SceneError
from videomvs.keyframes import TRACKING_LOST_LINE, KeyframeBuffer, KeyframeEvent
from videomvs.models import FusionNet, FusionState, NetworkOutput, PairNet
from videomvs.models.inference import REDUCED, for_inference, full_dtype
from videomvs.models.networks import StepHooks


@dataclass
class Prediction:
    """One predicted keyframe.

    Attributes:
        index: frame index in the stream; name: its name (image file name) if known.
        depth_hw: (H, W) float32 depth in metres at network resolution.
        world_T_cam: (4, 4) float64 camera-to-world pose of the keyframe.
        measurement_indices / measurement_names: the measurement frames used, in cost-volume order.
        output: the raw :class:`NetworkOutput` (all scales, intermediates), kept when ``keep_outputs`` is set.
    """

    index: int
    name: str | None
    depth_hw: np.ndarray
    world_T_cam: np.ndarray
    measurement_indices: list[int]
    measurement_names: list[str | None]
    output: NetworkOutput | None = None


@dataclass
class _Keyframe:
    image_b3hw: torch.Tensor
    world_T_cam: torch.Tensor  # (1, 4, 4) in the geometry dtype, from the float32-rounded pose
    half_features: torch.Tensor


@dataclass
class StageTimes:
    """Accumulated seconds per stage (filled when ``timer`` is passed to :class:`OnlineDepthPredictor`)."""

    totals: dict[str, list[float]] = field(default_factory=dict)

    def add(self, stage: str, seconds: float) -> None:
        self.totals.setdefault(stage, []).append(seconds)


class OnlineDepthPredictor:
    """Stateful online predictor around a :class:`PairNet` or :class:`FusionNet`.

    Args:
        model: the network (eval mode is set here).
        K_33: (3, 3) intrinsics of the input images.
        image_size: (width, height) of the input images.
        network_size: (width, height) the images are resized to (multiples of 32), default 320×256.
        n_measurement: measurement frames per keyframe (default 2).
        crop: centre-crop to the network aspect ratio before resizing (official ``perform_crop``).
        device, dtype: where the networks run; images are preprocessed in float32 (as the official) and then cast.
            ``torch.bfloat16`` runs a copy prepared by :func:`videomvs.models.inference.for_inference` (bfloat16
            channels-last convolutions, geometry and recurrent state in float32); pass float32 weights.
        buffer_size, keyframe_pose_distance, optimal_t, optimal_R, lost_after: keyframe buffer settings.
        keep_outputs: keep each step's :class:`NetworkOutput` in the returned :class:`Prediction`.
        timer: optional :class:`StageTimes` to record per-stage wall times (synchronising CUDA).
    """

    def __init__(
        self,
        model: PairNet,
        K_33: np.ndarray,
        image_size: tuple[int, int],
        *,
        network_size: tuple[int, int] = (320, 256),
        n_measurement: int = 2,
        crop: bool = False,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        buffer_size: int = 30,
        keyframe_pose_distance: float = 0.1,
        optimal_t: float = 0.15,
        optimal_R: float = 0.0,
        lost_after: int = 30,
        keep_outputs: bool = False,
        timer: StageTimes | None = None,
    ) -> None:
        if network_size[0] % 32 or network_size[1] % 32:
            raise ValueError(f"network_size must be multiples of 32, got {network_size}")
        if n_measurement < 1:
            raise ValueError(f"n_measurement must be at least 1, got {n_measurement}")
        self.model = for_inference(model, dtype)
        self.is_fusion = isinstance(model, FusionNet)
        self.device = torch.device(device)
        self.dtype = dtype
        self.geometry_dtype = full_dtype(dtype)
        self.memory_format = torch.channels_last if dtype in REDUCED else torch.contiguous_format
        self.preprocessor = Preprocessor(K_33, tuple(image_size), tuple(network_size), crop=crop)
        self.K_b33 = torch.from_numpy(self.preprocessor.K_33).to(self.device, self.geometry_dtype)[None]
        self.n_measurement = n_measurement
        self.buffer = KeyframeBuffer(buffer_size, keyframe_pose_distance, optimal_t, optimal_R, lost_after)
        self.keep_outputs = keep_outputs
        self.timer = timer
        self.state: FusionState | None = None

    # ------------------------------------------------------------------------------------------------------
    @property
    def network_K(self) -> np.ndarray:
        """(3, 3) float32 intrinsics at network resolution."""
        return self.preprocessor.K_33

    def reset(self) -> None:
        """Forget the keyframes and the fusion state (a new sequence starts)."""
        self.buffer.clear()
        self.state = None

    def _tick(self) -> float:
        if self.timer is not None and self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        import time

        return time.perf_counter()

    def _record(self, stage: str, start: float) -> float:
        now = self._tick()
        if self.timer is not None:
            self.timer.add(stage, now - start)
        return now

    def _prepare(self, image_rgb: np.ndarray, world_T_cam: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        image = image_to_tensor(self.preprocessor.image(image_rgb)).to(self.device, self.dtype)
        image = image.contiguous(memory_format=self.memory_format)
        # the networks see the pose rounded to float32, as the official scripts
        pose = torch.from_numpy(np.asarray(world_T_cam, dtype=np.float64).astype(np.float32))
        return image, pose.to(self.device, self.geometry_dtype)[None]

    def _keyframe(self, image_rgb: np.ndarray, world_T_cam: np.ndarray) -> tuple[_Keyframe, tuple]:
        image, pose = self._prepare(image_rgb, world_T_cam)
        features = self.model.features(image)
        return _Keyframe(image, pose, features[0]), features

    # ------------------------------------------------------------------------------------------------------
    @torch.inference_mode()
    def step(
        self, image_rgb: np.ndarray, world_T_cam: np.ndarray, *, index: int | None = None, name: str | None = None
    ) -> Prediction | None:
        """Offer the next frame; returns a :class:`Prediction` when it is a keyframe with measurement frames.

        Args:
            image_rgb: (H, W, 3) uint8 RGB at ``image_size``.
            world_T_cam: (4, 4) camera-to-world pose (NaN/inf = tracking lost for this frame).
            index: frame index (default: a running counter); name: optional frame name.
        """
        if index is None:
            index = getattr(self, "_counter", 0)
        self._counter = index + 1
        world_T_cam = np.asarray(world_T_cam, dtype=np.float64)
        event = self.buffer.push(index, world_T_cam, payload=None, name=name)
        if event is KeyframeEvent.TRACKING_LOST:
            self.state = None
            return None
        if event not in (KeyframeEvent.FIRST, KeyframeEvent.KEYFRAME):
            return None
        entry = self.buffer.newest()
        start = self._tick()
        keyframe, features = self._keyframe(image_rgb, world_T_cam)
        start = self._record("features", start)
        entry.payload = keyframe
        if event is KeyframeEvent.FIRST:
            return None
        measurements = self.buffer.measurement_frames(self.n_measurement)
        return self._predict(entry, keyframe, features, measurements, start)

    @torch.inference_mode()
    def predict_with(
        self,
        image_rgb: np.ndarray,
        world_T_cam: np.ndarray,
        measurements: Sequence[tuple[np.ndarray, np.ndarray]],
        *,
        index: int = -1,
        name: str | None = None,
        measurement_indices: Sequence[int] | None = None,
        measurement_names: Sequence[str | None] | None = None,
    ) -> Prediction:
        """Predict with explicitly given measurement frames (bulk mode), keeping the fusion state.

        Args:
            measurements: (image_rgb, world_T_cam) pairs in cost-volume order.
        """
        from videomvs.keyframes import BufferEntry

        start = self._tick()
        keyframe, features = self._keyframe(image_rgb, world_T_cam)
        entries = []
        for j, (m_image, m_pose) in enumerate(measurements):
            m_key, _ = self._keyframe(m_image, m_pose)
            m_index = measurement_indices[j] if measurement_indices is not None else -1
            m_name = measurement_names[j] if measurement_names is not None else None
            entries.append(BufferEntry(m_index, m_name, np.asarray(m_pose, dtype=np.float64), m_key))
        start = self._record("features", start)
        entry = BufferEntry(index, name, np.asarray(world_T_cam, dtype=np.float64), keyframe)
        return self._predict(entry, keyframe, features, entries, start)

    def _predict(self, entry, keyframe: _Keyframe, features, measurements, start: float) -> Prediction:
        if not measurements:
            raise ValueError("a prediction needs at least one measurement frame")
        clock = [start]

        def record(stage: str) -> None:
            clock[0] = self._record(stage, clock[0])

        out = self.model.step(
            features, [m.payload.half_features for m in measurements], keyframe.world_T_cam,
            [m.payload.world_T_cam for m in measurements], self.K_b33, keyframe.image_b3hw,
            self.state if self.is_fusion else None, hooks=StepHooks(record=record),
        )
        if self.is_fusion:
            self.state = out.state
        return Prediction(
            index=entry.index,
            name=entry.name,
            depth_hw=out.depth.depth_full[0, 0].float().cpu().numpy(),
            world_T_cam=np.asarray(entry.world_T_cam, dtype=np.float64),
            measurement_indices=[m.index for m in measurements],
            measurement_names=[m.name for m in measurements],
            output=out if self.keep_outputs else None,
        )


# ----------------------------------------------------------------------------------------------------------
def parse_index_lines(lines: Iterable[str], names: Sequence[str], source: str = "index file") -> list[list[str] | None]:
    """Parse an official keyframe index file: ``REF M1 M2 …`` per line, ``TRACKING LOST`` → None.

    Raises:
        SceneError: a name that is not in ``names`` (with the line number), or an empty line in the middle.
    """
    known = set(names)
    out: list[list[str] | None] = []
    for number, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line:
            continue
        if line == TRACKING_LOST_LINE:
            out.append(None)
            continue
        parts = line.split()
        if len(parts) < 2:
            raise SceneError(f"{source}, line {number}: expected a reference name and ≥ 1 measurement name: {line!r}")
        unknown = [p for p in parts if p not in known]
        if unknown:
            raise SceneError(f"{source}, line {number}: {unknown} are not images of the scene")
        out.append(parts)
    return out


def predict_scene(
    predictor: OnlineDepthPredictor,
    scene,
    *,
    index_lines: Sequence[list[str] | None] | None = None,
    max_frames: int | None = None,
    progress: bool = True,
) -> Iterator[Prediction]:
    """Run a whole scene through the predictor, yielding predictions as they come.

    Args:
        predictor: a fresh :class:`OnlineDepthPredictor` for the scene's K and image size.
        scene: a :class:`videomvs.data.scene.Scene`.
        index_lines: parsed keyframe index lines (:func:`parse_index_lines`); when given they decide which frames are
            predicted and with which measurement frames (bulk mode), instead of the online buffer.
        max_frames: only the first N frames (online mode).
        progress: show a progress bar.
    """
    from tqdm import tqdm

    if index_lines is None:
        n = len(scene) if max_frames is None else min(max_frames, len(scene))
        for i in tqdm(range(n), desc="frames", unit="frame", disable=not progress):
            pose = scene.world_T_cam[i]
            # frames whose pose is missing never need their image
            image = scene.image(i) if np.isfinite(pose).all() else None
            if image is None:
                image = np.zeros((scene.image_size[1], scene.image_size[0], 3), np.uint8)
            prediction = predictor.step(image, pose, index=i, name=scene.names[i])
            if prediction is not None:
                yield prediction
        return
    cache: dict[int, np.ndarray] = {}

    def image(i: int) -> np.ndarray:
        if i not in cache:
            if len(cache) > 64:
                cache.clear()
            cache[i] = scene.image(i)
        return cache[i]

    for parts in tqdm(index_lines, desc="keyframes", unit="kf", disable=not progress):
        if parts is None:
            predictor.state = None
            continue
        ref = scene.index_of(parts[0])
        meas = [scene.index_of(p) for p in parts[1:]]
        yield predictor.predict_with(
            image(ref),
            scene.world_T_cam[ref],
            [(image(j), scene.world_T_cam[j]) for j in meas],
            index=ref,
            name=parts[0],
            measurement_indices=meas,
            measurement_names=parts[1:],
        )
