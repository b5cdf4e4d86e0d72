"""Online depth prediction on a posed video stream, exactly the way DeepVideoMVS runs its networks.

:class:`OnlineDepthPredictor` takes one frame at a time (image + camera-to-world pose). It runs the keyframe
buffer (:mod:`videomvs.keyframes`); for every new keyframe it computes the FPN features once and keeps the
half-resolution ones in the buffer, builds the cost volume from the best N buffered measurement frames, and — for
the fusion network — carries the ConvLSTM state from keyframe to keyframe (the hidden state warped with the
previous prediction projected into the current view), resetting it when tracking is lost. The pair network uses the
same API without state. :func:`predict_scene` runs a whole scene, online or driven by an official keyframe index
file. Conventions: ``docs/conventions.md``.

The public streaming API (README, "Python API") is :meth:`OnlineDepthPredictor.from_weights` — the network, its
input size and the preprocessing chosen exactly as ``videomvs predict`` chooses them — then
:meth:`OnlineDepthPredictor.step` per frame and :meth:`OnlineDepthPredictor.reset` between sequences; every frame
is validated (uint8 RGB of the stated size, rigid 4×4 pose) and a bad one is a ``ValueError`` that says why.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Iterator, Literal, Sequence

import numpy as np
import torch

from videomvs.data.preprocess import Preprocessor, image_to_tensor
from videomvs.data.scene import LAST_ROW_TOL, ORTHONORMAL_TOL
from videomvs.errors import ConfigError
from videomvs.keyframes import KeyframeBuffer, KeyframeEvent, KeyframeSettings
from videomvs.models import FusionNet, FusionState, NetworkOutput, PairNet
from videomvs.models.inference import Precision, for_inference, full_dtype, resolve_precision
from videomvs.models.networks import StepHooks

Interpolation = Literal["nearest", "bilinear"]
NonfinitePose = Literal["lost", "error"]


@dataclass
class Prediction:
    """One predicted keyframe.

    The depth is at network resolution (:attr:`depth`); :meth:`depth_full` and :meth:`depth_at_input_size`
    upsample it to other sizes.

    Attributes:
        index: frame index in the stream; name: its name (image file name) if known.
        depth_hw: (h, w) float32 depth in metres at network resolution (also :attr:`depth`).
        world_T_cam: (4, 4) float64 camera-to-world pose of the keyframe.
        measurement_indices / measurement_names: the measurement frames used, in cost-volume order.
        output: the raw :class:`NetworkOutput` (all scales, intermediates), kept when ``keep_outputs`` is set.
        K_33: (3, 3) float32 intrinsics of :attr:`depth` (network resolution), or None if unknown.
        input_size: (W, H) of the input images, or None if unknown.
        crop_xy: pixels the centre crop removed on the left/right and top/bottom of the input image before
            resizing (0, 0 without ``crop``).
    """

    index: int
    name: str | None
    depth_hw: np.ndarray
    world_T_cam: np.ndarray
    measurement_indices: list[int]
    measurement_names: list[str | None]
    output: NetworkOutput | None = None
    K_33: np.ndarray | None = None
    input_size: tuple[int, int] | None = None
    crop_xy: tuple[int, int] = (0, 0)

    @property
    def depth(self) -> np.ndarray:
        """(h, w) float32 depth in metres at network resolution (e.g. 128×160 for the bundled weights)."""
        return self.depth_hw

    def depth_full(self, size: tuple[int, int], interpolation: Interpolation = "nearest") -> np.ndarray:
        """The depth resized to ``size``: the region the network saw (the input image, or its centre crop).

        Args:
            size: (width, height) of the result.
            interpolation: ``"nearest"`` (default; what ``videomvs predict`` writes to ``depth/*.png`` and scores
                with: no depth values are invented across object boundaries) or ``"bilinear"`` (smoother, but
                mixes foreground and background depth at edges), both ``cv2.resize``.

        Returns:
            (height, width) float32 depth in metres.
        """
        import cv2

        flags = {"nearest": cv2.INTER_NEAREST, "bilinear": cv2.INTER_LINEAR}
        if interpolation not in flags:
            raise ValueError(f"interpolation must be 'nearest' or 'bilinear', got {interpolation!r}")
        width, height = (int(v) for v in size)
        if width < 1 or height < 1:
            raise ValueError(f"size must be positive (width, height), got {size}")
        return cv2.resize(self.depth_hw, (width, height), interpolation=flags[interpolation])

    def depth_at_input_size(self, interpolation: Interpolation = "nearest") -> np.ndarray:
        """The depth at the input image size, pixel-aligned with the input image.

        Without ``crop`` this is :meth:`depth_full` at ``input_size``. With ``crop``, the centre region the network
        saw is filled (as ``videomvs predict``'s ``depth/*.png``) and the border the crop removed is 0 (no value).

        Args:
            interpolation: ``"nearest"`` (default) or ``"bilinear"``, as :meth:`depth_full`.

        Returns:
            (H, W) float32 depth in metres at ``input_size``.
        """
        if self.input_size is None:
            raise ValueError("this Prediction does not know its input size; use depth_full(size)")
        width, height = self.input_size
        cx, cy = self.crop_xy
        out = np.zeros((height, width), np.float32)
        out[cy:height - cy, cx:width - cx] = self.depth_full((width - 2 * cx, height - 2 * cy), interpolation)
        return out


@dataclass
class _Keyframe:
    image_b3hw: torch.Tensor
    world_T_cam: torch.Tensor  # (1, 4, 4) in the geometry dtype, from the float32-rounded pose
    half_features: torch.Tensor
    K_b33: torch.Tensor  # (1, 3, 3) network-resolution intrinsics of this frame, geometry dtype


@dataclass
class StageTimes:
    """Accumulated seconds per stage (filled when ``timer`` is passed to :class:`OnlineDepthPredictor`)."""

    totals: dict[str, list[float]] = field(default_factory=dict)

    def add(self, stage: str, seconds: float) -> None:
        self.totals.setdefault(stage, []).append(seconds)


# ----------------------------------------------------------------------------------------------------------
def check_image(image_rgb: object, image_size: tuple[int, int]) -> np.ndarray:
    """Validate one input frame.

    Args:
        image_rgb: the frame; it must be an (H, W, 3) uint8 RGB array with (W, H) = ``image_size``.
        image_size: (width, height) the predictor was built for.

    Returns:
        The frame as an ``np.ndarray`` (not copied).

    Raises:
        ValueError: saying what is wrong (dtype, layout, size) and what was expected.
    """
    width, height = image_size
    expected = f"an ({height}, {width}, 3) uint8 RGB array (image_size {width}×{height})"
    if not isinstance(image_rgb, np.ndarray):
        raise ValueError(f"image_rgb must be {expected}, got {type(image_rgb).__name__}")
    if image_rgb.dtype != np.uint8:
        hint = ""
        if np.issubdtype(image_rgb.dtype, np.floating):
            hint = " (a float image in 0..1? pass (image * 255).round().astype(np.uint8))"
        raise ValueError(f"image_rgb must be uint8 RGB in 0..255, got dtype {image_rgb.dtype}{hint}")
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        hint = ""
        if image_rgb.ndim == 3 and image_rgb.shape[2] == 4:
            hint = " (RGBA? drop the alpha channel)"
        elif image_rgb.ndim == 3 and image_rgb.shape[0] == 3:
            hint = " (channels first? pass H×W×3)"
        raise ValueError(f"image_rgb must be {expected}, got shape {image_rgb.shape}{hint}")
    if image_rgb.shape[:2] != (height, width):
        hint = " (width and height swapped?)" if image_rgb.shape[:2] == (width, height) else ""
        raise ValueError(f"image_rgb must be {expected}, got shape {image_rgb.shape}{hint}")
    return image_rgb


def check_pose(world_T_cam: object, nonfinite: NonfinitePose = "error") -> np.ndarray | None:
    """Validate one camera-to-world pose (``docs/conventions.md``).

    Args:
        world_T_cam: (4, 4) camera-to-world rigid transform (row-major, translation in the last column), or None
            for a frame whose tracking is lost.
        nonfinite: what a pose with NaN/inf entries means: ``"lost"`` (tracking lost, the convention of
            ``poses.txt``) or ``"error"`` (a ValueError; pass None for a lost frame instead).

    Returns:
        The pose as (4, 4) float64, or None when tracking is lost (None, or non-finite with ``nonfinite="lost"``).

    Raises:
        ValueError: not 4×4 numbers, non-finite (with ``nonfinite="error"``), a last row other than 0 0 0 1 (e.g. a
            transposed pose), or a rotation that is not orthonormal with determinant +1 — within the tolerances
            that ``poses.txt`` is read with (:data:`videomvs.data.scene.ORTHONORMAL_TOL`, ``LAST_ROW_TOL``).
    """
    if world_T_cam is None:
        return None
    try:
        pose = np.array(world_T_cam, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"world_T_cam must be a 4×4 array of numbers, got {type(world_T_cam).__name__}") from None
    if pose.shape != (4, 4):
        hint = " (a 3×4 [R|t]? append the row 0 0 0 1)" if pose.shape == (3, 4) else ""
        raise ValueError(f"world_T_cam must be a 4×4 camera-to-world pose, got shape {pose.shape}{hint}")
    if not np.isfinite(pose).all():
        if nonfinite == "lost":
            return None
        raise ValueError("world_T_cam has NaN or inf entries; pass None as the pose of a frame whose tracking is lost")
    last = pose[3]
    if np.abs(last - np.array([0.0, 0.0, 0.0, 1.0])).max() > LAST_ROW_TOL:
        transposed = np.abs(pose[:3, 3]).max() <= LAST_ROW_TOL < np.abs(last[:3]).max()
        hint = " (a transposed pose? the translation belongs in the last column)" if transposed else ""
        raise ValueError(f"world_T_cam must be a rigid transform with last row 0 0 0 1, got "
                         f"{' '.join(f'{v:g}' for v in last)}{hint}")
    R = pose[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ORTHONORMAL_TOL:
        raise ValueError(f"world_T_cam's rotation is not orthonormal (max |RᵀR − I| = {err:.3g} > "
                         f"{ORTHONORMAL_TOL:g}; a scaled or sheared transform?)")
    det = float(np.linalg.det(R))
    if det <= 0:
        raise ValueError(f"world_T_cam's rotation has determinant {det:.3g} (a reflection); expected +1 "
                         f"(a left-handed or axis-flipped pose? see docs/conventions.md)")
    return pose


def check_intrinsics(K_33: object) -> np.ndarray:
    """Validate pinhole intrinsics ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.

    Returns:
        (3, 3) float64.

    Raises:
        ValueError: not 3×3, non-finite, non-positive focal lengths, or a last row other than 0 0 1.
    """
    try:
        K = np.array(K_33, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"K_33 must be a 3×3 array of numbers, got {type(K_33).__name__}") from None
    if K.shape != (3, 3):
        raise ValueError(f"K_33 must be a 3×3 intrinsics matrix, got shape {K.shape}")
    if not np.isfinite(K).all():
        raise ValueError("K_33 has NaN or inf entries")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K_33 must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
    return K


# ----------------------------------------------------------------------------------------------------------
@dataclass
class LoadedNetwork:
    """A network ready for :class:`OnlineDepthPredictor`, with what ``videomvs predict`` records of its weights.

    Attributes:
        model: the network (a torch module, or an onnxruntime :class:`~videomvs.deploy.runtime.OnnxNetwork`).
        weights: the weights file (torch), or the file name an ONNX export's manifest records (None if unknown).
        network: ``"fusion"`` or ``"pair"``.
        metadata: the weights' metadata (``network``, ``arch``, ``provenance``).
        network_size: (width, height) network input.
    """

    model: object
    weights: os.PathLike | str | None
    network: str
    metadata: dict
    network_size: tuple[int, int]


def load_network(
    weights: str | os.PathLike | None,
    network: Literal["fusion", "pair"] | None,
    *,
    device: str | torch.device = "cpu",
    precision: Precision,
    network_size: tuple[int, int] | None = None,
) -> LoadedNetwork:
    """Resolve the weights, choose the network input size and load the model, as :meth:`OnlineDepthPredictor.
    from_weights` and ``videomvs predict`` do (:func:`videomvs.weights.resolve_weights`,
    :func:`videomvs.weights.network_input_size`, :func:`videomvs.weights.load_weights`).

    Args:
        weights: a ``.safetensors`` weights file; default: the bundled weights of ``network``.
        network: ``"fusion"`` or ``"pair"``; default: the one stored in ``weights``, else fusion.
        device: where the model is loaded.
        precision: the resolved precision (the model is loaded in its full dtype).
        network_size: (width, height) network input; default: the size stored in the weights, else 320×256.

    Returns:
        The loaded network with its weights file, network name, metadata and network size.

    Raises:
        WeightsError: missing/unreadable weights, or weights of another network than ``network``.
    """
    from videomvs.weights import load_weights, network_input_size, resolve_weights

    path, name, meta = resolve_weights(weights, network)
    size = network_input_size(meta) if network_size is None else network_size
    model = load_weights(path, device=device, dtype=full_dtype(precision.dtype))
    return LoadedNetwork(model=model, weights=path, network=name, metadata=meta, network_size=size)


class OnlineDepthPredictor:
    """Stateful online predictor around a :class:`PairNet` or :class:`FusionNet`.

    Most users build it with :meth:`from_weights` (weights, network size and dtype chosen as ``videomvs predict``
    does), then call :meth:`step` for every frame and :meth:`reset` between sequences.

    Args:
        model: the network (eval mode is set here).
        K_33: (3, 3) intrinsics of the input images (at ``image_size``).
        image_size: (width, height) of the input images.
        network_size: (width, height) the images are resized to (multiples of 32). Default: the size the weights
            recommend (:func:`videomvs.weights.network_input_size` of ``model.weights_metadata``, set by
            :func:`videomvs.weights.load_weights`: 160×128 for the bundled weights), else 320×256.
        n_measurement: measurement frames per keyframe (default 2).
        crop: centre-crop to the network aspect ratio before resizing (official ``perform_crop``).
        device, dtype: where the networks run; images are preprocessed in float32 (as the official) and then cast.
            ``dtype`` is a ``--dtype`` name (``"auto"`` — the default: bfloat16 on CPUs with native bf16, else
            float32 —, ``"float32"``, ``"float32-exact"``, ``"float64"``, ``"bfloat16"``;
            :func:`videomvs.models.inference.resolve_precision`), a resolved
            :class:`~videomvs.models.inference.Precision`, or a torch dtype (``torch.float32`` = ``"float32"``).
            ``float32`` and ``bfloat16`` run a copy prepared by :func:`videomvs.models.inference.for_inference`
            (BatchNorms folded, activations fused, pre-packed channels-last convolutions; in bfloat16 the geometry
            and recurrent state stay float32); pass full-precision (float32) weights.
        keyframes: the keyframe buffer's :class:`~videomvs.keyframes.KeyframeSettings` (default: the official
            ones); buffer_size, keyframe_pose_distance, optimal_t, optimal_R, lost_after: single fields of them
            (None = from ``keyframes``).
        keep_outputs: keep each step's :class:`NetworkOutput` in the returned :class:`Prediction`.
        timer: optional :class:`StageTimes` to record per-stage wall times (synchronising CUDA).
        nonfinite_pose: what a pose with NaN/inf entries given to :meth:`step` means: ``"lost"`` (default here:
            tracking lost, the convention of ``poses.txt`` that :func:`predict_scene` relies on) or ``"error"``
            (a ValueError; :meth:`from_weights`' default). A pose of None always means tracking lost.

    Raises:
        ValueError: bad ``network_size``, ``n_measurement``, ``K_33`` or ``nonfinite_pose``.
    """

    def __init__(
        self,
        model: PairNet,
        K_33: np.ndarray,
        image_size: tuple[int, int],
        *,
        network_size: tuple[int, int] | None = None,
        n_measurement: int = 2,
        crop: bool = False,
        device: str | torch.device = "cpu",
        dtype: str | torch.dtype | Precision = "auto",
        keyframes: KeyframeSettings | None = None,
        buffer_size: int | None = None,
        keyframe_pose_distance: float | None = None,
        optimal_t: float | None = None,
        optimal_R: float | None = None,
        lost_after: int | None = None,
        keep_outputs: bool = False,
        timer: StageTimes | None = None,
        nonfinite_pose: NonfinitePose = "lost",
    ) -> None:
        if network_size is None:
            from videomvs.weights import network_input_size

            network_size = network_input_size(getattr(model, "weights_metadata", None) or {})
        network_size = (int(network_size[0]), int(network_size[1]))
        if network_size[0] % 32 or network_size[1] % 32 or min(network_size) < 32:
            raise ValueError(f"network_size must be positive multiples of 32, got {network_size}")
        if n_measurement < 1:
            raise ValueError(f"n_measurement must be at least 1, got {n_measurement}")
        if nonfinite_pose not in ("lost", "error"):
            raise ValueError(f"nonfinite_pose must be 'lost' or 'error', got {nonfinite_pose!r}")
        self.device = torch.device(device)
        self.precision = dtype if isinstance(dtype, Precision) else resolve_precision(dtype, self.device)
        if not isinstance(model, torch.nn.Module) and self.precision.name in ("float32", "bfloat16"):
            # a network that runs outside torch (onnxruntime graphs): nothing to prepare, it runs as exported
            self.precision = resolve_precision("float32-exact", self.device)
        self.model = for_inference(model, self.precision)
        self.is_fusion = isinstance(model, FusionNet) or getattr(model, "network_name", None) == "fusion"
        self.dtype = self.precision.dtype
        self.geometry_dtype = full_dtype(self.dtype)
        self.memory_format = torch.channels_last if self.precision.prepared else torch.contiguous_format
        self.image_size: tuple[int, int] = (int(image_size[0]), int(image_size[1]))
        self.network_size: tuple[int, int] = network_size
        self.crop = bool(crop)
        self.preprocessor = Preprocessor(check_intrinsics(K_33), self.image_size, network_size, crop=crop)
        self.K_b33 = self._network_K_tensor(self.preprocessor.K_33)
        self._frame_K: tuple[bytes, torch.Tensor] | None = None  # cache of the last per-frame K
        self.n_measurement = n_measurement
        self.keyframe_settings = (keyframes or KeyframeSettings()).with_overrides(
            buffer_size=buffer_size, keyframe_pose_distance=keyframe_pose_distance, optimal_t=optimal_t,
            optimal_R=optimal_R, lost_after=lost_after)
        self.buffer = KeyframeBuffer(self.keyframe_settings)
        self.keep_outputs = keep_outputs
        self.timer = timer
        self.nonfinite_pose: NonfinitePose = nonfinite_pose
        self.state: FusionState | None = None
        self._counter = 0
        self._last_event: KeyframeEvent | None = None

    @classmethod
    def from_weights(
        cls,
        K_33: np.ndarray,
        image_size: tuple[int, int],
        weights: str | os.PathLike | None = None,
        network: Literal["fusion", "pair"] | None = None,
        *,
        device: str | torch.device = "cpu",
        dtype: str | torch.dtype | Precision = "auto",
        measurement_frames: int = 2,
        network_size: tuple[int, int] | None = None,
        crop: bool = False,
        nonfinite_pose: NonfinitePose = "error",
        **options,
    ) -> OnlineDepthPredictor:
        """A predictor for frames of ``image_size`` with intrinsics ``K_33``, set up exactly as ``videomvs predict``.

        The weights and network are resolved, the network input size chosen and the model loaded by the same
        functions the ``predict`` command uses (:func:`videomvs.weights.resolve_weights`,
        :func:`videomvs.weights.network_input_size`, :func:`videomvs.weights.load_weights`), and the frames are
        preprocessed by the same :class:`Preprocessor` (optional centre crop, bilinear resize to the network size,
        K scaled accordingly), so the depth equals ``videomvs predict``'s on the same frames.

        Args:
            K_33: (3, 3) intrinsics of the input images (at ``image_size``); :meth:`step` accepts per-frame ones.
            image_size: (width, height) of the input images.
            weights: a ``.safetensors`` weights file; default: the bundled weights of ``network``.
            network: ``"fusion"`` or ``"pair"``; default: the one stored in ``weights``, else fusion.
            device: ``"cpu"`` or ``"cuda"``.
            dtype: network precision as ``predict --dtype``: ``"auto"`` (default: bfloat16 on CPUs with native
                bf16, else float32), ``"float32"``, ``"float32-exact"``, ``"float64"``, ``"bfloat16"``, a
                :class:`~videomvs.models.inference.Precision` or a ``torch.dtype``; the choice is
                :attr:`precision`.
            measurement_frames: measurement frames per keyframe (``predict --measurement-frames``).
            network_size: (width, height) network input; default: the size stored in the weights (160×128 for
                the bundled weights), else 320×256 (``predict --size``).
            crop: centre-crop to the network aspect ratio before resizing (``predict --crop``).
            nonfinite_pose: ``"error"`` (default: a NaN/inf pose is a ValueError; pass None when tracking is lost)
                or ``"lost"`` (NaN/inf means tracking lost, as in ``poses.txt``).
            **options: further :class:`OnlineDepthPredictor` arguments (``keep_outputs``, ``timer``, the keyframe
                buffer settings).

        Returns:
            A fresh predictor (empty keyframe buffer, no fusion state).

        Raises:
            WeightsError: missing/unreadable weights, or weights of another network than ``network``.
            ConfigError: ``device="cuda"`` without a CUDA device.
            ValueError: an unknown ``dtype``, bad ``K_33``, sizes or ``measurement_frames``.
        """
        if torch.device(device).type == "cuda" and not torch.cuda.is_available():
            raise ConfigError("device 'cuda' was requested but torch sees no CUDA device")
        precision = dtype if isinstance(dtype, Precision) else resolve_precision(dtype, device)
        loaded = load_network(weights, network, device=device, precision=precision, network_size=network_size)
        return cls(loaded.model, K_33, image_size, network_size=loaded.network_size,
                   n_measurement=measurement_frames, crop=crop, device=device, dtype=precision,
                   nonfinite_pose=nonfinite_pose, **options)

    # ------------------------------------------------------------------------------------------------------
    @property
    def network_K(self) -> np.ndarray:
        """(3, 3) float32 intrinsics at network resolution (of the constructor's ``K_33``)."""
        return self.preprocessor.K_33

    @property
    def last_event(self) -> KeyframeEvent | None:
        """What the keyframe buffer did with the last frame given to :meth:`step` (None before the first)."""
        return self._last_event

    def reset(self) -> None:
        """Start a new sequence: forget the keyframes, the fusion state, the missing-pose count and the frame
        counter; the next frame with a pose opens the buffer again (:attr:`KeyframeEvent.FIRST`)."""
        self.buffer = KeyframeBuffer(self.keyframe_settings)
        self.state = None
        self._counter = 0
        self._last_event = None

    def _network_K_tensor(self, K_network_33: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.asarray(K_network_33, np.float32)).to(self.device, self.geometry_dtype)[None]

    def _K_for_frame(self, K_33: np.ndarray | None) -> torch.Tensor:
        """(1, 3, 3) network-resolution intrinsics of a frame: the constructor's, or ``K_33`` (at ``image_size``)
        scaled by the same :class:`Preprocessor` rule."""
        if K_33 is None:
            return self.K_b33
        K = check_intrinsics(K_33)
        key = K.tobytes()
        if self._frame_K is None or self._frame_K[0] != key:
            scaled = Preprocessor(K, self.image_size, self.network_size, crop=self.crop).K_33
            self._frame_K = (key, self._network_K_tensor(scaled))
        return self._frame_K[1]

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

    def _keyframe(self, image_rgb: np.ndarray, world_T_cam: np.ndarray, K_b33: torch.Tensor) -> tuple[_Keyframe, tuple]:
        image, pose = self._prepare(image_rgb, world_T_cam)
        features = self.model.features(image)
        return _Keyframe(image, pose, features[0], K_b33), features

    # ------------------------------------------------------------------------------------------------------
    @torch.inference_mode()
    def step(
        self,
        image_rgb: np.ndarray,
        world_T_cam: np.ndarray | None,
        *,
        K_33: np.ndarray | None = None,
        index: int | None = None,
        name: str | None = None,
    ) -> Prediction | None:
        """Offer the next frame; returns a :class:`Prediction` when it is a keyframe with measurement frames.

        The first frame with a pose (of the stream, after :meth:`reset` or after tracking was lost) opens the
        keyframe buffer and gives no prediction; a frame too close to the last keyframe (pose distance < 0.1)
        gives none either. :attr:`last_event` says which case it was. The frame is validated before anything
        changes, so a ValueError leaves the predictor as it was.

        Args:
            image_rgb: (H, W, 3) uint8 RGB at ``image_size`` (not BGR, not float).
            world_T_cam: (4, 4) camera-to-world rigid pose (``docs/conventions.md``), or None when tracking is lost
                for this frame (NaN/inf entries: see ``nonfinite_pose``).
            K_33: optional (3, 3) intrinsics of this frame at ``image_size`` (ARKit/ARCore report them per frame);
                default: the constructor's. A keyframe's K is used for its cost volume and fusion-state warp (its
                measurement frames are taken to share it).
            index: frame index (default: a running counter from 0); name: optional frame name.

        Returns:
            The :class:`Prediction` of this keyframe, or None.

        Raises:
            ValueError: a bad image, pose or K (the message says what is wrong).
        """
        pose = check_pose(world_T_cam, self.nonfinite_pose)
        check_image(image_rgb, self.image_size)
        K_b33 = self._K_for_frame(K_33)
        if index is None:
            index = self._counter
        self._counter = index + 1
        missing = np.full((4, 4), np.nan)
        event = self.buffer.push(index, missing if pose is None else pose, payload=None, name=name)
        self._last_event = event
        if event is KeyframeEvent.TRACKING_LOST:
            self.state = None
            return None
        if event not in (KeyframeEvent.FIRST, KeyframeEvent.KEYFRAME):
            return None
        entry = self.buffer.newest()
        start = self._tick()
        keyframe, features = self._keyframe(image_rgb, pose, K_b33)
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
        K_33: np.ndarray | None = None,
    ) -> Prediction:
        """Predict with explicitly given measurement frames (bulk mode), keeping the fusion state.

        Args:
            image_rgb, world_T_cam: the reference frame, as :meth:`step` (the pose must be finite).
            measurements: (image_rgb, world_T_cam) pairs in cost-volume order.
            index, name, measurement_indices, measurement_names: carried into the :class:`Prediction`.
            K_33: optional (3, 3) intrinsics of the reference frame at ``image_size``, as :meth:`step`.

        Raises:
            ValueError: a bad image or pose, or no measurement frame.
        """
        from videomvs.keyframes import BufferEntry

        if not measurements:
            raise ValueError("a prediction needs at least one measurement frame")
        frames = [(image_rgb, world_T_cam)] + list(measurements)
        for image, pose in frames:
            check_image(image, self.image_size)
            if check_pose(pose, "error") is None:
                raise ValueError("predict_with needs a pose for the reference and every measurement frame")
        K_b33 = self._K_for_frame(K_33)
        start = self._tick()
        keyframe, features = self._keyframe(image_rgb, world_T_cam, K_b33)
        entries = []
        for j, (m_image, m_pose) in enumerate(measurements):
            m_key, _ = self._keyframe(m_image, m_pose, K_b33)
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
            [m.payload.world_T_cam for m in measurements], keyframe.K_b33, keyframe.image_b3hw,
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
            K_33=keyframe.K_b33[0].float().cpu().numpy(),
            input_size=self.image_size,
            crop_xy=(self.preprocessor.crop_x, self.preprocessor.crop_y),
        )


# ----------------------------------------------------------------------------------------------------------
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
        index_lines: parsed keyframe index lines (:func:`videomvs.formats.index_files.parse_index_lines`); when
            given they decide which frames are predicted and with which measurement frames (bulk mode), instead of
            the online buffer.
        max_frames: only the first N frames (online mode).
        progress: show a progress bar.

    Raises:
        NonFiniteDepthError: a prediction holds NaN, inf or non-positive depth (broken weights or input), naming
            the frame; checked as each prediction is made, before it is yielded.
    """
    from videomvs.log import progress as progress_bar

    if index_lines is None:
        n = len(scene) if max_frames is None else min(max_frames, len(scene))
        for i in progress_bar(range(n), desc="frames", unit="frame", disable=not progress):
            pose = scene.world_T_cam[i]
            # frames whose pose is missing never need their image
            image = scene.image(i) if np.isfinite(pose).all() else None
            if image is None:
                image = np.zeros((scene.image_size[1], scene.image_size[0], 3), np.uint8)
            prediction = predictor.step(image, pose, index=i, name=scene.names[i])
            if prediction is not None:
                yield _checked(prediction)
        return
    cache: dict[int, np.ndarray] = {}

    def image(i: int) -> np.ndarray:
        if i not in cache:
            if len(cache) > 64:
                cache.clear()
            cache[i] = scene.image(i)
        return cache[i]

    for parts in progress_bar(index_lines, desc="keyframes", unit="kf", disable=not progress):
        if parts is None:
            predictor.state = None
            continue
        ref = scene.index_of(parts[0])
        meas = [scene.index_of(p) for p in parts[1:]]
        yield _checked(predictor.predict_with(
            image(ref),
            scene.world_T_cam[ref],
            [(image(j), scene.world_T_cam[j]) for j in meas],
            index=ref,
            name=parts[0],
            measurement_indices=meas,
            measurement_names=parts[1:],
        ))


from videomvs.errors import VideomvsError  # noqa: E402  (kept beside its one use)


class NonFiniteDepthError(VideomvsError):
    """A predicted depth map is not finite and positive everywhere (e.g. weights holding NaN or inf)."""


def _checked(prediction: Prediction) -> Prediction:
    """``prediction`` if its depth is finite and positive everywhere, else :class:`NonFiniteDepthError`."""
    depth = prediction.depth_hw
    good = np.isfinite(depth)
    good[good] = depth[good] > 0
    if not good.all():
        n_nan = int(np.isnan(depth).sum())
        label = prediction.name or f"frame {prediction.index}"
        raise NonFiniteDepthError(
            f"the depth predicted for keyframe {label} (frame index {prediction.index}) is not a finite positive "
            f"depth at {int(good.size - good.sum())} of {good.size} pixels ({n_nan} NaN): the weights or the input "
            "are broken (check the weights file, e.g. for NaN/inf values, and the images)"
        )
    return prediction
