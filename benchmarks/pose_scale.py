#!/usr/bin/env python3
"""Cost-volume reliance: does the predicted depth follow the camera poses, or a monocular prior?

    .venv/bin/python benchmarks/pose_scale.py SCENE --weights W [--network pair|fusion] [--max-frames N] [--json OUT]

The scene is predicted online with the weights (``OnlineDepthPredictor``, dtype ``float32-exact``); its keyframe
index lines (reference and measurement frames) are then replayed in the bulk mode of ``predict_scene`` with the
unscaled poses and with every camera translation scaled by 0.8 and by 1.25 — the same images, the same keyframes and
measurement frames. A network that measures depth from the cost volume predicts depth scaled by the same factor
(the scene is the same up to scale); a network that predicts from the image alone does not move. For each factor
``s`` it reports the median over keyframes of the per-keyframe median depth ratio ``r`` (scaled / unscaled) and the
**reliance** ``ln r / ln s`` (1.0 = depth follows the poses, 0 = pure monocular prior); ``reliance`` overall is the
mean of the two. TRAINING.md, "Cost-volume reliance".
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

#: The translation factors.
FACTORS = (0.8, 1.25)


class ScaledScene:
    """A scene whose camera translations are multiplied by ``factor`` (images, names and K unchanged).

    Args:
        scene: a :class:`videomvs.data.scene.Scene` (or anything with ``world_T_cam``, ``image``, ``names``,
            ``index_of``, ``image_size``, ``K`` and ``len``).
        factor: the translation factor.
    """

    def __init__(self, scene, factor: float) -> None:
        self._scene = scene
        self.world_T_cam = np.array(scene.world_T_cam, dtype=np.float64, copy=True)
        self.world_T_cam[:, :3, 3] *= factor
        self.names = scene.names
        self.image_size = scene.image_size
        self.K = scene.K

    def __len__(self) -> int:
        return len(self._scene)

    def image(self, i: int) -> np.ndarray:
        """Image ``i`` of the underlying scene."""
        return self._scene.image(i)

    def index_of(self, name: str) -> int:
        """Frame index of image ``name``."""
        return self._scene.index_of(name)


def reliance(ratio: float, factor: float) -> float:
    """``ln(ratio) / ln(factor)``: 1 when depth scales with the translations, 0 when it ignores them.

    Args:
        ratio: median depth ratio (scaled / unscaled), > 0.
        factor: translation factor (≠ 1).
    Returns:
        The reliance.
    """
    return math.log(ratio) / math.log(factor)


def median_ratio(scaled: Sequence[np.ndarray], reference: Sequence[np.ndarray]) -> float:
    """Median over keyframes of the per-keyframe median of ``scaled / reference`` (pixels where both are > 0)."""
    per_frame = []
    for a, b in zip(scaled, reference, strict=True):
        ok = (a > 0) & (b > 0) & np.isfinite(a) & np.isfinite(b)
        per_frame.append(float(np.median(a[ok] / b[ok])))
    return float(np.median(per_frame))


def _predictor(scene, weights: Path, network: str | None, network_size: tuple[int, int] | None = None):
    from videomvs.online import OnlineDepthPredictor

    return OnlineDepthPredictor.from_weights(scene.K, scene.image_size, weights, network, dtype="float32-exact",
                                             network_size=network_size)


def measure(scene, weights: Path, network: str | None = None, max_frames: int | None = None,
            factors: Sequence[float] = FACTORS, progress: bool = False,
            network_size: tuple[int, int] | None = None) -> dict:
    """Predict ``scene`` online, then replay its keyframes with translations scaled by 1 and each factor.

    Args:
        scene: a loaded scene (:func:`videomvs.data.scene.load_scene`).
        weights: a ``.safetensors`` weights file.
        network: ``"pair"`` or ``"fusion"``; default: the one stored in the weights.
        max_frames: only the first N frames.
        factors: translation factors.
        progress: progress bars.
        network_size: network input (width, height); default: the size stored in the weights.
    Returns:
        ``{"network", "keyframes", "index_lines", "online_vs_bulk", "factors": {s: {"ratio", "reliance"}},
        "reliance"}``; ``online_vs_bulk`` is the largest relative difference between the online run and its
        bulk replay with the unscaled poses (0 when the replay reproduces it).
    """
    from videomvs.online import predict_scene

    online_predictor = _predictor(scene, weights, network, network_size)
    online = list(predict_scene(online_predictor, scene, max_frames=max_frames, progress=progress))
    if not online:
        raise SystemExit("no keyframe was predicted (too few frames or too little motion)")
    lines = [[p.name, *p.measurement_names] for p in online]

    def replay(factor: float) -> list:
        target = ScaledScene(scene, factor)
        return list(predict_scene(_predictor(target, weights, network, network_size), target, index_lines=lines,
                                  progress=progress))

    reference = replay(1.0)
    keyframes = {"1.0": [p.name for p in reference]}
    out: dict = {"network": "fusion" if online_predictor.is_fusion else "pair", "keyframes": len(reference),
                 "index_lines": [" ".join(line) for line in lines], "factors": {}}
    out["online_vs_bulk"] = max(float(np.max(np.abs(a.depth_hw - b.depth_hw) / b.depth_hw))
                                for a, b in zip(online, reference))
    for s in factors:
        scaled = replay(s)
        keyframes[str(s)] = [p.name for p in scaled]
        r = median_ratio([p.depth_hw for p in scaled], [p.depth_hw for p in reference])
        out["factors"][str(s)] = {"ratio": r, "reliance": reliance(r, s)}
    out["same_keyframes"] = all(v == keyframes["1.0"] for v in keyframes.values())
    out["reliance"] = float(np.mean([v["reliance"] for v in out["factors"].values()]))
    return out


def table(result: dict) -> str:
    """A small markdown table of :func:`measure`'s result."""
    rows = ["| network | keyframes | factor | median depth ratio | reliance |", "|---|---|---|---|---|"]
    for s, v in result["factors"].items():
        rows.append(f"| {result['network']} | {result['keyframes']} | {s} | {v['ratio']:.4f} | {v['reliance']:.3f} |")
    rows.append(f"| {result['network']} | {result['keyframes']} | mean | | **{result['reliance']:.3f}** |")
    return "\n".join(rows)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scene", type=Path)
    parser.add_argument("--weights", type=Path, required=True)
    parser.add_argument("--network", choices=("pair", "fusion"), default=None)
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None, help="also write the result as JSON here")
    args = parser.parse_args(argv)
    import torch

    from videomvs.data.scene import load_scene

    torch.set_num_threads(args.threads)
    result = measure(load_scene(args.scene), args.weights, args.network, args.max_frames)
    result["scene"] = str(args.scene)
    result["weights"] = str(args.weights)
    print(table(result))
    print(f"same keyframes in all runs: {result['same_keyframes']}; online vs bulk replay: "
          f"{result['online_vs_bulk']:.2e}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
