#!/usr/bin/env python3
"""Self-supervised scene adaptation, measured: abs-rel and δ<1.25 before and after, offline and online.

    .venv/bin/python benchmarks/adaptation.py --out runs/adaptation [--scenes hololens-000 synthetic-900000 ...]
    .venv/bin/python benchmarks/adaptation.py --out runs/all --merge runs/offline runs/online   # split runs, joined

For every scene: the weights as they are (``before``), after ``videomvs adapt``'s engine (``offline``, then
predicted with the adapted weights), and streamed with online adaptation (``online``,
:class:`videomvs.adapt.OnlineAdapter` as ``predict --adapt online``). Adaptation reads the scene through
:func:`videomvs.adapt.load_scene_without_depth`; the ground truth is read only afterwards, to score the predictions
(official metrics, :mod:`videomvs.metrics`). Writes ``OUT/adaptation.json`` (means, per-keyframe abs-rel, timings,
settings) and ``OUT/adaptation.png`` (abs-rel along each scene's sequence, a running mean over 15 keyframes).

Scenes: ``hololens-000`` and ``iclnuim-livingroom1`` from ``../shared/data``; ``synthetic-SEED`` (procedural) and
``synthetic-rooms-SEED`` held-out synthetic scenes (seeds 9000xx; training used seeds below 1000), rendered once
into ``--cache`` at 320×256; the guard's failure-case and tuning scenes (:data:`GUARD_SCENES`, ``fc-*`` and
``tune-*``, 160×128, 10–44 keyframes), ``--scenes guard`` for all of them.

``--trace`` (offline) also scores the whole scene with the weights of every guard check (ground truth, here
only): ``offline.trace`` lists the step, the guard's held-out signals and the abs-rel, so guard rules can be
compared on one run per scene.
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

from videomvs.adapt import (  # noqa: E402
    AdaptSettings, OnlineAdapter, OnlineAdaptSettings, adapt_model, load_scene_without_depth,
)
from videomvs.data.scene import load_scene  # noqa: E402
from videomvs.metrics import depth_metrics, mean_metrics  # noqa: E402
from videomvs.online import OnlineDepthPredictor, predict_scene  # noqa: E402
from videomvs.train.selfsup import SelfSupWeights  # noqa: E402
from videomvs.weights import load_weights, network_input_size, resolve_weights  # noqa: E402

SHARED = REPO.parent / "shared" / "data"

_FAST = dict(min_speed=0.4, max_speed=0.9)
GUARD_SCENES: dict[str, dict] = {
    "fc-proc-short": dict(world="procedural", seed=810000, n_frames=60, **_FAST),
    "fc-proc-exposure": dict(world="procedural", seed=810001, n_frames=100, exposure_jitter=0.35, **_FAST),
    "fc-proc-blur": dict(world="procedural", seed=810002, n_frames=100, blur_sigma=2.5, **_FAST),
    "fc-proc-slow": dict(world="procedural", seed=810003, n_frames=240, min_speed=0.05, max_speed=0.12),
    "fc-proc-flatwalls": dict(world="procedural", seed=810004, n_frames=100, texture_size=8, n_objects=2, **_FAST),
    "fc-rooms-sensor": dict(world="rooms", seed=810005, n_frames=100, sensor=True, handheld=True),
    "fc-rooms-gloss": dict(world="rooms", seed=810006, n_frames=100, glossy=True, lighting=True, **_FAST),
    "fc-rooms-short-wide": dict(world="rooms", seed=810007, n_frames=60, wide_fov=True, sensor=True, handheld=True),
    "tune-proc-800000": dict(world="procedural", seed=800000, n_frames=160, **_FAST),
    "tune-rooms-800001": dict(world="rooms", seed=800001, n_frames=160, **_FAST),
}
"""The guard's scenes (issue 27), 160×128: failure cases (fc: short, auto-exposure jumps, blur, slow motion with
small baselines, textureless walls, sensor effects with hand-held motion, gloss and lighting, a short wide-angle
capture) and two longer tuning scenes; seeds 81xxxx and 8000xx, none used in training."""


def scene_path(name: str, cache: Path, frames: int) -> Path:
    """The folder of a named scene (synthetic ones are rendered into ``cache`` on first use)."""
    if name in GUARD_SCENES:
        from videomvs.synthetic import SyntheticConfig, write_scene

        path = cache / name
        if not (path / "poses.txt").is_file():
            write_scene(SyntheticConfig(width=160, height=128, **GUARD_SCENES[name]), path, progress=False)
        return path
    if not name.startswith("synthetic-"):
        return SHARED / name
    from videomvs.synthetic import SyntheticConfig, write_scene

    world, seed = ("rooms", int(name.rsplit("-", 1)[1])) if "rooms" in name else ("procedural", int(name.split("-")[1]))
    path = cache / f"{name}-{frames}f"
    if not (path / "poses.txt").is_file():
        write_scene(SyntheticConfig(seed=seed, n_frames=frames, width=320, height=256, world=world), path,
                    progress=False)
    return path


def run_predictions(model, scene, size, adapter_settings: OnlineAdaptSettings | None = None,
                    max_frames: int | None = None) -> dict:
    """Predict the scene online (optionally adapting), score each keyframe; returns means, per-keyframe, timing."""
    predictor = OnlineDepthPredictor(model, scene.K, scene.image_size, network_size=size,
                                     dtype="float32-exact")  # the network as the adapter trains it, in both arms
    stepper = predictor if adapter_settings is None else OnlineAdapter(predictor, adapter_settings)
    rows, names, seconds = [], [], 0.0
    start = time.perf_counter()
    for pred in predict_scene(stepper, scene, max_frames=max_frames, progress=False):
        seconds += time.perf_counter() - start
        rows.append(depth_metrics(pred.depth_hw, scene.depth(pred.index)))  # scoring only, after the prediction
        names.append(pred.name)
        start = time.perf_counter()
    seconds += time.perf_counter() - start
    out = {"mean": mean_metrics(rows), "abs_rel": [r["abs_rel"] for r in rows], "names": names,
           "n_keyframes": len(rows), "seconds": seconds, "ms_per_keyframe": 1000 * seconds / max(len(rows), 1)}
    if adapter_settings is not None:
        out["online"] = stepper.stats.to_dict()
        out["online"]["losses"] = stepper.stats.losses
    return out


def measure_scene(name: str, path: Path, args) -> dict:
    weights, _, meta = resolve_weights(args.weights, None)
    size = network_input_size(meta)
    scored = load_scene(path, check_files=False, max_frames=args.max_frames)
    result: dict = {"path": str(path)}
    modes = args.modes
    if "before" in modes:
        result["before"] = run_predictions(load_weights(weights), scored, size, max_frames=args.max_frames)
        print(f"{name} before: abs_rel {result['before']['mean']['abs_rel']:.4f} "
              f"({result['before']['ms_per_keyframe']:.0f} ms/kf)", flush=True)
    if "offline" in modes:
        model = load_weights(weights)
        settings = AdaptSettings(steps=args.steps, lr=args.lr, params=args.params, subsequence=args.subsequence,
                                 amp=args.amp, loss=SelfSupWeights(smoothness=args.smoothness,
                                                                   consistency=args.consistency, scales=args.scales),
                                 steps_per_window=args.steps_per_window, guard=args.guard, force=args.force,
                                 time_budget=args.time_budget or None, short_budget=args.short_budget or None,
                                 guard_every=args.guard_every,
                                 guard_consistency_weight=args.guard_consistency_weight)
        trace: list[dict] = []

        def score_check(step: int, m) -> None:  # --trace: the whole scene with this check's weights (ground truth)
            with torch.no_grad():
                trace.append({"step": step, **run_predictions(m, scored, size, max_frames=args.max_frames)["mean"]})

        report = adapt_model(model, load_scene_without_depth(path, max_frames=args.max_frames), settings,
                             network_size=size, progress=False, log=print,
                             on_check=score_check if args.trace else None)
        result["offline"] = run_predictions(model, scored, size, max_frames=args.max_frames)
        result["offline"]["adapt"] = report.to_dict()
        result["offline"]["trace"] = trace
        result["offline"]["settings"] = settings.to_dict()
        print(f"{name} offline: abs_rel {result['offline']['mean']['abs_rel']:.4f} (adapt {report.seconds:.0f} s, "
              f"{report.steps} steps, {report.outcome}, loss {report.loss_before:.4f} -> {report.loss_after:.4f})",
              flush=True)
    if "online" in modes:
        settings = OnlineAdaptSettings(params=args.online_params, lr=args.online_lr, steps=args.online_steps,
                                       every=args.online_every, replay=args.online_replay, amp=args.amp,
                                       redecode=args.online_redecode, anchor=args.online_anchor,
                                       decay=args.online_decay, warmup=args.online_warmup,
                                       base_check=args.online_base_check, accept_check=args.online_accept_check,
                                       max_drift=args.online_max_drift,
                                       loss=SelfSupWeights(smoothness=args.smoothness, scales=args.online_scales))
        result["online"] = run_predictions(load_weights(weights), scored, size, settings, max_frames=args.max_frames)
        result["online"]["settings"] = settings.to_dict()
        o = result["online"]
        print(f"{name} online: abs_rel {o['mean']['abs_rel']:.4f} ({o['ms_per_keyframe']:.0f} ms/kf, "
              f"{o['online']['restores']} restores)", flush=True)
    return result


def running_mean(values, k: int = 15) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    if len(v) < k:
        return v
    c = np.cumsum(np.insert(v, 0, 0.0))
    head = c[1:k] / np.arange(1, k)
    return np.concatenate([head, (c[k:] - c[:-k]) / k])


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.6 * len(names)), squeeze=False)
    for ax, name in zip(axes[:, 0], names):
        for mode, colour in (("before", "tab:grey"), ("offline", "tab:blue"), ("online", "tab:orange")):
            if mode in results[name]:
                r = results[name][mode]
                ax.plot(running_mean(r["abs_rel"]), color=colour,
                        label=f"{mode} (mean {r['mean']['abs_rel']:.3f})")
        ax.set_title(f"{name}: abs-rel per keyframe (running mean over 15)")
        ax.set_xlabel("keyframe")
        ax.set_ylabel("abs-rel")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


GUARD_RULES: dict[str, tuple[float, float | None, float | None, float]] = {
    "held-out photometric": (0.0, None, None, 0.0),
    "photometric + consistency": (1.0, None, None, 0.0),
    "photometric + consistency + drift <= 0.1/0.25": (1.0, 0.1, 0.25, 0.0),
    "photometric + consistency + drift <= 0.15/0.3": (1.0, 0.15, 0.3, 0.0),
    "photometric + consistency + drift <= 0.2/0.4": (1.0, 0.2, 0.4, 0.0),
    "photometric + drift <= 0.1/0.25": (0.0, 0.1, 0.25, 0.0),
    "photometric + drift <= 0.2/0.4": (0.0, 0.2, 0.4, 0.0),
    "photometric + consistency, min gain 2 %": (1.0, None, None, 0.02),
}
"""The guard rules compared on the traces (consistency weight, scale bound, change bound, minimum gain)."""


def replay_rule(checks: list[dict], upto: int, rule: tuple | None) -> int:
    """The index of the check a rule keeps among ``checks`` (the guard's signals, step 0 first) up to step ``upto``;
    ``rule`` None = the last check (no guard). As :class:`videomvs.adapt_guard.HoldoutGuard` decides."""
    inside = [i for i, c in enumerate(checks) if c["step"] <= upto]
    if rule is None:
        return inside[-1]
    weight, max_scale, max_change, min_gain = rule
    base = checks[0]

    def score(c: dict) -> float:
        value = c["photometric"] / base["photometric"]
        return value + (weight * c["consistency"] / base["consistency"] if weight and base["consistency"] else 0.0)

    best = 0
    for i in inside[1:]:
        c = checks[i]
        ok = (max_scale is None or c["scale_drift"] <= max_scale) and (max_change is None or c["change"] <= max_change)
        if ok and score(c) < score(checks[best]) and score(c) < score(base) * (1 - min_gain):
            best = i
    return best


def replay(folders: list[Path], steps_per_window: list[float], cap: int) -> list[dict]:
    """Every rule of :data:`GUARD_RULES` (and none) at every steps-per-window on the ``--trace`` runs in
    ``folders``: the abs-rel change against the base weights of the check each keeps, per scene."""
    traces = {}
    for folder in folders:
        for name, r in json.loads((folder / "adaptation.json").read_text())["scenes"].items():
            if r.get("offline", {}).get("trace") and r["offline"]["adapt"].get("guard"):
                traces[name] = r["offline"]
    rows = []
    for spw in steps_per_window:
        for rule_name, rule in [("last weights (no guard)", None), *GUARD_RULES.items()]:
            changes = {}
            for name, o in traces.items():
                checks, scored = o["adapt"]["guard"]["checks"], {t["step"]: t["abs_rel"] for t in o["trace"]}
                kept = checks[replay_rule(checks, min(cap, int(np.ceil(spw * o["adapt"]["windows"]))), rule)]
                changes[name] = 100.0 * (scored[kept["step"]] / scored[0] - 1.0)
            rows.append({"steps_per_window": spw, "rule": rule_name, "mean": float(np.mean(list(changes.values()))),
                         "worst": max(changes.values()), "changes": changes})
            print(f"| {spw:g} | {rule_name} | {rows[-1]['mean']:+.1f} % | {rows[-1]['worst']:+.1f} % | "
                  + " | ".join(f"{v:+.1f}" for v in changes.values()) + " |")
    return rows


def merge_runs(folders: list[Path], scene_order: list[str], out: Path) -> dict:
    """Join the ``adaptation.json`` of runs split over cores (one mode or scene each) into ``out``; returns the
    scenes, in ``scene_order`` first."""
    runs = [json.loads((d / "adaptation.json").read_text()) for d in folders]
    results: dict = {}
    for run in runs:
        for name, modes in run["scenes"].items():
            results.setdefault(name, {}).update(modes)
    order = {name: k for k, name in enumerate(scene_order)}
    results = dict(sorted(results.items(), key=lambda item: order.get(item[0], len(order))))
    summary = {"merged_from": [str(d) for d in folders], "runs": [r["args"] for r in runs], "scenes": results}
    out.write_text(json.dumps(summary, indent=1))
    return results


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--scenes", nargs="*", default=["hololens-000", "iclnuim-livingroom1", "synthetic-900000",
                                                     "synthetic-900001", "synthetic-rooms-900000"])
    ap.add_argument("--modes", nargs="*", default=["before", "offline", "online"])
    ap.add_argument("--weights", type=Path, default=None, help="default: the bundled fusion weights")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--synthetic-frames", type=int, default=200)
    ap.add_argument("--cache", type=Path, default=REPO / ".cache" / "adaptation")
    ap.add_argument("--steps", type=int, default=AdaptSettings.steps)
    ap.add_argument("--lr", type=float, default=AdaptSettings.lr)
    ap.add_argument("--steps-per-window", type=float, default=AdaptSettings.steps_per_window)
    ap.add_argument("--guard", action=argparse.BooleanOptionalAction, default=AdaptSettings.guard)
    ap.add_argument("--force", action=argparse.BooleanOptionalAction, default=AdaptSettings.force)
    ap.add_argument("--trace", action="store_true", help="offline: score the whole scene at every guard check")
    ap.add_argument("--replay", type=Path, nargs="*", default=None,
                    help="instead of measuring: replay the guard rules on the --trace runs in these folders")
    ap.add_argument("--time-budget", type=float, default=AdaptSettings.time_budget, help="0 = none")
    ap.add_argument("--short-budget", type=float, default=AdaptSettings.short_budget, help="0 = none")
    ap.add_argument("--guard-every", type=int, default=AdaptSettings.guard_every)
    ap.add_argument("--guard-consistency-weight", type=float, default=AdaptSettings.guard_consistency_weight)
    ap.add_argument("--params", default=AdaptSettings.params)
    ap.add_argument("--subsequence", type=int, default=AdaptSettings.subsequence)
    ap.add_argument("--amp", default="auto")
    ap.add_argument("--smoothness", type=float, default=SelfSupWeights.smoothness)
    ap.add_argument("--consistency", type=float, default=0.0)
    ap.add_argument("--scales", type=int, default=SelfSupWeights.scales)
    ap.add_argument("--online-params", default=OnlineAdaptSettings.params)
    ap.add_argument("--online-lr", type=float, default=OnlineAdaptSettings.lr)
    ap.add_argument("--online-steps", type=int, default=OnlineAdaptSettings.steps)
    ap.add_argument("--online-every", type=int, default=OnlineAdaptSettings.every)
    ap.add_argument("--online-redecode", action=argparse.BooleanOptionalAction, default=OnlineAdaptSettings.redecode)
    ap.add_argument("--online-anchor", type=float, default=OnlineAdaptSettings.anchor)
    ap.add_argument("--online-decay", type=float, default=OnlineAdaptSettings.decay)
    ap.add_argument("--online-replay", type=int, default=OnlineAdaptSettings.replay)
    ap.add_argument("--online-warmup", type=int, default=OnlineAdaptSettings.warmup)
    ap.add_argument("--online-base-check", action=argparse.BooleanOptionalAction,
                    default=OnlineAdaptSettings.base_check)
    ap.add_argument("--online-accept-check", action=argparse.BooleanOptionalAction,
                    default=OnlineAdaptSettings.accept_check)
    ap.add_argument("--online-scales", type=int, default=SelfSupWeights.scales)
    ap.add_argument("--online-max-drift", type=float, default=OnlineAdaptSettings.max_drift)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--merge", type=Path, nargs="*", default=None,
                    help="instead of measuring: merge the adaptation.json of these folders (runs split over cores, "
                         "one mode or scene each) into OUT/adaptation.json and OUT/adaptation.png")
    args = ap.parse_args()
    if args.scenes == ["guard"]:
        args.scenes = list(GUARD_SCENES)
    if args.threads:
        torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    if args.replay is not None:  # --steps caps the replayed schedules, as it caps adapt's
        rows = replay(args.replay, [4.0, 8.0, 16.0], args.steps)
        (args.out / "replay.json").write_text(json.dumps(rows, indent=1))
        return 0
    if args.merge is not None:
        results = merge_runs(args.merge, args.scenes, args.out / "adaptation.json")
    else:
        for name in args.scenes:
            results[name] = measure_scene(name, scene_path(name, args.cache, args.synthetic_frames), args)
            summary = {"threads": torch.get_num_threads(), "args": {k: str(v) for k, v in vars(args).items()},
                       "scenes": results}
            (args.out / "adaptation.json").write_text(json.dumps(summary, indent=1))
    plot(results, args.out / "adaptation.png")
    print("| scene | mode | abs_rel | δ<1.25 | ms/kf |")
    for name, r in results.items():
        for mode in ("before", "offline", "online"):
            if mode in r:
                m = r[mode]
                print(f"| {name} | {mode} | {m['mean']['abs_rel']:.4f} | {m['mean']['delta1']:.4f} | "
                      f"{m['ms_per_keyframe']:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
