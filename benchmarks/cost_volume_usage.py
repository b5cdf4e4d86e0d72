#!/usr/bin/env python3
"""Does a pair network use its cost volume? Measured on pairs of a held-out synthetic scene.

    .venv/bin/python benchmarks/cost_volume_usage.py [WEIGHTS_OR_CHECKPOINT ...] [--seed 900000] [--size 128x128]

For each weights file (default: the bundled pair network) and each sampled pair (the training crawl's pose
thresholds, no augmentation) it prints the mean abs-rel of

* the network with the right poses,
* the network with the measurement frame's translation stretched 2.5× (a wrong cost volume),
* the network with the cost volume replaced by zeros,
* a constant at the frame's median ground-truth depth (an oracle of the scale),

and, for the cost volume alone, the median abs-rel of its winner-take-all plane and its matching cross-entropy
(``videomvs.train.loss.cost_volume_matching_loss``; ln D for scores that say nothing). A network whose three
numbers agree ignores the multi-view evidence and predicts from the reference image alone.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from videomvs.models import build_network  # noqa: E402
from videomvs.train.config import parse_size  # noqa: E402
from videomvs.train.data import Sample, SyntheticSource, TrainingDataset, crawl_pairs  # noqa: E402
from videomvs.train.loss import cost_volume_matching_loss  # noqa: E402


def load(path: Path | None):
    """A pair network from a .safetensors file (default: the bundled one) or a training checkpoint."""
    from videomvs.weights import bundled_weights, load_weights

    if path is None or path.suffix == ".safetensors":
        return load_weights(path if path is not None else bundled_weights("pair"), network="pair")
    from videomvs.train import checkpoint as ckpt_io

    state = ckpt_io.load_checkpoint(path)
    model = build_network("pair", **ckpt_io.checkpoint_arch(state))
    model.load_state_dict(state["model"])
    return model.eval()


def abs_rel(pred: torch.Tensor, gt: torch.Tensor) -> float:
    valid = gt > 0
    return float(((pred - gt).abs() / gt)[valid].mean())


@torch.no_grad()
def measure(model, dataset: TrainingDataset) -> dict[str, float]:
    rows = []
    planes = model.depth_planes(torch.zeros(1)).float()
    arch = model.arch
    for k in range(len(dataset)):
        b = dataset[k]
        images, poses, K = b["images"][None], b["world_T_cam"][None], b["K"][None]
        depth = b["depths"][0:1]
        if not (depth > 0).any():
            continue
        feats = [model.features(images[:, i]) for i in range(2)]
        cost = model.cost_volume(feats[0][0], [feats[1][0]], poses[:, 0], [poses[:, 1]], K)
        stretched = poses.clone()
        stretched[:, 1, :3, 3] = poses[:, 0, :3, 3] + 2.5 * (poses[:, 1, :3, 3] - poses[:, 0, :3, 3])
        wrong = model.cost_volume(feats[0][0], [feats[1][0]], stretched[:, 0], [stretched[:, 1]], K)
        preds = []
        for volume in (cost, wrong, torch.zeros_like(cost)):
            skips, bottom = model.encode(feats[0], volume)
            preds.append(model.decode(images[:, 0], skips, bottom).depths[-1][0, 0])
        gt = depth[0, 0]
        half = torch.nn.functional.interpolate(depth, size=cost.shape[-2:], mode="nearest")[0, 0]
        wta = planes[cost[0].argmax(0)]
        valid = half > 0
        rows.append([abs_rel(preds[0], gt), abs_rel(preds[1], gt), abs_rel(preds[2], gt),
                     abs_rel(torch.full_like(gt, float(gt[gt > 0].median())), gt),
                     float(((wta - half).abs() / half)[valid].median()),
                     float(cost_volume_matching_loss(cost, depth, arch.min_depth, arch.max_depth))])
    r = np.asarray(rows).mean(0)
    names = ["net", "net_wrong_pose", "net_zero_cost", "const_frame_median", "wta_median_abs_rel", "matching_ce"]
    return dict(zip(names, r.tolist())) | {"pairs": len(rows), "uniform_ce": math.log(arch.n_planes)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("weights", type=Path, nargs="*", help="pair .safetensors or checkpoint .pt (default: bundled)")
    ap.add_argument("--seed", type=int, default=900000, help="held-out synthetic scene seed")
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--pairs", type=int, default=24, help="pairs sampled evenly from the crawl")
    ap.add_argument("--size", default="128x128", help="network input WxH (the small preset's training size)")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from videomvs.synthetic import SyntheticConfig

    source = SyntheticSource(SyntheticConfig(seed=args.seed, n_frames=args.frames, fps=10.0), cache_frames=0)
    pairs = crawl_pairs(source.world_T_cam)
    picks = np.linspace(0, len(pairs) - 1, min(args.pairs, len(pairs))).round().astype(int)
    dataset = TrainingDataset([source], [Sample(0, tuple(pairs[i])) for i in picks], parse_size(args.size, "--size"))
    print(f"{len(picks)} pairs of synthetic scene {args.seed} at {args.size}")
    print(f"{'weights':40s} {'net':>6s} {'wrong':>6s} {'zero':>6s} {'const':>6s} | {'WTA':>6s} {'CE':>6s} (ln D)")
    for path in args.weights or [None]:
        m = measure(load(path), dataset)
        name = "bundled pair" if path is None else str(path)[-40:]
        print(f"{name:40s} {m['net']:6.3f} {m['net_wrong_pose']:6.3f} {m['net_zero_cost']:6.3f} "
              f"{m['const_frame_median']:6.3f} | {m['wta_median_abs_rel']:6.3f} {m['matching_ce']:6.3f} "
              f"({m['uniform_ce']:.2f})", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
