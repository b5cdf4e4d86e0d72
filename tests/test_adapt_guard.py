"""The offline adaptation's guard, schedule and floor (videomvs.adapt_guard), ``adapt --force`` and ``predict --adapt
offline``.

A sabotaged schedule (a learning rate 40× the default) overfits a 13-keyframe synthetic scene; the guard, which
never reads ground truth, must hand back weights at least as good as the base ones on its held-out keyframes
(checked here against the ground truth, which only the test reads).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.test_adapt import SIZE, _bundled_fusion, no_depth_reads  # noqa: F401 (a fixture)
from videomvs.cli import main

SABOTAGE = dict(lr=2e-3, warmup_steps=1, steps=20, steps_per_window=0, subsequence=2, eval_windows=2, amp="off",
                time_budget=None, short_budget=None, guard_every=5)
"""A schedule that overfits the scene: 40× the default learning rate, 3+ passes over each training window."""


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    """40 frames, 13 keyframes (2 held-out blocks of 2, 6 training windows of 2), with ground truth."""
    from videomvs.synthetic import SyntheticConfig, write_scene

    return write_scene(SyntheticConfig(seed=7, n_frames=40, width=160, height=128, texture_size=64, min_speed=1.0,
                                       max_speed=1.5), tmp_path_factory.mktemp("guard") / "scene", progress=False)


@pytest.fixture(scope="module")
def ground_truth(scene_dir) -> dict[int, np.ndarray]:
    """Every frame's ground-truth depth, read before any test switches depth reads off."""
    from videomvs.data.scene import load_scene

    scene = load_scene(scene_dir, check_files=False)
    return {i: scene.depth(i) for i in range(len(scene))}


def _holdout_abs_rel(model, scene, holdout: list[int], truth: dict[int, np.ndarray]) -> float:
    """Mean abs-rel of the held-out keyframes, the scene predicted online with ``model`` (test-only ground truth)."""
    from videomvs.metrics import depth_metrics
    from videomvs.online import OnlineDepthPredictor, predict_scene

    predictor = OnlineDepthPredictor(model, scene.K, scene.image_size, network_size=SIZE, dtype="float32-exact")
    with torch.no_grad():
        rows = [depth_metrics(p.depth_hw, truth[p.index])["abs_rel"]
                for p in predict_scene(predictor, scene, progress=False) if p.index in holdout]
    assert len(rows) == len(holdout)
    return float(np.mean(rows))


def test_split_holds_out_keyframes_that_no_training_window_contains():
    from videomvs.adapt import PlannedKeyframe
    from videomvs.adapt_guard import split_holdout

    segments = [[PlannedKeyframe(i, (i - 1,)) for i in range(1, 21)], [PlannedKeyframe(i, ()) for i in range(30, 36)]]
    split = split_holdout(segments, window=4, every=8, block=2, minimum=2)
    held = {k.index for b in split.holdout for k in b}
    assert len(split.holdout) == 3 and all(len(b) == 2 for b in split.holdout)
    assert all(b[1].index - b[0].index == 1 for b in split.holdout)  # consecutive keyframes of one segment
    assert split.train and not held & {k.index for w in split.train for k in w}
    assert all(len(w) <= 4 for w in split.train)
    assert split_holdout(segments[1:], 4, 8, 2, 2).holdout == []  # 6 keyframes: too few for 2 blocks


def test_schedule_scales_with_the_scene_and_has_a_floor():
    from videomvs.adapt import AdaptSettings
    from videomvs.adapt_guard import HoldoutSplit, plan_schedule

    s = AdaptSettings()
    split = lambda windows, blocks=2: HoldoutSplit(train=[[]] * windows, holdout=[[]] * blocks)  # noqa: E731
    long = plan_schedule(300, split(280, 37), s)
    assert long.steps == s.steps and long.budget == s.time_budget and long.refused is None
    mid = plan_schedule(36, split(20), s)
    assert mid.steps == int(s.steps_per_window * 20) < s.steps and mid.budget == s.time_budget
    short = plan_schedule(20, split(8), s)
    assert short.steps == int(s.steps_per_window * 8) and short.budget == s.short_budget < s.time_budget
    assert "below the floor" in plan_schedule(7, split(3), s).refused
    assert "too few to hold out" in plan_schedule(12, split(5, blocks=0), s).refused
    assert plan_schedule(12, split(5, blocks=0), replace(s, guard=False)).refused is None


def test_sabotaged_schedule_the_guard_returns_weights_no_worse_than_the_base(scene_dir, ground_truth,
                                                                            no_depth_reads):
    from videomvs.adapt import AdaptSettings, adapt_model, load_scene_without_depth

    path, meta, model = _bundled_fusion()
    scene = load_scene_without_depth(scene_dir)
    base_state = {k: v.clone() for k, v in model.state_dict().items()}
    last: dict = {}
    lines: list[str] = []
    report = adapt_model(model, scene, AdaptSettings(**SABOTAGE), network_size=SIZE, progress=False,
                         log=lines.append, on_check=lambda step, m: last.update(
                             step=step, state={k: v.detach().clone() for k, v in m.state_dict().items()}))
    assert report.steps == 20 and last["step"] == 20 and len(report.guard["checks"]) == 5  # steps 0, 5, …, 20
    holdout = report.guard["holdout_keyframes"]
    assert len(holdout) == 4
    guarded = _holdout_abs_rel(model, scene, holdout, ground_truth)
    model.load_state_dict(base_state)
    base = _holdout_abs_rel(model, scene, holdout, ground_truth)
    model.load_state_dict(last["state"])
    overfitted = _holdout_abs_rel(model, scene, holdout, ground_truth)
    assert overfitted > 1.1 * base  # the sabotage works: the last weights are much worse than the base
    assert guarded <= 1.02 * base  # and the guard did not hand them back
    assert report.outcome in ("base", "rolled-back")
    assert any(line.startswith("guard fired:") for line in lines)


def _worse_every_check(monkeypatch):
    """Make every check after the base one look worse on the held-out keyframes (the guard must return the base)."""
    import videomvs.adapt_guard as guard_module

    real = guard_module.HoldoutGuard._signals
    count = {"n": 0}

    def signals(self):
        photometric, consistency, depths = real(self)
        count["n"] += 1
        return photometric * count["n"], consistency, depths  # ×1 at step 0, ×2, ×3, … after

    monkeypatch.setattr(guard_module.HoldoutGuard, "_signals", signals)


@pytest.mark.parametrize("force", [False, True])
def test_guard_fires_and_force_keeps_the_last_weights(scene_dir, monkeypatch, force):
    from videomvs.adapt import AdaptSettings, adapt_model, load_scene_without_depth

    _worse_every_check(monkeypatch)
    _, _, model = _bundled_fusion()
    base = {k: v.clone() for k, v in model.state_dict().items()}
    lines: list[str] = []
    settings = AdaptSettings(**{**SABOTAGE, "steps": 2, "guard_every": 1, "lr": 1e-4}, force=force)
    report = adapt_model(model, load_scene_without_depth(scene_dir), settings, network_size=SIZE,
                         progress=False, log=lines.append)
    same = all(torch.equal(v, base[k]) for k, v in model.state_dict().items())
    if force:
        assert report.outcome == "forced" and not same
        assert any(line.startswith("guard: --force keeps the weights after 2 steps") for line in lines)
    else:
        assert report.outcome == "base" and same and report.guard["best_step"] == 0
        assert any(line.startswith("guard fired: no adapted weights beat the base weights") for line in lines)


def test_adapt_command_floor_refuses_and_writes_the_base_weights(scene_dir, tmp_path, capsys, no_depth_reads):
    from videomvs.weights import read_metadata

    base_path, _, base_model = _bundled_fusion()
    out = tmp_path / "short.safetensors"
    assert main(["adapt", str(scene_dir), "--out", str(out), "--max-frames", "20", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "adapt refused:" in text and "below the floor of 10 keyframes" in text
    assert "the base weights (not adapted)" in text
    info = read_metadata(out)["provenance"]["adaptation"]
    assert info["outcome"] == "refused" and info["report"]["steps"] == 0 and "refused" in info["guard_message"]
    from videomvs.weights import load_weights

    written = load_weights(out).state_dict()
    assert all(torch.equal(v, written[k]) for k, v in base_model.state_dict().items())
    assert main(["adapt", str(scene_dir), "--out", str(out), "--guard-max-scale", "0"]) == 2
    assert "--guard-max-scale" in capsys.readouterr().err


def test_adapt_command_force_is_recorded(scene_dir, tmp_path, monkeypatch):
    from videomvs.weights import read_metadata

    _worse_every_check(monkeypatch)
    out = tmp_path / "forced.safetensors"
    assert main(["adapt", str(scene_dir), "--out", str(out), "--steps", "2", "--guard-every", "1",
                 "--subsequence", "2", "--amp", "off", "--force", "--no-progress"]) == 0
    info = read_metadata(out)["provenance"]["adaptation"]
    assert info["outcome"] == "forced" and info["settings"]["force"] is True
    assert [c["step"] for c in info["report"]["guard"]["checks"]] == [0, 1, 2]


def test_predict_adapt_offline_end_to_end(scene_dir, tmp_path, monkeypatch, capsys):
    import videomvs.adapt as adapt_module
    from videomvs.io_utils import sha256_file
    from videomvs.weights import read_metadata

    monkeypatch.setattr(adapt_module, "AdaptSettings", partial(adapt_module.AdaptSettings, steps=3, guard_every=1,
                                                               subsequence=2, amp="off"))
    out = tmp_path / "pred"
    assert main(["predict", str(scene_dir), "--out", str(out), "--adapt", "offline", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "guard" in text and "adapted.safetensors" in text
    adapted = out / "adapted.safetensors"
    info = read_metadata(adapted)["provenance"]["adaptation"]
    assert info["base_sha256"] == sha256_file(_bundled_fusion()[0]) and info["ground_truth_used"] is False
    config = json.loads((out / "config.json").read_text())
    assert config["adapt"] == "offline" and config["offline_adaptation"]["file"] == "adapted.safetensors"
    assert config["offline_adaptation"]["outcome"] == info["outcome"] and (out / "metrics.json").is_file()
    again = tmp_path / "again"  # the cached weights predict the same depths
    assert main(["predict", str(scene_dir), "--out", str(again), "--weights", str(adapted), "--no-progress"]) == 0
    a, b = np.load(out / "predictions.npz"), np.load(again / "predictions.npz")
    np.testing.assert_allclose(a["depth"], b["depth"], rtol=1e-4)


def test_predict_adapt_offline_reads_no_ground_truth(scene_dir, tmp_path, monkeypatch, no_depth_reads):
    import videomvs.adapt as adapt_module

    monkeypatch.setattr(adapt_module, "AdaptSettings", partial(adapt_module.AdaptSettings, steps=1, subsequence=2,
                                                               amp="off"))
    scene = tmp_path / "nodepth"
    shutil.copytree(scene_dir, scene, ignore=shutil.ignore_patterns("depth"))
    assert main(["predict", str(scene), "--out", str(tmp_path / "p"), "--adapt", "offline", "--no-progress"]) == 0
    assert (tmp_path / "p" / "adapted.safetensors").is_file()


def test_online_drift_check_goes_back_to_the_base_weights(scene_dir):
    """``max_drift``: a keyframe whose adapted depth drifted from the base weights' prediction beyond the bound
    resets the weights to the base ones (a bound this small fires as soon as an update changed anything)."""
    from videomvs.adapt import OnlineAdapter, OnlineAdaptSettings, load_scene_without_depth
    from videomvs.online import OnlineDepthPredictor, predict_scene

    _, _, model = _bundled_fusion()
    scene = load_scene_without_depth(scene_dir, max_frames=24)
    predictor = OnlineDepthPredictor(model, scene.K, scene.image_size, network_size=SIZE, dtype="float32-exact")
    adapter = OnlineAdapter(predictor, OnlineAdaptSettings(amp="off", max_drift=1e-6, warmup=1, lr=1e-3))
    predictions = list(predict_scene(adapter, scene, progress=False))
    assert len(predictions) > 3 and adapter.stats.updates > 0
    assert adapter.stats.drifts > 0 and adapter.stats.resets >= adapter.stats.drifts
    assert adapter.stats.to_dict()["drifts"] == adapter.stats.drifts
