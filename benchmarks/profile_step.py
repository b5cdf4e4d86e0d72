"""Where the time of one online step goes: torch's profiler over the bench stream, top operators per stage.

    .venv/bin/python benchmarks/profile_step.py [--weights W] [--size 320x256] [--dtype float32] [--threads 2]

Runs ``OnlineDepthPredictor.step`` on the same synthetic stream as ``videomvs bench`` (every frame a keyframe),
profiles the measured keyframes, and prints the operators by total CPU time (self time), with their share, and
the convolutions grouped by input shape; the CPU is named on the first line (speed numbers name their CPU).
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import videomvs  # noqa: E402,F401  (the OpenMP wait policy is chosen before torch loads)
import torch  # noqa: E402

from videomvs import cpu  # noqa: E402
from videomvs.commands.bench import _stream  # noqa: E402
from videomvs.config_utils import parse_network_size as parse_size  # noqa: E402
from videomvs.models import build_network  # noqa: E402
from videomvs.models.inference import full_dtype, resolve_precision  # noqa: E402
from videomvs.online import OnlineDepthPredictor  # noqa: E402
from videomvs.weights import default_input_size, load_weights, resolve_weights  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, default=None)
    ap.add_argument("--network", default="fusion")
    ap.add_argument("--size", default=None)
    ap.add_argument("--dtype", default="auto")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--keyframes", type=int, default=10)
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    precision = resolve_precision(args.dtype)
    if args.weights is not None:
        path, network, meta = resolve_weights(args.weights, args.network)
        model = load_weights(path, dtype=full_dtype(precision.dtype))
        size = parse_size(args.size or default_input_size(meta))
    else:
        model = build_network(args.network).to(full_dtype(precision.dtype))
        size = parse_size(args.size or "320x256")
    K = torch.tensor([[0.9 * size[0], 0, size[0] / 2], [0, 0.9 * size[0], size[1] / 2], [0, 0, 1]]).numpy()
    predictor = OnlineDepthPredictor(model, K, size, network_size=size, dtype=precision)
    frames = list(_stream(size[0], size[1], 4 + args.keyframes))
    for i, image, pose in frames[:4]:
        predictor.step(image, pose)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], record_shapes=True) as prof:
        for i, image, pose in frames[4:]:
            predictor.step(image, pose)
    print(f"CPU: {cpu.cpu_capabilities().describe()}; {precision.name}, {args.threads} threads, "
          f"{size[0]}x{size[1]}, {args.keyframes} keyframes")
    events = prof.key_averages(group_by_input_shape=True)
    total = sum(e.self_cpu_time_total for e in events) or 1.0
    by_op: dict[str, float] = defaultdict(float)
    for e in events:
        by_op[e.key] += e.self_cpu_time_total
    print(f"{'operator (self time)':48s} {'ms/kf':>8s} {'share':>6s}")
    for key, t in sorted(by_op.items(), key=lambda kv: -kv[1])[:args.top]:
        print(f"{key[:48]:48s} {t / 1e3 / args.keyframes:8.2f} {100 * t / total:5.1f}%")
    print("\nconvolutions by input shape (ms per keyframe):")
    convs = [e for e in events if "convolution" in e.key]
    others = [e for e in events if "convolution" not in e.key]
    for e in sorted(convs, key=lambda e: -e.self_cpu_time_total)[:args.top]:
        shapes = e.input_shapes[:2] if e.input_shapes else ""
        print(f"  {e.self_cpu_time_total / 1e3 / args.keyframes:7.2f}  x{e.count // args.keyframes:<3d} {e.key} {shapes}")
    print("\nother operators by input shape (ms per keyframe):")
    for e in sorted(others, key=lambda e: -e.self_cpu_time_total)[:args.top]:
        shapes = e.input_shapes[:3] if e.input_shapes else ""
        print(f"  {e.self_cpu_time_total / 1e3 / args.keyframes:7.2f}  x{e.count // args.keyframes:<3d} {e.key} {shapes}")
    print(f"\ntotal {total / 1e3 / args.keyframes:.1f} ms per keyframe (profiled)")


if __name__ == "__main__":
    main()
