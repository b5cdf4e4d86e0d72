#!/usr/bin/env python3
"""Plot training loss and validation abs-rel of one or more run folders (their metrics.jsonl) into a PNG.

    .venv/bin/python benchmarks/plot_training.py RUN [RUN ...] --out docs/images/training_curves.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def read(run: Path) -> list[dict]:
    path = run / "metrics.jsonl"
    if not path.is_file():
        raise SystemExit(f"{path}: not found (is {run} a training run folder?)")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_loss, ax_val) = plt.subplots(1, 2, figsize=(11, 4))
    offset = 0
    for run in args.runs:
        rows = read(run)
        train = [r for r in rows if r.get("split") == "train"]
        val = [r for r in rows if r.get("split") == "val" and "abs_rel" in r]
        steps = [offset + r["step"] for r in train]
        ax_loss.plot(steps, [r["l1_inv_full"] if "l1_inv_full" in r else r["loss"] for r in train], label=run.name)
        if val:
            ax_val.plot([offset + r["step"] for r in val], [r["abs_rel"] for r in val], "o-", label=run.name)
        offset = max(steps, default=offset)
    ax_loss.set(xlabel="step (runs concatenated)", ylabel="train L1 inverse depth, full res. [1/m]",
                title="training loss")
    ax_val.set(xlabel="step (runs concatenated)", ylabel="abs-rel", title="validation (held-out synthetic)")
    for ax in (ax_loss, ax_val):
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=100)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
