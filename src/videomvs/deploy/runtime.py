"""The onnxruntime backend: :class:`OnnxNetwork` runs one online step on the exported graphs.

It has the interface :class:`videomvs.OnlineDepthPredictor` uses of a network — :meth:`OnnxNetwork.features` and
:meth:`OnnxNetwork.step`, returning the same :class:`~videomvs.models.NetworkOutput` and
:class:`~videomvs.models.FusionState` — so the predictor's keyframe buffer, measurement feature cache and fusion
state run unchanged on it (:func:`onnx_predictor`). Between the graphs it computes, with ``videomvs.geometry``, what
the graphs take as inputs (``docs/deployment.md``):

* ``cost_volume: host`` (the default export): the plane-sweep cost volume itself, with
  :meth:`videomvs.models.PairNet.cost_volume` — the very code the PyTorch backend runs (``geometry.cost_volume``:
  the fused Numba kernel on the CPU, ``grid_sample`` without Numba), on torch's CPU threads — fed to the
  ``encoder`` graph; any number of measurement frames;
* ``cost_volume: graph``: the plane-sweep sampling grids of every measurement frame (``geometry.plane_sweep_grid``
  in float32, as the PyTorch backend's ``grid_sample`` cost volume; the fused kernel forms the positions in
  float64, which is 3.5× slower here and changes the depth by less than 1e-4), padded to the graph's M frames with
  weight 0, fed to the ``cost_encoder`` graph;
* for the fusion network, the z-buffered depth hypothesis (the previous depth projected into the current view,
  ``FusionNet.depth_hypothesis`` itself), the relative pose ``prev_T_cur`` and the 1/32 intrinsics of the
  hidden-state warp, which runs inside the ``cell`` graph.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import torch

from videomvs import geometry
from videomvs.deploy import require_onnxruntime
from videomvs.deploy.graphs import COST_VOLUME_NAME, DECODER_OUTPUTS, FEATURE_NAMES, SKIP_NAMES
from videomvs.deploy.manifest import GraphSpec, Manifest, OnnxFolderError, read_manifest, sha256_file
from videomvs.errors import ConfigError
from videomvs.models import ArchConfig, FusionNet, FusionState, NetworkOutput, PairNet
from videomvs.models.decoder import DepthOutput
from videomvs.models.networks import Features, StepHooks

if TYPE_CHECKING:
    from videomvs.online import LoadedNetwork

DEFAULT_MEASUREMENT_FRAMES = 2
"""Measurement frames per keyframe of :func:`onnx_predictor` for a ``host``-layout export (as ``predict``)."""
_ORT_TYPES = {"float32": "tensor(float)", "float16": "tensor(float16)", "int64": "tensor(int64)"}
"""numpy dtype name → the type string onnxruntime reports for a graph input or output."""


def session_options(ort: Any, threads: int | None) -> Any:
    """onnxruntime session options: ``threads`` intra-op threads (default: torch's thread count), all graph
    optimisations, and no spin-waiting when ``OMP_WAIT_POLICY=PASSIVE`` (set by videomvs when the cores are busy,
    ``videomvs._openmp``), as the PyTorch backend's OpenMP threads."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads or torch.get_num_threads())
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if os.environ.get("OMP_WAIT_POLICY", "").strip().upper() == "PASSIVE":
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


def open_session(ort: Any, path: Path, spec: GraphSpec, options: Any, providers: Sequence[str]) -> Any:
    """An inference session of one graph whose inputs and outputs are checked against the manifest.

    Raises:
        OnnxFolderError: onnxruntime cannot load the file, or its interface differs from ``spec``.
    """
    try:
        session = ort.InferenceSession(str(path), options, providers=list(providers))
    except Exception as exc:  # noqa: BLE001  (onnxruntime raises its own exception types)
        raise OnnxFolderError(f"{path}: onnxruntime cannot load the graph ({type(exc).__name__}: {exc})") from None
    for kind, got, want in (("input", session.get_inputs(), spec.inputs), ("output", session.get_outputs(),
                                                                             spec.outputs)):
        have = [(v.name, tuple(v.shape), v.type) for v in got]
        expected = [(t.name, t.shape, _ORT_TYPES.get(t.dtype, t.dtype)) for t in want]
        if not all(_same_tensor(h, e) for h, e in zip(have, expected)) or len(have) != len(expected):
            raise OnnxFolderError(f"{path}: the graph's {kind}s are {have}, but the manifest says {expected}")
    return session


def _same_tensor(have: tuple, expected: tuple) -> bool:
    """Name, type and shape agree; a dimension the graph leaves symbolic (not an int) matches any size."""
    (name, shape, kind), (want_name, want_shape, want_kind) = have, expected
    return (name == want_name and kind == want_kind and len(shape) == len(want_shape)
            and all(not isinstance(d, int) or d == w for d, w in zip(shape, want_shape)))


def _numpy(t: torch.Tensor) -> np.ndarray:
    """A float32 C-contiguous numpy view (or copy) of a CPU tensor, for onnxruntime."""
    return np.ascontiguousarray(t.detach().to("cpu", torch.float32).numpy())


class OnnxNetwork:
    """A pair or fusion network whose online step runs on the onnxruntime graphs of an export folder.

    Args:
        folder: a folder written by ``videomvs export-onnx`` (``manifest.json`` + ``*.onnx``).
        threads: intra-op threads of every session (default: ``torch.get_num_threads()``).
        providers: onnxruntime execution providers (default: the CPU provider).
        verify_files: check every graph's SHA-256 against the manifest before loading it.

    Attributes:
        manifest: the folder's :class:`Manifest`; arch: its :class:`ArchConfig`; network_name: ``pair``/``fusion``;
            cost_volume_layout: ``host`` / ``graph`` (where the cost volume is computed).
        weights_metadata: ``network``, ``arch`` and ``provenance`` (``input_size`` = the graphs' network size), as
            :func:`videomvs.weights.load_weights` attaches to a model.

    Raises:
        OnnxFolderError: a missing, incomplete or corrupt folder (see :func:`read_manifest`), or graphs whose
            interface differs from the manifest.
        MissingDependencyError: onnxruntime is not installed.
    """

    def __init__(self, folder: str | os.PathLike, *, threads: int | None = None,
                 providers: Sequence[str] = ("CPUExecutionProvider",), verify_files: bool = True) -> None:
        ort = require_onnxruntime()
        self.folder = Path(folder)
        self.manifest: Manifest = read_manifest(self.folder, verify_files=verify_files)
        try:
            self.arch = ArchConfig.from_dict(self.manifest.arch)
        except (TypeError, ValueError) as exc:
            raise OnnxFolderError(f"{self.folder / 'manifest.json'}: bad 'arch' ({exc})") from None
        self.network_name = self.manifest.network
        self.cost_volume_layout = self.manifest.cost_volume
        width, height = self.manifest.network_size
        self.weights_metadata = {"network": self.network_name, "arch": self.arch.to_dict(),
                                 "provenance": {**(self.manifest.weights.get("provenance") or {}),
                                                "input_size": [width, height]}}
        options = session_options(ort, threads)
        self.sessions = {name: open_session(ort, self.folder / self.manifest.graphs[name].file,
                                            self.manifest.graphs[name], options, providers)
                         for name in self.manifest.graph_names}
        self._planes = geometry.depth_planes(self.arch.n_planes, self.arch.min_depth, self.arch.max_depth)
        self._state_shape = self.manifest.graphs[self.manifest.encoder_graph].outputs[-1].shape  # the bottleneck's

    # ---- what OnlineDepthPredictor asks of a model --------------------------------------------------------
    def eval(self) -> OnnxNetwork:
        """No-op (the graphs are inference graphs)."""
        return self

    def to(self, dtype: torch.dtype | None = None, *args: object, **kwargs: object) -> OnnxNetwork:
        """No-op for float32 (the graphs' inputs and outputs are float32); any other dtype is refused."""
        if isinstance(dtype, torch.dtype) and dtype != torch.float32:
            raise ConfigError(f"the onnxruntime backend runs float32 inputs and outputs, not {dtype} (the graphs' "
                              "precision is chosen at export: videomvs export-onnx --dtype)")
        return self

    def _run(self, name: str, feed: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """Run one graph; returns its outputs by name as CPU tensors (sharing the arrays' memory)."""
        session = self.sessions[name]
        outputs = session.run(None, {i.name: feed[i.name] for i in session.get_inputs()})
        return {o.name: torch.from_numpy(a) for o, a in zip(session.get_outputs(), outputs)}

    def features(self, image_b3hw: torch.Tensor) -> Features:
        """FPN features (1/2, 1/4, 1/8, 1/16) of a normalised (1, 3, H, W) image at the graphs' network size."""
        want = self.manifest.graphs["features"].inputs[0].shape
        if tuple(image_b3hw.shape) != want:
            raise ValueError(f"the ONNX graphs take images of shape {want} (network size "
                             f"{self.manifest.network_size[0]}x{self.manifest.network_size[1]}), got "
                             f"{tuple(image_b3hw.shape)}")
        out = self._run("features", {"image": _numpy(image_b3hw)})
        return tuple(out[name] for name in FEATURE_NAMES)  # type: ignore[return-value]

    # ---- host geometry ----------------------------------------------------------------------------------
    def depth_planes(self, like: torch.Tensor) -> torch.Tensor:
        """(D,) plane depths in ``like``'s dtype and device: :meth:`PairNet.depth_planes` (it reads only
        ``self.arch``)."""
        return PairNet.depth_planes(self, like)  # type: ignore[arg-type]

    def cost_volume(self, ref_half: torch.Tensor, src_halves: Sequence[torch.Tensor], world_T_ref: torch.Tensor,
                    world_T_srcs: Sequence[torch.Tensor], K_full_b33: torch.Tensor) -> torch.Tensor:
        """The cost volume the ``encoder`` graph takes (``host`` layout): the PyTorch network's own
        :meth:`PairNet.cost_volume` (it reads only ``self.arch`` and :meth:`depth_planes`), i.e.
        ``geometry.cost_volume`` — the fused Numba kernel on the CPU — so both backends compute the same numbers.

        Args:
            ref_half: (1, C, H/2, W/2) reference features; src_halves: n ≥ 1 measurement features of that shape.
            world_T_ref: (1, 4, 4) reference pose; world_T_srcs: n poses (1, 4, 4).
            K_full_b33: (1, 3, 3) intrinsics at the network resolution.

        Returns:
            (1, D, H/2, W/2) cost volume, mean over the n frames (channels-last strides, as the kernel returns it).
        """
        return PairNet.cost_volume(self, ref_half, src_halves, world_T_ref, world_T_srcs,  # type: ignore[arg-type]
                                   K_full_b33)

    def cost_grids(self, world_T_ref: torch.Tensor, world_T_srcs: Sequence[torch.Tensor], K_b33: torch.Tensor
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Sampling grids and frame weights of the ``cost_encoder`` graph (``graph`` layout).

        Args:
            world_T_ref: (1, 4, 4) reference pose; world_T_srcs: n ≤ M measurement poses (1, 4, 4).
            K_b33: (1, 3, 3) intrinsics at the network resolution.

        Returns:
            ``(grids (M, D, H/2, W/2, 2) float32, weights (M,) float32)``: ``geometry.plane_sweep_grid`` of each
            frame, the last M − n frames repeating the first with weight 0; weights 1/n.
        """
        n, m = len(world_T_srcs), self.manifest.measurement_frames
        if not 1 <= n <= m:
            raise ValueError(f"the ONNX graphs take 1 … {m} measurement frames, got {n}")
        width, height = self.manifest.network_size
        K_half = geometry.scale_intrinsics(K_b33, 0.5, 0.5).float()
        ref = world_T_ref.float()
        grids = [geometry.plane_sweep_grid(ref, pose.float(), K_half, self._planes, height // 2, width // 2,
                                           official_grid=self.arch.official_grid)[0] for pose in world_T_srcs]
        grids += [grids[0]] * (m - n)
        weights = np.array([1.0 / n] * n + [0.0] * (m - n), np.float32)
        return np.ascontiguousarray(torch.stack(grids).float().numpy()), weights

    def _measurement(self, src_halves: Sequence[torch.Tensor]) -> np.ndarray:
        """(M, C, H/2, W/2) measurement features, zero-padded to the graph's M frames."""
        frames = [_numpy(h)[0] for h in src_halves]
        frames += [np.zeros_like(frames[0])] * (self.manifest.measurement_frames - len(frames))
        return np.stack(frames)

    # ---- one online step --------------------------------------------------------------------------------
    def step(
        self,
        features: Features,
        src_halves: Sequence[torch.Tensor],
        world_T_ref: torch.Tensor,
        world_T_srcs: Sequence[torch.Tensor],
        K_b33: torch.Tensor,
        image_b3hw: torch.Tensor,
        state: FusionState | None = None,
        *,
        depth_hypothesis: torch.Tensor | None = None,
        flip: bool = False,
        hooks: StepHooks | None = None,
    ) -> NetworkOutput:
        """One prediction from computed features, as :meth:`videomvs.models.PairNet.step` (same arguments).

        Stages reported to ``hooks.record``: ``host`` layout: ``cost_volume`` (host, the fused kernel),
        ``encoder`` (graph), as the PyTorch backend; ``graph`` layout: ``cost_grids`` (host),
        ``cost_volume_encoder`` (graph); then ``state_warp_cell`` (fusion: host z-buffer + ``cell`` graph),
        ``decoder``. ``flip`` (a training augmentation) is refused.

        Returns:
            :class:`NetworkOutput` with the depth at all scales, the fusion network's next state, and ``extras``
            ``bottleneck``, ``cost_volume`` (``host`` layout) (+ fusion: ``warp_depth_half``, ``warp_depth``,
            ``hidden_warped`` once a state exists).
        """
        if flip:
            raise ValueError("flip is a training augmentation; the ONNX backend does not run it")
        hooks = hooks or StepHooks()
        extras: dict[str, torch.Tensor] = {}
        if self.cost_volume_layout == "host":
            encoded = self._encode_host(features, src_halves, world_T_ref, world_T_srcs, K_b33, hooks, extras)
        else:
            encoded = self._encode_graph(features, src_halves, world_T_ref, world_T_srcs, K_b33, hooks)
        extras["bottleneck"] = encoded["bottleneck"]
        bottom, new_state = encoded["bottleneck"], None
        if self.network_name == "fusion":
            image_hw = (image_b3hw.shape[-2], image_b3hw.shape[-1])
            hidden, cell = self._fuse(bottom, state, world_T_ref, K_b33, image_hw, depth_hypothesis, extras)
            hooks.done("state_warp_cell")
            bottom = hidden
        decoded = self._run("decoder", {"image": _numpy(image_b3hw), "bottom": _numpy(bottom),
                                        **{name: _numpy(encoded[name]) for name in SKIP_NAMES}})
        hooks.done("decoder")
        depth = DepthOutput(*[[decoded[name] for name in DECODER_OUTPUTS[i:i + 5]] for i in (0, 5, 10)])
        if self.network_name == "fusion":
            new_state = FusionState(hidden=hidden, cell=cell, depth_b1hw=depth.depth_full.to(K_b33.dtype),
                                    world_T_cam=world_T_ref)
        return NetworkOutput(depth=depth, state=new_state, extras=extras)

    def _encode_host(self, features: Features, src_halves: Sequence[torch.Tensor], world_T_ref: torch.Tensor,
                     world_T_srcs: Sequence[torch.Tensor], K_b33: torch.Tensor, hooks: StepHooks,
                     extras: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``host`` layout: :meth:`cost_volume` on the host (into ``extras["cost_volume"]``), then the ``encoder``
        graph; returns its outputs (the four skips and ``bottleneck``) by name."""
        cost = self.cost_volume(features[0], src_halves, world_T_ref, world_T_srcs, K_b33)
        extras["cost_volume"] = cost
        hooks.done("cost_volume")
        feed = {name: _numpy(f) for name, f in zip(FEATURE_NAMES, features)}
        feed[COST_VOLUME_NAME] = _numpy(cost.to(features[0].dtype))
        encoded = self._run("encoder", feed)
        hooks.done("encoder")
        return encoded

    def _encode_graph(self, features: Features, src_halves: Sequence[torch.Tensor], world_T_ref: torch.Tensor,
                      world_T_srcs: Sequence[torch.Tensor], K_b33: torch.Tensor, hooks: StepHooks
                      ) -> dict[str, torch.Tensor]:
        """``graph`` layout: :meth:`cost_grids` on the host, then the ``cost_encoder`` graph; returns its outputs
        (the four skips and ``bottleneck``) by name."""
        grids, weights = self.cost_grids(world_T_ref, world_T_srcs, K_b33)
        feed = {name: _numpy(f) for name, f in zip(FEATURE_NAMES, features)}
        feed.update(measurement_features_half=self._measurement(src_halves), cost_grids=grids,
                    measurement_weights=weights)
        hooks.done("cost_grids")
        encoded = self._run("cost_encoder", feed)
        hooks.done("cost_volume_encoder")
        return encoded

    def depth_hypothesis(self, state: FusionState, world_T_cur: torch.Tensor, K_full_b33: torch.Tensor,
                         image_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """The previous prediction z-buffered into the current camera at 1/2 and 1/32: the PyTorch network's own
        :meth:`FusionNet.depth_hypothesis` (it reads only ``self.arch``), so both backends take the same decisions."""
        return FusionNet.depth_hypothesis(self, state, world_T_cur, K_full_b33, image_hw)  # type: ignore[arg-type]

    def _fuse(self, bottleneck: torch.Tensor, state: FusionState | None, world_T_cur: torch.Tensor,
              K_b33: torch.Tensor, image_hw: tuple[int, int], depth_hypothesis: torch.Tensor | None,
              extras: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Inputs of the ``cell`` graph (as ``FusionNet.fuse``: zero state and no warp without a previous state),
        then the graph; returns (hidden, cell)."""
        zeros = torch.zeros(self._state_shape)
        hidden, cell = (zeros, zeros) if state is None else (state.hidden, state.cell)
        warp_depth = torch.zeros(1, 1, *self._state_shape[-2:])  # ≤ 0.01 everywhere: the warp gives zeros
        prev_T_cur = torch.eye(4)[None]
        if state is not None and self.arch.fusion == "warped":
            if depth_hypothesis is None:
                extras["warp_depth_half"], depth_hypothesis = self.depth_hypothesis(state, world_T_cur, K_b33,
                                                                                    image_hw)
            warp_depth = extras["warp_depth"] = depth_hypothesis
            prev_T_cur = geometry.relative_pose(state.world_T_cam, world_T_cur)
        K_lstm = geometry.scale_intrinsics(K_b33, 1.0 / 32.0, 1.0 / 32.0)
        out = self._run("cell", {"bottleneck": _numpy(bottleneck), "hidden": _numpy(hidden), "cell": _numpy(cell),
                                 "warp_depth": _numpy(warp_depth), "prev_T_cur": _numpy(prev_T_cur),
                                 "K_lstm": _numpy(K_lstm)})
        if state is not None and "hidden_warped" in out:
            extras["hidden_warped"] = out["hidden_warped"]
        return out["hidden_next"], out["cell_next"]


# ----------------------------------------------------------------------------------------------------------
def check_run_options(
    manifest: Manifest,
    source: Path,
    *,
    network: str | None = None,
    network_size: tuple[int, int] | None = None,
    measurement_frames: int | None = None,
    weights: Path | None = None,
) -> None:
    """Refuse a run whose options do not fit the exported graphs (``predict --backend onnxruntime``).

    Args:
        manifest: the export's manifest; source: its folder (for the messages).
        network: the requested network (``--network``), if any.
        network_size: the requested (width, height) (``--size``), if any.
        measurement_frames: the requested measurement frames per keyframe, if any.
        weights: a weights file the graphs must have been exported from (``--weights``), if any.

    Raises:
        OnnxFolderError: another network, another network size, more measurement frames than a ``graph``-layout
            export takes (a ``host``-layout export takes any number), or graphs exported from other weights —
            naming the folder, what it holds and what was asked.
    """
    where = f"the ONNX graphs in {source}"
    if network is not None and network != manifest.network:
        raise OnnxFolderError(f"{where} are the {manifest.network} network, but --network {network} was requested")
    if network_size is not None and tuple(network_size) != tuple(manifest.network_size):
        w, h = manifest.network_size
        raise OnnxFolderError(f"{where} are fixed to the network size {w}x{h}, but {network_size[0]}x"
                              f"{network_size[1]} was requested; export again with --size "
                              f"{network_size[0]}x{network_size[1]}, or leave --size out")
    most = manifest.measurement_frames  # None: the host layout's cost volume takes any number
    if measurement_frames is not None and most is not None and measurement_frames > most:
        raise OnnxFolderError(f"{where} take at most {most} measurement frames (cost volume in the graph), but "
                              f"{measurement_frames} were requested; export again with --measurement-frames "
                              f"{measurement_frames}, or with --cost-volume host (any number)")
    if weights is not None:
        if not Path(weights).is_file():
            raise ConfigError(f"weights file not found: {weights}")
        if sha256_file(weights) != manifest.weights.get("sha256"):
            raise OnnxFolderError(f"{where} were exported from {manifest.weights.get('file')} (SHA-256 "
                                  f"{str(manifest.weights.get('sha256'))[:12]}…), not from {weights}")


def load_onnx_network(folder: str | os.PathLike, *, threads: int | None = None,
                      verify_files: bool = True) -> LoadedNetwork:
    """The onnxruntime network of an export folder, with what ``videomvs predict`` records of its weights.

    Args:
        folder: a ``videomvs export-onnx`` folder.
        threads: onnxruntime intra-op threads (default: torch's thread count).
        verify_files: check every graph's SHA-256 against the manifest (off when already checked).

    Returns:
        A :class:`~videomvs.online.LoadedNetwork`: the :class:`OnnxNetwork`, the weights file name the manifest
        records, the network name, the weights metadata and the graphs' network size.
    """
    from videomvs.online import LoadedNetwork

    model = OnnxNetwork(folder, threads=threads, verify_files=verify_files)
    manifest = model.manifest
    return LoadedNetwork(model=model, weights=manifest.weights.get("file"), network=manifest.network,
                         metadata=model.weights_metadata, network_size=manifest.network_size)


def onnx_predictor(
    folder: str | os.PathLike,
    K_33: np.ndarray,
    image_size: tuple[int, int],
    *,
    measurement_frames: int | None = None,
    threads: int | None = None,
    **options: Any,
):
    """An :class:`videomvs.OnlineDepthPredictor` on the onnxruntime graphs of ``folder``.

    Args:
        folder: a ``videomvs export-onnx`` folder.
        K_33: (3, 3) intrinsics of the input images; image_size: their (width, height).
        measurement_frames: measurement frames per keyframe (default: a ``graph``-layout export's M, else 2;
            at most M in the ``graph`` layout).
        threads: onnxruntime intra-op threads (default: torch's thread count).
        **options: further :class:`~videomvs.OnlineDepthPredictor` arguments (``crop``, ``keep_outputs``, …).

    Returns:
        A fresh predictor at the graphs' network size, float32.
    """
    from videomvs.online import OnlineDepthPredictor

    network = OnnxNetwork(folder, threads=threads)
    m = measurement_frames
    if m is None:
        m = network.manifest.measurement_frames or DEFAULT_MEASUREMENT_FRAMES
    check_run_options(network.manifest, Path(folder), measurement_frames=m)
    options.setdefault("dtype", "float32-exact")  # the graphs run as exported; no torch network to prepare
    return OnlineDepthPredictor(network, K_33, image_size, network_size=network.manifest.network_size,
                                n_measurement=m, **options)
