"""Frames per second of the synthetic world's renderer (not a test: it prints measurements).

    .venv/bin/python benchmarks/bench_synthetic.py [--world procedural|rooms] [--size 320x256] [--objects N]
        [--frames 60] [--device cpu] [--seed 1] [--scenes 1]

Renders frames of one scene with ``n_objects`` objects (images with noise, as ``SyntheticScene.render`` returns
them) and reports frames/s for the renderer's default of one CPU thread and for torch's own thread setting,
alternating the two over several rounds, with the load average, so that a machine shared with other jobs shows.
``--world rooms`` measures the furnished-rooms world (Open3D ray casting; the cast uses all cores either way, the
thread setting is torch's for the rest) and also prints the time to build each scene; ``--scenes K`` measures K
seeds in turn (room size and triangle count vary a lot between seeds).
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


def _describe(scene: SyntheticScene) -> str:
    g = scene.generated
    if scene.config.world == "rooms":
        info = g.info
        return (f"{info['room_type']} ({info['shape']}), {' x '.join(f'{v:.1f}' for v in info['size_m'])} m, "
                f"{info['n_furniture']} furniture + {info['n_small']} small objects, {g.n_triangles} triangles, "
                f"{len(g.textures)} textures, {len(g.lights)} lights")
    return (f"room {' x '.join(f'{v:.1f}' for v in g.geometry.room.size)} m, {len(g.geometry.objects)} objects, "
            f"{len(g.geometry.textures)} textures")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="320x256", help="WIDTHxHEIGHT")
    parser.add_argument("--world", choices=("procedural", "rooms"), default="procedural")
    parser.add_argument("--objects", type=int, default=None,
                        help="objects (procedural, default 20) or furniture pieces (rooms, default: by floor area)")
    parser.add_argument("--scenes", type=int, default=1, help="seeds measured in turn (seed, seed + 1, ...)")
    parser.add_argument("--frames", type=int, default=60, help="frames per measurement")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    objects = args.objects if args.objects is not None or args.world == "rooms" else 20
    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs, torch threads {torch.get_num_threads()}, "
          f"device {args.device}, world {args.world}, load average before {os.getloadavg()[0]:.2f}")
    for seed in range(args.seed, args.seed + args.scenes):
        config = SyntheticConfig(seed=seed, world=args.world, n_frames=max(args.frames, 2), width=width,
                                 height=height, n_objects=objects)
        start = time.perf_counter()
        scenes = {"1 thread": SyntheticScene(config, device=args.device, cpu_threads=1)}
        build = time.perf_counter() - start
        if args.device == "cpu":
            scenes[f"torch default ({torch.get_num_threads()} threads)"] = SyntheticScene(
                config, device=args.device, cpu_threads=None)
        print(f"seed {seed}: {_describe(scenes['1 thread'])}; built in {build:.2f} s")
        results: dict[str, list[float]] = {name: [] for name in scenes}
        for _ in range(args.rounds):
            for name, scene in scenes.items():
                results[name].append(_fps(scene, args.frames))
        for name, values in results.items():
            print(f"  {width}x{height}, {name}: median {statistics.median(values):.1f} frames/s, "
                  f"best {max(values):.1f} (rounds: {', '.join(f'{v:.1f}' for v in values)})")
    print(f"load average after {os.getloadavg()[0]:.2f} (over {os.cpu_count()} CPUs: above ~1 means other jobs "
          f"compete for the cores)")


if __name__ == "__main__":
    main()
