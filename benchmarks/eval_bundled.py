#!/usr/bin/env python3
"""Measure weights (by default the bundled pair and fusion models) on held-out synthetic scenes and on the real
HoloLens scene, next to constant-depth predictors; prints markdown tables and writes them to --out.

    .venv/bin/python benchmarks/eval_bundled.py [--pair W] [--fusion W] [--size WxH] [--device cuda] [--out DIR]
    .venv/bin/python benchmarks/eval_bundled.py --set v1=PAIR1,FUSION1 --set v2=PAIR2,FUSION2 [--worlds procedural rooms]

Held-out synthetic scenes use seeds ≥ 900000 (training uses seeds below 1000 and validation 1000000+), of each world
in ``--worlds``. The HoloLens scene and the ICL-NUIM living room are never used for training or tuning. Constant
baselines: every pixel at the median ground-truth depth of its own frame (an oracle scale), and at the median over
the whole scene. ``--set NAME=W[,W…]`` (repeatable) measures several sets of weights side by side (rows
"NAME pair", "NAME fusion"; each file's network is read from its metadata); without it, --pair and --fusion (default:
the bundled files) are the one set. Beside each row's eight metrics it reports the same metrics after dividing every
prediction by its own scale (median predicted over median true depth on the scored pixels: what is left is the
error of the shape) and that scale's median and 10th–90th percentile over the keyframes (``results.json``:
``model_median_aligned``, ``scale``).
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


def synthetic_scene(seed: int, frames: int, cache: Path, world: str = "procedural") -> Path:
    from videomvs.synthetic import SyntheticConfig, write_scene

    path = cache / (f"heldout-seed{seed}-{frames}f" if world == "procedural" else f"heldout-{world}-seed{seed}-{frames}f")
    if not (path / "poses.txt").is_file():
        write_scene(SyntheticConfig(seed=seed, n_frames=frames, width=320, height=256, world=world), path,
                    progress=False)
    return path


def weight_sets(args: argparse.Namespace) -> dict[str, dict[str, Path]]:
    """``{set name: {network: weights path}}`` from ``--set`` (or ``--pair``/``--fusion``)."""
    from videomvs.weights import read_metadata

    if not args.set:
        return {"": {net: resolve_weights(getattr(args, net), net)[0] for net in ("pair", "fusion")}}
    sets: dict[str, dict[str, Path]] = {}
    for spec in args.set:
        name, _, paths = spec.partition("=")
        if not name or not paths:
            raise SystemExit(f"--set wants NAME=W[,W...], got {spec!r}")
        sets[name] = {read_metadata(p)["network"]: Path(p) for p in paths.split(",")}
    return sets


def frame_scale(pred_hw: np.ndarray, gt_hw: np.ndarray) -> float:
    """The scale of a prediction: its median over the ground truth's median, on the pixels :func:`depth_metrics`
    scores (the prediction upsampled to the ground truth's size as there); 1.0 when no pixel is scored.

    Args:
        pred_hw: (h, w) predicted depth in metres; gt_hw: (H, W) ground-truth depth in metres.
    """
    from videomvs.metrics import upsample_nearest, valid_mask

    valid = valid_mask(gt_hw)
    if not valid.any():
        return 1.0
    return float(np.median(upsample_nearest(pred_hw, gt_hw.shape)[valid]) / np.median(gt_hw[valid]))


def evaluate(weights: Path, scene_dir: Path, size: tuple[int, int], max_frames: int | None,
             device: str = "cpu") -> dict:
    """Predict ``scene_dir`` online and measure it (the eight metrics, mean over keyframes), beside the constant
    predictors; ``model_median_aligned``: the metrics of every prediction divided by its :func:`frame_scale` (what
    is left is the shape error); ``scale``: the median, 10th and 90th percentile over keyframes of that scale."""
    model = load_weights(weights).to(device)
    scene = load_scene(scene_dir, check_files=False, max_frames=max_frames)
    predictor = OnlineDepthPredictor(model, scene.K, scene.image_size, network_size=size, device=device)
    rows, aligned, scales, const_frame, preds_gts = [], [], [], [], []
    start = time.perf_counter()
    for pred in predict_scene(predictor, scene, progress=False):
        gt = scene.depth(pred.index)
        rows.append(depth_metrics(pred.depth_hw, gt))
        scales.append(frame_scale(pred.depth_hw, gt))
        aligned.append(depth_metrics(pred.depth_hw / scales[-1], gt))
        valid = gt >= 0.5
        median = float(np.median(gt[valid])) if valid.any() else 1.0
        const_frame.append(depth_metrics(np.full_like(pred.depth_hw, median), gt))
        preds_gts.append((pred.depth_hw.shape, gt))
    seconds = time.perf_counter() - start
    all_gt = np.concatenate([g[g >= 0.5].ravel() for _, g in preds_gts]) if preds_gts else np.ones(1)
    scene_median = float(np.median(all_gt))
    const_scene = [depth_metrics(np.full(shape, scene_median, np.float32), g) for shape, g in preds_gts]
    scale = {k: float(np.percentile(scales, q)) if scales else float("nan")
             for k, q in (("median", 50), ("p10", 10), ("p90", 90))}
    return {"model": mean_metrics(rows), "model_median_aligned": mean_metrics(aligned), "scale": scale,
            "const_frame_median": mean_metrics(const_frame),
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
    ap.add_argument("--iclnuim", type=Path, default=REPO.parent / "shared" / "data" / "iclnuim-livingroom1",
                    help="the ICL-NUIM living room (skipped when missing)")
    ap.add_argument("--set", action="append", default=[], help="NAME=W[,W...]: a set of weights (repeatable)")
    ap.add_argument("--worlds", nargs="*", default=["procedural"], choices=["procedural", "rooms"],
                    help="worlds of the held-out synthetic scenes")
    ap.add_argument("--synthetic-seeds", type=int, nargs="*", default=[900000, 900001, 900002])
    ap.add_argument("--synthetic-frames", type=int, default=200)
    ap.add_argument("--cache", type=Path, default=REPO / ".cache" / "eval-bundled")
    ap.add_argument("--out", type=Path, default=Path("eval-bundled"))
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--device", default="cpu", help="torch device the networks run on (e.g. cuda)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    sets = weight_sets(args)
    wanted = {net: parse_size(args.size or default_input_size(resolve_weights(w, net)[2]))
              for ws in sets.values() for net, w in ws.items()}
    sizes = set(wanted.values())
    if len(sizes) != 1:
        raise SystemExit(f"the weights want different input sizes {sorted(sizes)}; pass --size")
    size = sizes.pop()
    datasets = {(f"synthetic-{s}" if world == "procedural" else f"synthetic-{world}-{s}"):
                synthetic_scene(s, args.synthetic_frames, args.cache, world)
                for world in args.worlds for s in args.synthetic_seeds}
    datasets["hololens-000"] = args.hololens
    if args.iclnuim.is_dir():
        datasets["iclnuim-livingroom1"] = args.iclnuim
    out: dict = {"size": list(size), "weights": {f"{k} {n}".strip(): str(w) for k, ws in sets.items()
                                                  for n, w in ws.items()}, "scenes": {}}
    md = [f"Network input {size[0]}×{size[1]}; weights: " + ", ".join(f"{k} = `{Path(v).name}`"
                                                                      for k, v in out["weights"].items())]
    for name, path in datasets.items():
        frames = args.hololens_frames if name == "hololens-000" else None
        res = {f"{k} {net}".strip(): evaluate(w, path, size, frames, args.device)
               for k, ws in sets.items() for net, w in sorted(ws.items(), reverse=True)}
        out["scenes"][name] = res
        rows = {row: r["model"] for row, r in res.items()}
        last = list(res.values())[-1]
        rows["constant (frame median GT)"] = last["const_frame_median"]
        rows["constant (scene median GT)"] = last["const_scene_median"]
        md.append(table(f"{name} ({last['n_keyframes']} keyframes; {last['seconds'] / max(last['n_keyframes'], 1):.2f} "
                        f"s per keyframe of {list(res)[-1]})", rows))
        md.append("median-aligned (each prediction divided by its scale, median predicted / median true depth): "
                  + "; ".join(f"{row} abs_rel {r['model_median_aligned']['abs_rel']:.4f}, scale "
                              f"{r['scale']['median']:.3f} ({r['scale']['p10']:.3f}–{r['scale']['p90']:.3f})"
                              for row, r in res.items()))
        print(md[-2], "\n", md[-1], "\n", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(out, indent=2))
    (args.out / "results.md").write_text("\n\n".join(md) + "\n")
    print(f"wrote {args.out}/results.md and results.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
