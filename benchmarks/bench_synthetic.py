"""Frames per second of the synthetic world's renderer (not a test: it prints measurements).

    .venv/bin/python benchmarks/bench_synthetic.py [--size 320x256] [--objects 20] [--frames 60] [--device cpu]

Renders frames of one scene with ``n_objects`` objects (images with noise, as ``SyntheticScene.render`` returns
them) and reports frames/s for the renderer's default of one CPU thread and for torch's own thread setting,
alternating the two over several rounds, with the load average, so that a machine shared with other jobs shows.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from videomvs.synthetic import SyntheticConfig, SyntheticScene


def _fps(scene: SyntheticScene, frames: int) -> float:
    scene.render(0)  # warm-up
    if scene.device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for i in range(frames):
        scene.render(i % len(scene))
    if scene.device.type == "cuda":
        torch.cuda.synchronize()
    return frames / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="320x256", help="WIDTHxHEIGHT")
    parser.add_argument("--objects", type=int, default=20)
    parser.add_argument("--frames", type=int, default=60, help="frames per measurement")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    config = SyntheticConfig(seed=args.seed, n_frames=max(args.frames, 2), width=width, height=height,
                             n_objects=args.objects)
    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs, torch threads {torch.get_num_threads()}, "
          f"device {args.device}, load average before {os.getloadavg()[0]:.2f}")
    start = time.perf_counter()
    scenes = {"1 thread": SyntheticScene(config, device=args.device, cpu_threads=1)}
    build = time.perf_counter() - start
    if args.device == "cpu":
        scenes[f"torch default ({torch.get_num_threads()} threads)"] = SyntheticScene(config, device=args.device,
                                                                                       cpu_threads=None)
    g = scenes["1 thread"].generated.geometry
    print(f"scene: room {' x '.join(f'{v:.1f}' for v in g.room.size)} m, {len(g.objects)} objects, "
          f"{len(g.textures)} textures; built in {build:.2f} s")
    results: dict[str, list[float]] = {name: [] for name in scenes}
    for _ in range(args.rounds):
        for name, scene in scenes.items():
            results[name].append(_fps(scene, args.frames))
    for name, values in results.items():
        print(f"{width}x{height}, {name}: median {statistics.median(values):.1f} frames/s, "
              f"best {max(values):.1f} (rounds: {', '.join(f'{v:.1f}' for v in values)})")
    print(f"load average after {os.getloadavg()[0]:.2f} (over {os.cpu_count()} CPUs: above ~1 means other jobs "
          f"compete for the cores)")


if __name__ == "__main__":
    main()
