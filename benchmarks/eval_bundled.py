#!/usr/bin/env python3
"""Measure weights (by default the bundled pair and fusion models) on held-out synthetic scenes and on the real
HoloLens scene, next to constant-depth predictors; prints markdown tables and writes them to --out.

    .venv/bin/python benchmarks/eval_bundled.py [--pair W] [--fusion W] [--size WxH] [--device cuda] [--out DIR]

Held-out synthetic scenes use seeds ≥ 900000 (training uses seeds below 1000 and validation 1000000+). The HoloLens
scene is never used for training or tuning. Constant baselines: every pixel at the median ground-truth depth of its
own frame (an oracle scale), and at the median over the whole scene.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from videomvs.commands.predict import default_input_size, parse_size, resolve_weights  # noqa: E402
from videomvs.data.scene import load_scene  # noqa: E402
from videomvs.metrics import METRIC_NAMES, depth_metrics, mean_metrics  # noqa: E402
from videomvs.online import OnlineDepthPredictor, predict_scene  # noqa: E402
from videomvs.weights import load_weights  # noqa: E402


def synthetic_scene(seed: int, frames: int, cache: Path) -> Path:
    from videomvs.synthetic import SyntheticConfig, write_scene

    path = cache / f"heldout-seed{seed}-{frames}f"
    if not (path / "poses.txt").is_file():
        write_scene(SyntheticConfig(seed=seed, n_frames=frames, width=320, height=256), path, progress=False)
    return path


def evaluate(weights: Path, scene_dir: Path, size: tuple[int, int], max_frames: int | None,
             device: str = "cpu") -> dict:
    model = load_weights(weights).to(device)
    scene = load_scene(scene_dir, check_files=False, max_frames=max_frames)
    predictor = OnlineDepthPredictor(model, scene.K, scene.image_size, network_size=size, device=device)
    rows, const_frame, preds_gts = [], [], []
    start = time.perf_counter()
    for pred in predict_scene(predictor, scene, progress=False):
        gt = scene.depth(pred.index)
        rows.append(depth_metrics(pred.depth_hw, gt))
        valid = gt >= 0.5
        median = float(np.median(gt[valid])) if valid.any() else 1.0
        const_frame.append(depth_metrics(np.full_like(pred.depth_hw, median), gt))
        preds_gts.append((pred.depth_hw.shape, gt))
    seconds = time.perf_counter() - start
    all_gt = np.concatenate([g[g >= 0.5].ravel() for _, g in preds_gts]) if preds_gts else np.ones(1)
    scene_median = float(np.median(all_gt))
    const_scene = [depth_metrics(np.full(shape, scene_median, np.float32), g) for shape, g in preds_gts]
    return {"model": mean_metrics(rows), "const_frame_median": mean_metrics(const_frame),
            "const_scene_median": mean_metrics(const_scene), "n_keyframes": len(rows), "seconds": seconds}


def table(title: str, results: dict[str, dict]) -> str:
    head = "| " + " | ".join(["", *METRIC_NAMES]) + " |"
    lines = [f"**{title}**", "", head, "|" + "---|" * (len(METRIC_NAMES) + 1)]
    for name, metrics in results.items():
        lines.append("| " + " | ".join([name] + [f"{metrics[m]:.4f}" for m in METRIC_NAMES]) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pair", type=Path, default=None, help="pair weights (default: bundled)")
    ap.add_argument("--fusion", type=Path, default=None, help="fusion weights (default: bundled)")
    ap.add_argument("--size", default=None, help="network input WxH (default: each weights file's stored input size)")
    ap.add_argument("--hololens", type=Path, default=REPO.parent / "shared" / "data" / "hololens-000")
    ap.add_argument("--hololens-frames", type=int, default=None, help="first N HoloLens frames (default: all)")
    ap.add_argument("--synthetic-seeds", type=int, nargs="*", default=[900000, 900001, 900002])
    ap.add_argument("--synthetic-frames", type=int, default=200)
    ap.add_argument("--cache", type=Path, default=REPO / ".cache" / "eval-bundled")
    ap.add_argument("--out", type=Path, default=Path("eval-bundled"))
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--device", default="cpu", help="torch device the networks run on (e.g. cuda)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    resolved = {net: resolve_weights(getattr(args, net), net) for net in ("pair", "fusion")}
    weights = {net: r[0] for net, r in resolved.items()}
    sizes = {net: parse_size(args.size or default_input_size(r[2])) for net, r in resolved.items()}
    if len(set(sizes.values())) != 1:
        raise SystemExit(f"the pair and fusion weights want different input sizes {sizes}; pass --size")
    size = sizes["pair"]
    datasets = {f"synthetic-{s}": synthetic_scene(s, args.synthetic_frames, args.cache) for s in args.synthetic_seeds}
    datasets["hololens-000"] = args.hololens
    out: dict = {"size": list(size), "weights": {k: str(v) for k, v in weights.items()}, "scenes": {}}
    md = [f"Network input {size[0]}×{size[1]}; weights: " + ", ".join(f"{k} = `{v.name}`" for k, v in weights.items())]
    pooled: dict[str, dict[str, list]] = {"synthetic": {}, "hololens-000": {}}
    for name, path in datasets.items():
        frames = args.hololens_frames if name == "hololens-000" else None
        res = {net: evaluate(w, path, size, frames, args.device) for net, w in weights.items()}
        out["scenes"][name] = res
        rows = {"pair": res["pair"]["model"], "fusion": res["fusion"]["model"],
                "constant (frame median GT)": res["fusion"]["const_frame_median"],
                "constant (scene median GT)": res["fusion"]["const_scene_median"]}
        kf = res["fusion"]["n_keyframes"]
        md.append(table(f"{name} ({kf} keyframes; {res['fusion']['seconds'] / max(kf, 1):.2f} s per fusion keyframe)",
                        rows))
        print(md[-1], "\n", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(out, indent=2))
    (args.out / "results.md").write_text("\n\n".join(md) + "\n")
    print(f"wrote {args.out}/results.md and results.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
