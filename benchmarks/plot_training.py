#!/usr/bin/env python3
"""Plot training loss and validation abs-rel of one or more run folders (their metrics.jsonl) into a PNG.

    .venv/bin/python benchmarks/plot_training.py RUN[:LAST] [RUN[:LAST] ...] --out docs/images/training_curves.png

Runs are drawn one after the other on a common step axis (a run continued from another run's checkpoint with
``--init-from`` follows it); ``RUN:LAST`` keeps a run's rows up to step LAST only (the checkpoint the next run
started from). The training loss is also drawn smoothed (moving average over ``--smooth`` logged values).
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
    ap.add_argument("runs", nargs="+", help="run folders, each optionally RUN:LAST_STEP")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--smooth", type=int, default=10, help="moving-average window of the training loss")
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_loss, ax_val) = plt.subplots(1, 2, figsize=(11, 4))
    offset = 0
    for spec in args.runs:
        text, _, last = spec.rpartition(":") if spec.rpartition(":")[2].isdigit() else (spec, "", "")
        run = Path(text)
        rows = [r for r in read(run) if not last or r["step"] <= int(last)]
        train = [r for r in rows if r.get("split") == "train"]
        val = [r for r in rows if r.get("split") == "val" and "abs_rel" in r]
        steps = [offset + r["step"] for r in train]
        values = [r["l1_inv_full"] if "l1_inv_full" in r else r["loss"] for r in train]
        line, = ax_loss.plot(steps, values, alpha=0.25)
        k = max(1, min(args.smooth, len(values)))
        if len(values) >= k:
            smooth = [sum(values[i - k + 1:i + 1]) / k for i in range(k - 1, len(values))]
            ax_loss.plot(steps[k - 1:], smooth, color=line.get_color(), label=run.name)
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
