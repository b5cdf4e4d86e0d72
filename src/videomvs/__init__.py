"""videomvs: DeepVideoMVS (Duzceker et al., CVPR 2021) on current PyTorch.

Online dense depth from posed video with a plane-sweep cost volume and a
ConvLSTM at the bottleneck whose hidden state is warped between frames.
See ``docs/conventions.md`` for frames, axes and units, and the README's "Python API" section for the streaming
API::

    import videomvs

    predictor = videomvs.OnlineDepthPredictor.from_weights(K, image_size=(W, H))
    prediction = predictor.step(rgb, world_T_cam)  # None for frames that are not keyframes

The public names (:data:`__all__`) are imported on first access, so ``import videomvs`` stays light (no torch)
and the command line starts fast.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from videomvs._lazy import lazy_exports
from videomvs._openmp import choose_wait_policy as _choose_wait_policy

# OpenMP threads sleep instead of spin-waiting when other processes are busy on the cores (videomvs._openmp).
_choose_wait_policy()

__version__ = "0.1.0"

_LAZY: dict[str, str] = {
    "OnlineDepthPredictor": "videomvs.online",
    "Prediction": "videomvs.online",
    "KeyframeEvent": "videomvs.keyframes",
    "load_weights": "videomvs.weights",
    "bundled_weights": "videomvs.weights",
    "VideomvsError": "videomvs.errors",
    "WeightsError": "videomvs.errors",
}
"""Public name → the module that defines it (imported on first attribute access)."""

__all__ = [
    "OnlineDepthPredictor",
    "Prediction",
    "KeyframeEvent",
    "load_weights",
    "bundled_weights",
    "VideomvsError",
    "WeightsError",
]

if TYPE_CHECKING:
    from videomvs.errors import VideomvsError, WeightsError
    from videomvs.keyframes import KeyframeEvent
    from videomvs.online import OnlineDepthPredictor, Prediction
    from videomvs.weights import bundled_weights, load_weights


__getattr__, __dir__ = lazy_exports(__name__, _LAZY, __all__, globals())
