"""Time the OFFICIAL DeepVideoMVS online step beside videomvs's ``OnlineDepthPredictor.step``, in one process, on CPU.

    taskset -c 1 .venv/bin/python benchmarks/bench_official.py --official /tmp/deep-video-mvs \\
        --official-deps /tmp/dvmvs-deps [--network fusion|pair] [--size 320x256] [--measurement-frames 2] \\
        [--keyframes 20] [--warmup 3] [--threads N] [--dtypes float32-exact float32] [--json]

What it measures. Both run on the synthetic stream of ``videomvs bench`` (random images on a straight track: every
frame is a keyframe), float32, on CPU, interleaved keyframe by keyframe (the order of the columns rotates every
frame) so that both see the same machine load. For each keyframe it records

- official: the time of the region ``dvmvs/fusionnet/run-testing-online.py`` (``pairnet/`` for ``--network pair``)
  times between ``inference_timer.record_start_time()`` and ``record_end_time_and_elapsed_time()``: the features of
  the measurement frames (recomputed at every keyframe, as the official does) and of the keyframe, the plane-sweep
  cost volume (``cost_volume_fusion`` with the warp grid), the encoder, for fusion the depth hypothesis
  (``get_non_differentiable_rectangle_depth_estimation`` once a previous depth exists, nearest-down-sampled by 16)
  and ``LSTMFusion``, and the decoder. Keyframe selection (the official ``KeyframeBuffer``) and preprocessing (the
  official ``PreprocessImage``) run as in the official loop, outside that region; "official whole step" adds them
  (the official ``load_image`` reads a PNG; here the frame's uint8 array is converted to float32 RGB instead).
- videomvs DTYPE: ``OnlineDepthPredictor.step`` end to end, as ``videomvs bench`` reports it: keyframe selection and
  preprocessing included (so the speed-up over the official timed region is conservative). ``float32-exact`` is the
  network as built; ``float32`` the prepared fast path (folded BatchNorms, fused kernels; docs/speed.md);
  ``bfloat16`` the same preparation in bfloat16 (on CPUs with native bf16; its depth differs from the official
  float32 by bf16 rounding, ~1e-2, not 1e-7).

The medians over ``--keyframes`` keyframes after the warm-up (as ``videomvs bench``: the first ``--warmup`` +
``--measurement-frames`` frames are not measured) are printed with the speed-up official / videomvs, the CPU, the
torch version and the threads. Weights are random (speed does not depend on values), but the same for both: the
official modules are built with their own initialisation and their state is loaded into ``build_network(NETWORK)``
(the paper architecture) through videomvs's official-weight importer, so the depth maps of the two must agree:
the largest relative depth difference over the measured keyframes is printed, a check that both run the same
computation on the same frames (float32 rounding only: ~1e-7 here).

The harness. The official code is not part of this repository and is never copied into it: it is imported at run
time from ``--official PATH``, a checkout of github.com/ardaduz/deep-video-mvs (the ``dvmvs`` package with its
``__init__.py`` files), e.g. ``git clone https://github.com/ardaduz/deep-video-mvs /tmp/deep-video-mvs``. Its
imports that the project's environment lacks are handled so:

- torchvision (``models.mnasnet1_0(pretrained=True).layers``, ``ops.FeaturePyramidNetwork``) cannot be installed
  beside this torch: ``benchmarks/_torchvision_shim.py`` puts a stand-in on ``sys.modules`` (same MnasNet-1.0
  layer tree, same FPN computation, random weights, no download), and empty ``pytorch3d`` placeholders
  (imported at module level by ``dvmvs/utils.py`` for a function the online step does not call).
- kornia and path are the official environment's pure-Python versions, installed outside the project:
  ``pip install --no-deps --target /tmp/dvmvs-deps kornia==0.3.2 path==15.0.0`` and ``--official-deps
  /tmp/dvmvs-deps`` (recent kornia no longer has the top-level ``kornia.depth_to_3d`` etc. that the official code
  calls; the harness checks).

The official code assumes CUDA; nothing of it is edited, the harness changes this at run time:

- ``device = torch.device("cuda")`` in the script: the harness builds the modules, the warp grid and the tensors
  on ``cpu`` instead (the script's ``.to(device)`` calls get the CPU device);
- ``.cuda()`` calls (the script's ``half_K_torch``/``lstm_K_bottom``, and two in
  ``get_non_differentiable_rectangle_depth_estimation``): ``torch.Tensor.cuda`` is the identity while the official
  step runs (set and restored outside the timed region);
- ``InferenceTimer`` (CUDA events + ``torch.cuda.synchronize()``): replaced by ``time.perf_counter()`` around the
  same region (on CPU every op has finished when it returns);
- weight loading (``torch.load`` of ``weights/``), ``tqdm``, visualisation and ``save_results`` are left out; the
  ``Config`` test size and measurement-frame count are set from ``--size`` / ``--measurement-frames``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import sys
import time
import types
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, NamedTuple

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import videomvs  # noqa: E402,F401  (the OpenMP wait policy is chosen before torch loads)
import numpy as np  # noqa: E402
import torch  # noqa: E402

import _torchvision_shim  # noqa: E402
from videomvs import cpu  # noqa: E402
from videomvs.commands.bench import _stream  # noqa: E402
from videomvs.config_utils import parse_network_size  # noqa: E402
from videomvs.models import build_network  # noqa: E402
from videomvs.official import OFFICIAL_FILES, convert_official_state  # noqa: E402
from videomvs.online import OnlineDepthPredictor  # noqa: E402
from videomvs.weights import load_state_dict_strict  # noqa: E402

DEVICE = torch.device("cpu")
OFFICIAL = "official"
"""The label of the official column."""
OFFICIAL_MODULES = {
    "fusion": ("FeatureExtractor", "FeatureShrinker", "CostVolumeEncoder", "LSTMFusion", "CostVolumeDecoder"),
    "pair": ("FeatureExtractor", "FeatureShrinker", "CostVolumeEncoder", "CostVolumeDecoder"),
}
"""The official modules of each network, in the order of their weight files (``OFFICIAL_FILES``)."""
SCALE_RGB, MEAN_RGB, STD_RGB = 255.0, [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]
MIN_DEPTH, MAX_DEPTH, N_DEPTH_LEVELS = 0.25, 20.0, 64
"""The constants of the official online scripts."""
DEPS_HINT = ("pip install --no-deps --target DIR kornia==0.3.2 path==15.0.0 (the official environment's versions) "
             "and pass --official-deps DIR")


# ----------------------------------------------------------------------------------------------------------------
# the official code


@dataclass
class Official:
    """The imported official pieces: ``utils`` (dvmvs.utils), ``config`` (the ``Config`` class), ``buffer_class``
    (``KeyframeBuffer``), ``preprocess_class`` (``PreprocessImage``) and ``modules`` (name → eval-mode module)."""

    utils: types.ModuleType
    config: type
    buffer_class: type
    preprocess_class: type
    modules: dict[str, torch.nn.Module]


def _check_dependencies() -> None:
    """Exit with a message when kornia/path are missing or kornia is too new for the official code."""
    try:
        kornia = importlib.import_module("kornia")
        importlib.import_module("path")
    except ImportError as exc:
        raise SystemExit(f"the official code needs {exc.name}: {DEPS_HINT}") from exc
    if not hasattr(kornia, "depth_to_3d"):
        raise SystemExit(f"kornia {kornia.__version__} lacks the top-level functions the official code calls "
                         f"(kornia.depth_to_3d, ...): {DEPS_HINT}")


def import_official(path: Path, deps: Path | None, network: str) -> Official:
    """Import the official ``dvmvs`` package from ``path`` (``deps`` first on ``sys.path`` for kornia/path) with the
    torchvision stand-in, and build the modules of ``network`` on CPU, float32, eval mode, random weights (seed 0).
    """
    if not (path / "dvmvs" / f"{network}net" / "model.py").is_file():
        raise SystemExit(f"{path} is not a deep-video-mvs checkout (no dvmvs/{network}net/model.py)")
    sys.path[:0] = [str(p) for p in (deps, path) if p is not None]
    _torchvision_shim.install()
    _check_dependencies()
    warnings.filterwarnings("ignore", message="torch.meshgrid")  # kornia 0.3.2's, once
    model = importlib.import_module(f"dvmvs.{network}net.model")
    torch.manual_seed(0)
    modules = {name: getattr(model, name)().to(DEVICE).float().eval() for name in OFFICIAL_MODULES[network]}
    return Official(utils=importlib.import_module("dvmvs.utils"),
                    config=importlib.import_module("dvmvs.config").Config,
                    buffer_class=importlib.import_module("dvmvs.keyframe_buffer").KeyframeBuffer,
                    preprocess_class=importlib.import_module("dvmvs.dataset_loader").PreprocessImage,
                    modules=modules)


def _identity(tensor: torch.Tensor, *_: object, **__: object) -> torch.Tensor:
    """``Tensor.cuda``'s stand-in on CPU: the tensor itself."""
    return tensor


@contextlib.contextmanager
def cuda_stays_on_cpu() -> Iterator[None]:
    """``tensor.cuda()`` returns the tensor itself inside the block (the official code's hard-coded ``.cuda()``)."""
    original = torch.Tensor.cuda
    torch.Tensor.cuda = _identity  # type: ignore[method-assign]
    try:
        yield
    finally:
        torch.Tensor.cuda = original  # type: ignore[method-assign]


class OfficialInputs(NamedTuple):
    """What the official loop has prepared when its timer starts (all (1, …) float32 tensors on CPU)."""

    image: torch.Tensor
    pose: torch.Tensor
    full_K: torch.Tensor
    half_K: torch.Tensor
    lstm_K: torch.Tensor
    measurement_images: list[torch.Tensor]
    measurement_poses: list[torch.Tensor]


@dataclass
class OfficialStep:
    """The official online loop, one frame per :meth:`step` call, on CPU (see the module docstring)."""

    official: Official
    network: str
    K_33: np.ndarray
    size: tuple[int, int]
    n_measurement: int
    network_seconds: float = 0.0
    """Duration of the last official timed region."""
    buffer: object = field(init=False)
    warp_grid: torch.Tensor = field(init=False)
    lstm_state: tuple[torch.Tensor, torch.Tensor] | None = field(init=False, default=None)
    previous_depth: torch.Tensor | None = field(init=False, default=None)
    previous_pose: torch.Tensor | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        cfg = self.official.config
        cfg.test_image_width, cfg.test_image_height = self.size
        cfg.test_n_measurement_frames = self.n_measurement
        self.buffer = self.official.buffer_class(buffer_size=cfg.test_keyframe_buffer_size,
                                                 keyframe_pose_distance=cfg.test_keyframe_pose_distance,
                                                 optimal_t_score=cfg.test_optimal_t_measure,
                                                 optimal_R_score=cfg.test_optimal_R_measure,
                                                 store_return_indices=False)
        self.warp_grid = self.official.utils.get_warp_grid_for_cost_volume_calculation(
            width=int(self.size[0] / 2), height=int(self.size[1] / 2), device=DEVICE)

    @torch.no_grad()
    def step(self, image_rgb: np.ndarray, world_T_cam: np.ndarray) -> np.ndarray | None:
        """Offer a frame (uint8 RGB, camera-to-world pose); returns the (H, W) depth for a keyframe with
        measurement frames, else None. Sets :attr:`network_seconds` when it predicts."""
        image = image_rgb.astype(np.float32)  # what the official load_image returns
        response = self.buffer.try_new_keyframe(world_T_cam, image)
        if response == 3:  # tracking lost
            self.lstm_state = self.previous_depth = self.previous_pose = None
        if response != 1:
            return None
        inputs = self._inputs(image, world_T_cam)
        with cuda_stays_on_cpu():
            start = time.perf_counter()
            prediction = self._fusion(inputs) if self.network == "fusion" else self._pair(inputs)
            self.network_seconds = time.perf_counter() - start
        return prediction.cpu().numpy().squeeze()

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        """``array`` as the official script makes its tensors: float32, on the device, a batch of one."""
        return torch.from_numpy(array).float().to(DEVICE).unsqueeze(0)

    def _inputs(self, image: np.ndarray, world_T_cam: np.ndarray) -> OfficialInputs:
        """The official preprocessing of the keyframe and its best measurement frames (outside the timed region)."""
        cfg = self.official.config
        preprocessor = self.official.preprocess_class(K=self.K_33, old_width=image.shape[1],
                                                      old_height=image.shape[0], new_width=cfg.test_image_width,
                                                      new_height=cfg.test_image_height,
                                                      distortion_crop=cfg.test_distortion_crop,
                                                      perform_crop=cfg.test_perform_crop)

        def rgb(frame: np.ndarray) -> torch.Tensor:
            normalised = preprocessor.apply_rgb(image=frame, scale_rgb=SCALE_RGB, mean_rgb=MEAN_RGB, std_rgb=STD_RGB)
            return self._tensor(np.transpose(normalised, (2, 0, 1)))

        full_K = self._tensor(preprocessor.get_updated_intrinsics())
        half_K, lstm_K = full_K.clone(), full_K.clone()
        half_K[:, 0:2, :] = half_K[:, 0:2, :] / 2.0
        lstm_K[:, 0:2, :] = lstm_K[:, 0:2, :] / 32.0
        frames = self.buffer.get_best_measurement_frames(cfg.test_n_measurement_frames)
        return OfficialInputs(rgb(image), self._tensor(world_T_cam), full_K, half_K, lstm_K,
                              [rgb(frame) for _, frame in frames], [self._tensor(pose) for pose, _ in frames])

    def _encode(self, x: OfficialInputs) -> tuple[torch.Tensor, ...]:
        """Features, cost volume and encoder: (skip0, skip1, skip2, skip3, bottom)."""
        extractor, shrinker = self.official.modules["FeatureExtractor"], self.official.modules["FeatureShrinker"]
        measurement_halves = [shrinker(*extractor(image))[0] for image in x.measurement_images]
        half, quarter, one_eight, one_sixteen = shrinker(*extractor(x.image))
        cost_volume = self.official.utils.cost_volume_fusion(
            image1=half, image2s=measurement_halves, pose1=x.pose, pose2s=x.measurement_poses, K=x.half_K,
            warp_grid=self.warp_grid, min_depth=MIN_DEPTH, max_depth=MAX_DEPTH, n_depth_levels=N_DEPTH_LEVELS,
            device=DEVICE, dot_product=True)
        return self.official.modules["CostVolumeEncoder"](features_half=half, features_quarter=quarter,
                                                          features_one_eight=one_eight,
                                                          features_one_sixteen=one_sixteen, cost_volume=cost_volume)

    def _pair(self, x: OfficialInputs) -> torch.Tensor:
        """The timed region of ``pairnet/run-testing-online.py``: the full-resolution depth (1, H, W)."""
        skip0, skip1, skip2, skip3, bottom = self._encode(x)
        return self.official.modules["CostVolumeDecoder"](x.image, skip0, skip1, skip2, skip3, bottom)[0]

    def _depth_hypothesis(self, x: OfficialInputs) -> torch.Tensor:
        """The previous depth warped into this keyframe at 1/32 (zeros without a previous depth)."""
        width, height = self.size
        if self.previous_depth is None:
            return torch.zeros(size=(1, 1, int(height / 32.0), int(width / 32.0))).to(DEVICE)
        estimate = self.official.utils.get_non_differentiable_rectangle_depth_estimation(
            reference_pose_torch=x.pose, measurement_pose_torch=self.previous_pose,
            previous_depth_torch=self.previous_depth, full_K_torch=x.full_K, half_K_torch=x.half_K,
            original_height=height, original_width=width)
        return torch.nn.functional.interpolate(input=estimate, scale_factor=(1.0 / 16.0), mode="nearest")

    def _fusion(self, x: OfficialInputs) -> torch.Tensor:
        """The timed region of ``fusionnet/run-testing-online.py``: the full-resolution depth (1, H, W)."""
        skip0, skip1, skip2, skip3, bottom = self._encode(x)
        self.lstm_state = self.official.modules["LSTMFusion"](
            current_encoding=bottom, current_state=self.lstm_state, previous_pose=self.previous_pose,
            current_pose=x.pose, estimated_current_depth=self._depth_hypothesis(x), camera_matrix=x.lstm_K)
        prediction = self.official.modules["CostVolumeDecoder"](x.image, skip0, skip1, skip2, skip3,
                                                                self.lstm_state[0])[0]
        self.previous_depth = prediction.view(1, 1, self.size[1], self.size[0])
        self.previous_pose = x.pose
        return prediction


# ----------------------------------------------------------------------------------------------------------------
# videomvs


def videomvs_network(official: Official, network: str) -> torch.nn.Module:
    """``build_network(network)`` (the paper architecture) holding the official modules' (random) weights, loaded
    with videomvs's official-weight key mapping, so that both compute the same depth."""
    states = {file_name: official.modules[name].state_dict()
              for file_name, name in zip(OFFICIAL_FILES[network], OFFICIAL_MODULES[network], strict=True)}
    model = build_network(network)
    load_state_dict_strict(model, convert_official_state(states), "the official modules' random weights")
    return model.to(DEVICE).eval()


# ----------------------------------------------------------------------------------------------------------------
# measurement


@dataclass
class Column:
    """One timed column: its per-keyframe seconds, and for videomvs the relative depth differences to official."""

    label: str
    seconds: list[float] = field(default_factory=list)
    extra_seconds: list[float] = field(default_factory=list)
    """official: the whole step (keyframe selection and preprocessing included)."""
    depth_differences: list[float] = field(default_factory=list)


def _max_relative_difference(depth: np.ndarray, reference: np.ndarray) -> float:
    """max |depth − reference| / reference over the pixels."""
    return float(np.max(np.abs(depth.astype(np.float64) - reference) / reference))


def _run(name: str, official_step: OfficialStep, predictors: dict[str, OnlineDepthPredictor], image: np.ndarray,
         pose: np.ndarray, index: int) -> tuple[np.ndarray | None, float]:
    """One frame through one column: (its depth, or None when it predicts nothing; the seconds its step took)."""
    start = time.perf_counter()
    if name == OFFICIAL:
        depth = official_step.step(image, pose)
    else:
        prediction = predictors[name].step(image, pose, index=index)
        depth = None if prediction is None else prediction.depth
    return depth, time.perf_counter() - start


def measure(args: argparse.Namespace, official_step: OfficialStep, predictors: dict[str, OnlineDepthPredictor],
            size: tuple[int, int]) -> tuple[Column, dict[str, Column]]:
    """Run the stream through the official step and every predictor, interleaved frame by frame (the order rotates
    every frame); keep the times of the keyframes from index ``warmup + measurement_frames`` on.

    Returns:
        The official column (``seconds``: its timed region; ``extra_seconds``: its whole step) and the videomvs
        columns by dtype (``seconds``: the step; ``depth_differences``: largest relative difference to official).
    """
    official = Column(OFFICIAL)
    columns = {name: Column(name) for name in predictors}
    first_measured = args.warmup + args.measurement_frames
    names = [OFFICIAL, *predictors]
    for i, image, pose in _stream(size[0], size[1], first_measured + args.keyframes):
        depths, seconds = {}, {}
        for name in names[i % len(names):] + names[:i % len(names)]:
            depths[name], seconds[name] = _run(name, official_step, predictors, image, pose, i)
        if i < first_measured or depths[OFFICIAL] is None:
            continue
        official.seconds.append(official_step.network_seconds)
        official.extra_seconds.append(seconds[OFFICIAL])
        for name, column in columns.items():
            if depths[name] is None:
                raise RuntimeError(f"videomvs {name} predicted nothing at frame {i}, where the official code did")
            column.seconds.append(seconds[name])
            column.depth_differences.append(_max_relative_difference(depths[name], depths[OFFICIAL]))
    return official, columns


def _ms(seconds: list[float]) -> float:
    """The median of ``seconds``, in milliseconds."""
    return 1000.0 * float(np.median(seconds))


def summary(args: argparse.Namespace, size: tuple[int, int], official: Column, columns: dict[str, Column]) -> dict:
    """The results as one JSON-ready dict (medians in ms, speed-ups official timed region / videomvs step)."""
    official_ms = _ms(official.seconds)
    return {
        "cpu": cpu.cpu_capabilities().describe(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "network": args.network,
        "size": list(size),
        "measurement_frames": args.measurement_frames,
        "keyframes": len(official.seconds),
        "warmup": args.warmup,
        "official_ms": official_ms,
        "official_whole_step_ms": _ms(official.extra_seconds),
        "videomvs_ms": {name: _ms(c.seconds) for name, c in columns.items()},
        "speedup": {name: official_ms / _ms(c.seconds) for name, c in columns.items()},
        "max_relative_depth_difference": {name: max(c.depth_differences) for name, c in columns.items()},
        "official_source": str(args.official),
    }


def print_table(result: dict) -> None:
    """Print :func:`summary`'s result as a table."""
    width, height = result["size"]
    print(f"CPU: {result['cpu']}; torch {result['torch']}; {result['threads']} threads")
    print(f"{result['network']}net {width}x{height}, float32, {result['measurement_frames']} measurement frames, "
          f"every frame a keyframe; median over {result['keyframes']} keyframes (ms per keyframe):")
    print(f"  {'official (timed region)':<28}{result['official_ms']:10.1f}")
    print(f"  {'official (whole step)':<28}{result['official_whole_step_ms']:10.1f}")
    for name, ms in result["videomvs_ms"].items():
        print(f"  {'videomvs ' + name:<28}{ms:10.1f}   {result['speedup'][name]:5.2f}x faster   "
              f"(depth vs official: max rel. diff {result['max_relative_depth_difference'][name]:.1e})")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command-line options (see the module docstring); exits on bad values."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--official", type=Path, required=True, help="a checkout of deep-video-mvs")
    parser.add_argument("--official-deps", type=Path, default=None,
                        help="folder holding kornia 0.3.2 and path 15.0.0 (pip install --no-deps --target DIR)")
    parser.add_argument("--network", choices=("fusion", "pair"), default="fusion")
    parser.add_argument("--size", default="320x256", help="network input WIDTHxHEIGHT (multiples of 32)")
    parser.add_argument("--measurement-frames", type=int, default=2)
    parser.add_argument("--keyframes", type=int, default=20, help="measured keyframes")
    parser.add_argument("--warmup", type=int, default=3, help="keyframes run before measuring")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--dtypes", nargs="+", default=["float32-exact", "float32"],
                        choices=("float32-exact", "float32", "bfloat16"),
                        help="videomvs precisions timed (bfloat16: where the CPU has native bf16)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args(argv)
    if args.keyframes < 1 or args.warmup < 0 or args.measurement_frames < 1:
        parser.error("--keyframes and --measurement-frames must be ≥ 1, --warmup ≥ 0")
    return args


def main(argv: list[str] | None = None) -> int:
    """Build both sides, measure, print; returns the exit status."""
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    size = parse_network_size(args.size)
    width, height = size
    K_33 = np.array([[0.9 * width, 0, width / 2 - 0.5], [0, 0.9 * width, height / 2 - 0.5], [0, 0, 1]], np.float32)
    official = import_official(args.official, args.official_deps, args.network)
    official_step = OfficialStep(official, args.network, K_33, size, args.measurement_frames)
    model = videomvs_network(official, args.network)
    predictors = {dtype: OnlineDepthPredictor(model, K_33, size, network_size=size, device=DEVICE,
                                              n_measurement=args.measurement_frames, dtype=dtype)
                  for dtype in args.dtypes}
    result = summary(args, size, *measure(args, official_step, predictors, size))
    if args.json:
        print(json.dumps(result))
    else:
        print_table(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
