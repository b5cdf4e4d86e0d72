#!/usr/bin/env python
"""Print parameters, fp16 weights size and forward GFLOPs of every architecture preset (videomvs.models.presets).

Usage: python scripts/preset_costs.py [--size WIDTHxHEIGHT]
"""

from __future__ import annotations

import argparse

from videomvs.models.presets import PRESETS, TRAIN_SIZES, preset_cost


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", help="image size for the FLOPs (default: each preset's training size)")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.lower().split("x")) if args.size else None
    print(f"{'preset':8} {'net':7} {'parameters':>12} {'fp16 MB':>8} {'GFLOPs':>8}  size")
    for name in PRESETS:
        for network in ("pair", "fusion"):
            cost = preset_cost(name, network, size or TRAIN_SIZES[name])
            w, h = cost.image_size
            print(f"{name:8} {network:7} {cost.parameters:>12,} {cost.fp16_bytes / 1e6:>8.1f} "
                  f"{cost.flops / 1e9:>8.2f}  {w}x{h}")


if __name__ == "__main__":
    main()
