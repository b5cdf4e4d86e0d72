#!/usr/bin/env python3
"""Print, for each numbered checkpoint of training runs, the largest running variance of the BatchNorm after the
encoder's first layer (``encoder.aggregator0``: its input is the 1/2 FPN features and the cost volume).

    .venv/bin/python benchmarks/feature_scale.py runs/pair-a runs/pair-b

A healthy run stays in the hundreds to thousands (the bundled v1 pair network: 121); a runaway feature scale
(TRAINING.md, "Finding") shows as 1e6 and more, which float16 weights cannot store.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

KEY = "encoder.aggregator0.1.running_var"


def main(runs: list[str]) -> int:
    for run in runs:
        rows = []
        for path in sorted((Path(run) / "checkpoints").glob("step_*.pt")):
            model = torch.load(path, weights_only=True, map_location="cpu")["model"]
            rows.append(f"{int(path.stem[5:])}: {model[KEY].max().item():.3g}")
        print(run, " ".join(rows) if rows else "(no numbered checkpoints)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
