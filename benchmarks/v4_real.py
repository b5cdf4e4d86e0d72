#!/usr/bin/env python3
"""Step 6 of the v4 campaign (issue 26): the chosen legs measured on the real scenes, the bundling decision and the
issue's goals.

    .venv/bin/python benchmarks/v4_real.py --pair W --fusion W [--out DIR] [--record JSON] [--threads 1]

Rule L3 (TRAINING.md, "The long runs: plan and rules"): run this only once the campaign's last legs are chosen on the
synthetic validation set. It

1. runs ``benchmarks/eval_bundled.py`` with the sets ``v3`` (the bundled files) and ``v4`` (``--pair``,
   ``--fusion``) on the held-out synthetic scenes of both worlds, HoloLens and the ICL-NUIM living room
   (``DIR/eval/results.json``, ``results.md``; kept and not redone when present; besides the eight metrics, the
   median-aligned ones and each keyframe's scale, median predicted over median true depth);
2. measures the cost-volume reliance of the four networks on the first ``--reliance-frames`` HoloLens frames
   (``benchmarks/pose_scale.py``'s ``measure``; ``DIR/pose_scale-NAME.json``, kept when present);
3. decides by the rule of v3, written in the issue before the campaign: **bundle v4 only if v4 fusion has a lower
   abs-rel than v3 fusion on both HoloLens and ICL-NUIM**, and checks the issue's goals (HoloLens fusion abs-rel
   ≤ 0.15, ICL-NUIM ≤ 0.09; fusion better than pair on ≥ 6 of 8 metrics on both; reliance ≥ 0.9 for both networks
   on HoloLens; the fusion file ≤ 25 MB and no slower per keyframe than v3's).

The decision, the goals and the numbers behind them are printed as markdown and written to ``--record`` (a tracked
JSON file, atomically) so that they survive the session's machine.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))
sys.path.insert(0, str(REPO / "benchmarks"))

METRICS = ("abs", "abs_rel", "abs_inv", "sq_rel", "rmse", "delta1", "delta2", "delta3")
HIGHER_IS_BETTER = frozenset({"delta1", "delta2", "delta3"})
REAL = ("hololens-000", "iclnuim-livingroom1")
GOAL_ABS_REL = {"hololens-000": 0.15, "iclnuim-livingroom1": 0.09}
GOAL_WINS, GOAL_RELIANCE, GOAL_MB, SPEED_TOLERANCE = 6, 0.9, 25.0, 1.05


def better(metric: str, a: float, b: float) -> bool:
    """Whether value ``a`` of ``metric`` is strictly better than ``b`` (δ: higher; the errors: lower)."""
    return a > b if metric in HIGHER_IS_BETTER else a < b


def wins(model: dict, other: dict) -> list[str]:
    """The metrics of :data:`METRICS` on which ``model`` (``{metric: value}``) is strictly better than ``other``."""
    return [m for m in METRICS if better(m, model[m], other[m])]


def decide(scenes: dict, reliance: dict[str, float], fusion_mb: float) -> dict:
    """The bundling decision and the goals.

    Args:
        scenes: ``eval_bundled.py``'s ``results.json["scenes"]``: ``{scene: {"v3 pair"|"v3 fusion"|"v4 pair"|
            "v4 fusion": {"model": {metric: value}, "n_keyframes", "seconds"}}}``; must hold both scenes of
            :data:`REAL`.
        reliance: ``{"v4 pair": r, "v4 fusion": r, ...}`` on HoloLens.
        fusion_mb: the size of the v4 fusion file in MB (10⁶ bytes).
    Returns:
        ``{"bundle": bool, "why": str, "goals": [{"goal", "measured", "met"}], "fusion_wins": {scene: [metrics]}}``.
    """
    missing = [s for s in REAL if s not in scenes]
    if missing:
        raise ValueError(f"the results have no scene {', '.join(missing)} (expected {', '.join(REAL)})")
    rel = {s: {row: scenes[s][row]["model"]["abs_rel"] for row in ("v3 fusion", "v4 fusion")} for s in REAL}
    beats = {s: rel[s]["v4 fusion"] < rel[s]["v3 fusion"] for s in REAL}
    bundle = all(beats.values())
    why = "; ".join(f"{s}: v4 fusion {rel[s]['v4 fusion']:.4f} vs v3 fusion {rel[s]['v3 fusion']:.4f} "
                    f"({'better' if beats[s] else 'not better'})" for s in REAL)
    fusion_wins = {s: wins(scenes[s]["v4 fusion"]["model"], scenes[s]["v4 pair"]["model"]) for s in REAL}
    goals = [{"goal": f"{s} v4 fusion abs-rel <= {GOAL_ABS_REL[s]}", "measured": round(rel[s]["v4 fusion"], 4),
              "met": rel[s]["v4 fusion"] <= GOAL_ABS_REL[s]} for s in REAL]
    goals += [{"goal": f"{s}: v4 fusion better than v4 pair on >= {GOAL_WINS} of 8 metrics",
               "measured": len(fusion_wins[s]), "met": len(fusion_wins[s]) >= GOAL_WINS} for s in REAL]
    for net in ("pair", "fusion"):
        r = reliance.get(f"v4 {net}", math.nan)
        goals.append({"goal": f"hololens-000 v4 {net} reliance >= {GOAL_RELIANCE}", "measured": round(r, 3),
                      "met": bool(r >= GOAL_RELIANCE)})
    goals.append({"goal": f"v4 fusion file <= {GOAL_MB} MB", "measured": round(fusion_mb, 1),
                  "met": fusion_mb <= GOAL_MB})
    speed = {row: scenes["hololens-000"][row]["seconds"] / max(scenes["hololens-000"][row]["n_keyframes"], 1)
             for row in ("v3 fusion", "v4 fusion")}
    ratio = speed["v4 fusion"] / speed["v3 fusion"]
    goals.append({"goal": f"v4 fusion s per HoloLens keyframe <= v3's (x{SPEED_TOLERANCE} for timing noise)",
                  "measured": round(ratio, 3), "met": ratio <= SPEED_TOLERANCE})
    return {"bundle": bundle, "why": why, "goals": goals, "fusion_wins": fusion_wins,
            "seconds_per_keyframe": {k: round(v, 4) for k, v in speed.items()}}


def markdown(decision: dict, reliance: dict[str, float]) -> str:
    """The decision, the goals and the reliance as markdown."""
    lines = [f"**Bundle v4: {'yes' if decision['bundle'] else 'no'}** ({decision['why']})", "",
             "| goal | measured | met |", "|---|---|---|"]
    lines += [f"| {g['goal']} | {g['measured']} | {'yes' if g['met'] else 'no'} |" for g in decision["goals"]]
    lines += ["", "| network | HoloLens reliance |", "|---|---|"]
    lines += [f"| {name} | {r:.3f} |" for name, r in reliance.items()]
    return "\n".join(lines)


def _shown(path: Path) -> str:
    """``path`` relative to the repository when inside it (the record is tracked), else as given."""
    try:
        return str(path.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pair", type=Path, required=True, help="the v4 pair weights")
    ap.add_argument("--fusion", type=Path, required=True, help="the v4 fusion weights")
    ap.add_argument("--v3-pair", type=Path, default=REPO / "src/videomvs/weights/pairnet.safetensors")
    ap.add_argument("--v3-fusion", type=Path, default=REPO / "src/videomvs/weights/fusionnet.safetensors")
    ap.add_argument("--hololens", type=Path, default=REPO.parent / "shared" / "data" / "hololens-000")
    ap.add_argument("--reliance-frames", type=int, default=150, help="HoloLens frames of the reliance runs")
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "v4-long" / "real")
    ap.add_argument("--record", type=Path, default=REPO / "benchmarks" / "results" / "v4_real.json")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    for p in (args.pair, args.fusion, args.v3_pair, args.v3_fusion):
        if not p.is_file():
            print(f"error: weights file {p} does not exist", file=sys.stderr)
            return 2
    sets = {"v3 pair": args.v3_pair, "v3 fusion": args.v3_fusion, "v4 pair": args.pair, "v4 fusion": args.fusion}
    results = args.out / "eval" / "results.json"
    if not results.is_file():
        subprocess.run([sys.executable, str(REPO / "benchmarks" / "eval_bundled.py"), "--threads", str(args.threads),
                        "--set", f"v3={args.v3_pair},{args.v3_fusion}", "--set", f"v4={args.pair},{args.fusion}",
                        "--worlds", "procedural", "rooms", "--out", str(results.parent)], check=True)
    scenes = json.loads(results.read_text(encoding="utf-8"))["scenes"]
    import torch

    from pose_scale import measure
    from videomvs.data.scene import load_scene
    from videomvs.io_utils import write_text_atomic

    torch.set_num_threads(args.threads)
    reliance = {}
    for name, weights in sets.items():
        path = args.out / f"pose_scale-{name.replace(' ', '-')}.json"
        if not path.is_file():
            result = measure(load_scene(args.hololens), weights, None, args.reliance_frames)
            write_text_atomic(path, json.dumps(result, indent=1) + "\n")
        reliance[name] = float(json.loads(path.read_text(encoding="utf-8"))["reliance"])
    decision = decide(scenes, reliance, args.fusion.stat().st_size / 1e6)
    md = markdown(decision, reliance)
    print(md)
    scaled = {s: res for s, res in scenes.items() if all("scale" in r for r in res.values())}  # not in older results
    record = {"weights": {k: _shown(v) for k, v in sets.items()}, "reliance_hololens": reliance,
              "reliance_frames": args.reliance_frames, **decision,
              "scenes": {s: {row: r["model"] for row, r in res.items()} for s, res in scenes.items()},
              "scenes_median_aligned": {s: {row: r["model_median_aligned"] for row, r in res.items()}
                                        for s, res in scaled.items()},
              "scale": {s: {row: r["scale"] for row, r in res.items()} for s, res in scaled.items()}}
    write_text_atomic(args.record, json.dumps(record, indent=1) + "\n")
    write_text_atomic(args.out / "decision.md", md + "\n")
    print(f"wrote {args.record} and {args.out / 'decision.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
