"""The paper's "loop test": a very long online run (tens of thousands of frames looping through one room) must not
drift, grow its recurrent state or its memory. Prints RSS, state statistics and abs-rel along the run. Not a test.

    .venv/bin/python benchmarks/loop_test.py [--frames 20000] [--seed 0] [--world procedural|rooms]
        [--size 160x128] [--weights W] [--dtype float32|bfloat16] [--every 1000]

A synthetic scene of ``--frames`` frames (the hand-held trajectory keeps walking through the same room, so it loops
many times) is rendered one frame at a time and streamed through ``videomvs.OnlineDepthPredictor`` (bundled fusion
weights by default); every keyframe is scored against the exact depth at once and nothing is kept but the metrics.
Every ``--every`` frames it prints: RSS, the ConvLSTM hidden and cell states' mean |value| and max |value|, and the
mean abs-rel / δ<1.25 of the keyframes since the last line. At the end: abs-rel of the first and of the last 1,000
frames' keyframes, and RSS at the start and the end.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _stream import make_predictor, rss_mb, scored, synthetic_stream  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--world", default="procedural", choices=("procedural", "rooms"))
    parser.add_argument("--size", default="160x128", help="render size (the bundled weights' network size)")
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--every", type=int, default=1000)
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.lower().split("x"))

    rss_start = rss_mb()
    scene, frames = synthetic_stream(args.seed, args.frames, size, args.world)
    predictor = make_predictor(scene.K_33, size, args.weights, args.dtype)
    print(f"loop test: {args.frames} frames, {args.world} seed {args.seed}, {size[0]}x{size[1]}, {args.dtype}; "
          f"RSS {rss_start:.0f} MiB before the scene, {rss_mb():.0f} MiB after")
    print(f"{'frames':>7} {'keyframes':>9} {'RSS MiB':>8} {'|h| mean':>9} {'|h| max':>8} {'|c| mean':>9} "
          f"{'|c| max':>8} {'abs-rel':>8} {'δ<1.25':>7} {'s':>6}")
    window: list[dict] = []
    first_1000: list[float] = []
    last_1000: list[float] = []
    n_keyframes = 0
    t0 = time.perf_counter()
    for i, frame in enumerate(frames):
        prediction = predictor.step(frame.rgb, frame.world_T_cam)
        if prediction is not None:
            m = scored(prediction, frame)
            n_keyframes += 1
            if np.isfinite(m["abs_rel"]):
                window.append(m)
                if i < 1000:
                    first_1000.append(m["abs_rel"])
                if i >= args.frames - 1000:
                    last_1000.append(m["abs_rel"])
        if (i + 1) % args.every == 0 or i + 1 == args.frames:
            state = predictor.state
            h = state.hidden.abs().float() if state is not None else None
            c = state.cell.abs().float() if state is not None else None
            stats = (f"{float(h.mean()):9.3f} {float(h.max()):8.3f} {float(c.mean()):9.3f} {float(c.max()):8.3f}"
                     if state is not None else f"{'-':>9} {'-':>8} {'-':>9} {'-':>8}")
            rel = np.mean([w["abs_rel"] for w in window]) if window else float("nan")
            d1 = np.mean([w["delta1"] for w in window]) if window else float("nan")
            print(f"{i + 1:7d} {n_keyframes:9d} {rss_mb():8.0f} {stats} {rel:8.4f} {d1:7.4f} "
                  f"{time.perf_counter() - t0:6.0f}", flush=True)
            window = []
    print(f"abs-rel of the keyframes in the first 1,000 frames: {np.mean(first_1000):.4f} ({len(first_1000)}); "
          f"in the last 1,000: {np.mean(last_1000):.4f} ({len(last_1000)})")
    print(f"RSS: {rss_start:.0f} MiB at the start, {rss_mb():.0f} MiB at the end; {n_keyframes} keyframes in "
          f"{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
