"""Accuracy cost of ``--dtype bfloat16``: relative depth difference bf16 vs float32 of the paper networks with the
conformance recipe weights (``../shared/conformance``) on the fixture's HoloLens keyframes, next to a plain bfloat16
cast of the same network (no BatchNorm folding, NCHW, bf16 depth heads) for reference.

    .venv/bin/python benchmarks/bf16_accuracy.py

(The HoloLens metrics of the bundled weights, fp32 vs bf16, come from ``videomvs predict --dtype``.)
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _conformance import build_official_weights, fixture, image_tensor, pose_tensor  # noqa: E402

from videomvs.models.inference import for_inference  # noqa: E402
from videomvs.weights import load_weights  # noqa: E402


def relative_differences(model32, model16, network: str, plain: bool, limit: int | None = None) -> np.ndarray:
    """Per-pixel |d16 − d32| / d32 over the fixture's keyframes (fusion: free-running state in both)."""
    ref = fixture(f"{network}net_hololens.npz")
    K = torch.from_numpy(ref["K_full"])[None]
    fmt = torch.contiguous_format if plain else torch.channels_last
    s32 = s16 = None
    out = []
    with torch.inference_mode():
        for p in range(len(ref["keyframe_index"]) if limit is None else limit):
            kf = int(ref["keyframe_index"][p])
            meas = [int(j) for j in ref["measurement_index"][p] if j >= 0]
            poses = (pose_tensor(kf), [pose_tensor(j) for j in meas], K)
            o32 = model32(image_tensor(kf), [image_tensor(j) for j in meas], *poses, state=s32)
            o16 = model16(image_tensor(kf).bfloat16().contiguous(memory_format=fmt),
                          [image_tensor(j).bfloat16() for j in meas], *poses, state=s16)
            s32, s16 = o32.state, o16.state
            a, b = o32.depth.depth_full.double(), o16.depth.depth_full.double()
            out.append(((b - a).abs() / a).flatten().numpy())
    return np.concatenate(out)


def main() -> None:
    weights = build_official_weights(Path(tempfile.mkdtemp()))
    print("| network (conformance recipe weights) | median rel. diff. | 99th pct | max | plain bf16 cast: median |")
    print("|---|---|---|---|---|")
    for network in ("pair", "fusion"):
        model = load_weights(weights[network], network=network)
        fast = relative_differences(model, for_inference(model, torch.bfloat16), network, plain=False)
        naive = relative_differences(model, load_weights(weights[network], network=network).to(torch.bfloat16),
                                     network, plain=True)
        print(f"| {network} | {np.median(fast):.4f} | {np.percentile(fast, 99):.3f} | {fast.max():.3f} "
              f"| {np.median(naive):.4f} |", flush=True)


if __name__ == "__main__":
    main()
