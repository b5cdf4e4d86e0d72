"""benchmarks/v4_real.py: the v4 campaign's bundling decision (v4 fusion better than v3 fusion on HoloLens and
ICL-NUIM, by abs-rel) and the issue's goals, from eval_bundled.py's results and the HoloLens reliance."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

SPEC = importlib.util.spec_from_file_location("v4_real", Path(__file__).resolve().parents[1] / "benchmarks"
                                              / "v4_real.py")
v4_real = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(v4_real)

ERRORS = ("abs", "abs_rel", "abs_inv", "sq_rel", "rmse")


def _model(err: float, delta: float) -> dict:
    return {**{m: err for m in ERRORS}, "delta1": delta, "delta2": delta, "delta3": delta}


def _scenes(v4_fusion_holo: float, v4_fusion_icl: float, seconds: float = 10.0) -> dict:
    def scene(v4f: float) -> dict:
        rows = {"v3 pair": _model(0.20, 0.6), "v3 fusion": _model(0.19, 0.6), "v4 pair": _model(0.16, 0.7),
                "v4 fusion": _model(v4f, 0.65)}  # v4 fusion: worse δ than v4 pair, so at most 5 of 8 wins
        return {row: {"model": m, "n_keyframes": 10, "seconds": seconds if row == "v4 fusion" else 10.0}
                for row, m in rows.items()}
    return {"hololens-000": scene(v4_fusion_holo), "iclnuim-livingroom1": scene(v4_fusion_icl)}


def test_bundled_only_when_v4_fusion_beats_v3_fusion_on_both_real_scenes() -> None:
    reliance = {"v4 pair": 0.95, "v4 fusion": 0.85}
    yes = v4_real.decide(_scenes(0.14, 0.15), reliance, 22.2)
    assert yes["bundle"] is True
    assert v4_real.decide(_scenes(0.14, 0.19), reliance, 22.2)["bundle"] is False  # a tie is not better
    assert v4_real.decide(_scenes(0.25, 0.10), reliance, 22.2)["bundle"] is False
    goals = {g["goal"]: g for g in yes["goals"]}
    assert goals["hololens-000 v4 fusion abs-rel <= 0.15"]["met"] is True
    assert goals["iclnuim-livingroom1 v4 fusion abs-rel <= 0.09"]["met"] is False
    # fusion is better than pair on the five errors (0.14 < 0.16) but not on the three δ: 5 of 8, below the goal
    assert yes["fusion_wins"]["hololens-000"] == list(ERRORS)
    assert goals["hololens-000: v4 fusion better than v4 pair on >= 6 of 8 metrics"]["measured"] == 5
    assert goals["hololens-000: v4 fusion better than v4 pair on >= 6 of 8 metrics"]["met"] is False
    assert goals["hololens-000 v4 pair reliance >= 0.9"]["met"] is True
    assert goals["hololens-000 v4 fusion reliance >= 0.9"]["met"] is False
    assert goals["v4 fusion file <= 25.0 MB"]["met"] is True
    slow = {g["goal"]: g for g in v4_real.decide(_scenes(0.14, 0.15, seconds=12.0), reliance, 30.0)["goals"]}
    assert slow["v4 fusion file <= 25.0 MB"]["met"] is False
    assert [g["met"] for k, g in slow.items() if k.startswith("v4 fusion s per")] == [False]


def test_a_result_without_a_real_scene_is_refused() -> None:
    scenes = _scenes(0.14, 0.15)
    del scenes["iclnuim-livingroom1"]
    with pytest.raises(ValueError, match="iclnuim-livingroom1"):
        v4_real.decide(scenes, {}, 20.0)


def test_main_records_the_decision_from_kept_results(tmp_path: Path, capsys) -> None:
    out = tmp_path / "real"
    (out / "eval").mkdir(parents=True)
    (out / "eval" / "results.json").write_text(json.dumps({"scenes": _scenes(0.14, 0.15)}))
    weights = {}
    for name in ("v3 pair", "v3 fusion", "v4 pair", "v4 fusion"):
        weights[name] = tmp_path / f"{name.replace(' ', '-')}.safetensors"
        weights[name].write_bytes(b"0" * 1000)
        (out / f"pose_scale-{name.replace(' ', '-')}.json").write_text(json.dumps({"reliance": 0.91}))
    record = tmp_path / "v4_real.json"
    args = ["--pair", str(weights["v4 pair"]), "--fusion", str(weights["v4 fusion"]), "--v3-pair",
            str(weights["v3 pair"]), "--v3-fusion", str(weights["v3 fusion"]), "--out", str(out), "--record", str(record)]
    assert v4_real.main(args) == 0
    saved = json.loads(record.read_text())
    assert saved["bundle"] is True and saved["reliance_hololens"]["v4 fusion"] == 0.91
    assert saved["scenes"]["hololens-000"]["v4 fusion"]["abs_rel"] == 0.14
    assert "**Bundle v4: yes**" in (out / "decision.md").read_text()
    missing = args.copy()
    missing[1] = str(tmp_path / "nope.safetensors")
    assert v4_real.main(missing) == 2
    assert "nope.safetensors does not exist" in capsys.readouterr().err


def test_frame_scale_and_the_median_aligned_prediction() -> None:
    """A prediction twice the truth at half resolution has scale 2 and no error once divided by it; invalid ground
    truth (below 0.5 m, NaN) is not counted."""
    import numpy as np

    spec = importlib.util.spec_from_file_location("eval_bundled", Path(__file__).resolve().parents[1] / "benchmarks"
                                                  / "eval_bundled.py")
    eval_bundled = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(eval_bundled)
    gt = np.repeat(np.repeat(np.array([[1.0, 2.0], [3.0, 4.0]], np.float32), 2, 0), 2, 1)
    pred = 2.0 * gt[::2, ::2]
    assert eval_bundled.frame_scale(pred, gt) == 2.0
    assert eval_bundled.depth_metrics(pred / 2.0, gt)["abs_rel"] == 0.0
    gt[0, 0], gt[3, 3] = 0.1, np.nan  # two scored pixels fewer
    assert eval_bundled.frame_scale(np.full((2, 2), 5.0, np.float32), gt) == 5.0 / np.median(gt[np.isfinite(gt) & (gt >= 0.5)])
    assert eval_bundled.frame_scale(pred, np.zeros((4, 4), np.float32)) == 1.0
