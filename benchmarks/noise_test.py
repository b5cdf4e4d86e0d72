"""Robustness of the online fusion predictor to pose errors (the paper's supplementary "noise test", plus pose
noise): prints abs-rel / δ<1.25 per variant and writes a per-keyframe plot. Not a test.

    .venv/bin/python benchmarks/noise_test.py [--scene ../shared/data/hololens-000] [--synthetic-seeds 0 1 2]
        [--frames 300] [--weights W] [--dtype float32|bfloat16] [--out noise_test.png]

Variants (the predictor sees the perturbed poses; the ground truth and images are unchanged):

* ``clean``: the poses as given;
* ``jitter``: every pose moved by N(0, 1 cm) per axis and turned by N(0, 0.5°) about a random axis;
* ``outlier``: one pose in the middle of the sequence moved by 30 cm and turned by 10° (a tracking glitch);
* ``jump``: from the middle on, every pose moved by 30 cm and turned by 10° the same way (a relocalisation jump:
  consistent again afterwards, but the keyframe buffer and the fusion state hold views from before);
* ``hidden noise``: the paper's test: positive uniform noise (0–5× the state's mean absolute value) added to the
  ConvLSTM hidden state once, in the middle of the sequence.

Reported per variant: the mean abs-rel and δ<1.25 over all keyframes, over the keyframes after the perturbation,
and over the last quarter (does it recover?).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _stream import folder_stream, make_predictor, perturb, scored, synthetic_stream  # noqa: E402

VARIANTS = ("clean", "jitter", "outlier", "jump", "hidden noise")


def run_variant(variant: str, frames: list, args, seed: int) -> list[tuple[int, dict]]:
    """[(frame index, metrics)] of the keyframes of one variant."""
    import torch

    rng = np.random.default_rng(seed)
    first = frames[0]
    h, w = first.rgb.shape[:2]
    predictor = make_predictor(first.K_33, (w, h), args.weights, args.dtype)
    middle = len(frames) // 2
    jump = perturb(np.eye(4), rng, 0.30, 10.0, random_magnitude=False)
    out = []
    for i, frame in enumerate(frames):
        pose = frame.world_T_cam
        if variant == "jitter":
            pose = perturb(pose, rng, 0.01, 0.5, random_magnitude=True)
        elif variant == "outlier" and i == middle:
            pose = perturb(pose, rng, 0.30, 10.0, random_magnitude=False)
        elif variant == "jump" and i >= middle:
            pose = jump @ pose
        if not np.isfinite(pose).all():
            continue
        if variant == "hidden noise" and i == middle and predictor.state is not None:
            hidden = predictor.state.hidden
            scale = float(hidden.abs().mean())
            gen = torch.Generator().manual_seed(seed)
            predictor.state.hidden = hidden + 5.0 * scale * torch.rand(hidden.shape, generator=gen).to(hidden)
        prediction = predictor.step(frame.rgb, pose)
        if prediction is not None:
            out.append((i, scored(prediction, frame)))
    return out


def summary(results: list[tuple[int, dict]], middle: int, n: int) -> dict[str, float]:
    def mean(sel, key):
        vals = [m[key] for i, m in results if sel(i) and np.isfinite(m[key])]
        return float(np.mean(vals)) if vals else float("nan")

    return {"abs_rel": mean(lambda i: True, "abs_rel"), "delta1": mean(lambda i: True, "delta1"),
            "abs_rel_after": mean(lambda i: i >= middle, "abs_rel"),
            "abs_rel_last_quarter": mean(lambda i: i >= 3 * n // 4, "abs_rel"),
            "keyframes": len(results)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=Path("../shared/data/hololens-000"),
                        help="a real scene folder (skipped if absent)")
    parser.add_argument("--synthetic-seeds", type=int, nargs="*", default=[0, 1, 2])
    parser.add_argument("--world", default="procedural", choices=("procedural", "rooms"))
    parser.add_argument("--frames", type=int, default=300, help="frames per scene")
    parser.add_argument("--size", default="160x128", help="render size of the synthetic scenes")
    parser.add_argument("--weights", type=Path, default=None, help="fusion weights (default: bundled)")
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--out", type=Path, default=Path("noise_test.png"), help="per-keyframe plot")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.lower().split("x"))

    scenes = []
    if args.scene.is_dir():
        scenes.append((args.scene.name, list(folder_stream(args.scene, args.frames)[1])))
    for seed in args.synthetic_seeds:
        scenes.append((f"synthetic {args.world} seed {seed}",
                       list(synthetic_stream(seed, args.frames, size, args.world)[1])))
    table: dict[str, dict[str, dict]] = {}
    curves: dict[str, dict[str, list]] = {}
    for name, frames in scenes:
        t0 = time.perf_counter()
        table[name], curves[name] = {}, {}
        for k, variant in enumerate(VARIANTS):
            results = run_variant(variant, frames, args, seed=1000 + k)
            table[name][variant] = summary(results, len(frames) // 2, len(frames))
            curves[name][variant] = results
        print(f"{name} ({len(frames)} frames, {time.perf_counter() - t0:.0f} s):")
        print(f"  {'variant':<13} {'abs-rel':>8} {'δ<1.25':>7} {'after':>8} {'last 1/4':>9} {'keyframes':>9}")
        for variant, s in table[name].items():
            print(f"  {variant:<13} {s['abs_rel']:8.4f} {s['delta1']:7.4f} {s['abs_rel_after']:8.4f} "
                  f"{s['abs_rel_last_quarter']:9.4f} {s['keyframes']:9d}")
    if args.json is not None:
        args.json.write_text(json.dumps(table, indent=2))
    _plot(curves, args.out, {name: len(frames) for name, frames in scenes})


def _plot(curves: dict, out: Path, lengths: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(curves), 1, figsize=(9, 2.6 * len(curves)), squeeze=False)
    for ax, (name, variants) in zip(axes[:, 0], curves.items()):
        for variant, results in variants.items():
            ax.plot([i for i, _ in results], [m["abs_rel"] for _, m in results], label=variant, lw=1)
        ax.axvline(lengths[name] // 2, color="grey", ls=":", lw=1)
        ax.set_title(name, fontsize=9)
        ax.set_ylabel("abs-rel")
    axes[-1, 0].set_xlabel("frame (dotted: where the perturbation starts)")
    axes[0, 0].legend(fontsize=7, ncol=len(VARIANTS))
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
