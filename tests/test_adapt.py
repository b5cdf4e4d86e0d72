"""Self-supervised scene adaptation (videomvs.adapt, ``videomvs adapt``, ``predict --adapt online``).

Tiny synthetic scenes, the bundled fusion weights, a few steps: adaptation lowers the self-supervised loss, never
opens a depth file, writes its provenance, and the online guard restores broken weights.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from videomvs.cli import main
from videomvs.errors import ConfigError

SIZE = (160, 128)


@pytest.fixture(scope="module")
def synthetic_scene(tmp_path_factory) -> Path:
    """A 40-frame synthetic scene at the bundled weights' input size (with ground truth, which must stay unread)."""
    from videomvs.synthetic import SyntheticConfig, write_scene

    return write_scene(SyntheticConfig(seed=7, n_frames=40, width=160, height=128, texture_size=64, min_speed=1.0,
                                       max_speed=1.5), tmp_path_factory.mktemp("adapt") / "scene", progress=False)


@pytest.fixture
def no_depth_reads(monkeypatch):
    """Fail on any attempt to read ground truth: the depth readers raise and an audit hook records every file
    opened for reading under a ``depth`` folder while the test runs (``predict`` writes its own depth/)."""
    import videomvs.data.scene as scene_module

    opened: list[str] = []

    def refuse(*args, **kwargs):
        raise AssertionError(f"ground truth was read: {args}")

    for name in ("read_depth_u16", "read_depth_m"):
        monkeypatch.setattr(scene_module, name, refuse)
    monkeypatch.setattr(scene_module.Scene, "depth", refuse)
    active = [True]

    def reading(mode: object, flags: int) -> bool:
        if isinstance(mode, str):
            return not any(c in mode for c in "wax+")
        return flags & 3 == 0  # os.open: O_RDONLY

    def hook(event: str, args: tuple) -> None:
        if (active[0] and event == "open" and isinstance(args[0], (str, Path)) and "depth" in Path(args[0]).parts
                and reading(args[1], args[2])):
            opened.append(str(args[0]))

    sys.addaudithook(hook)  # audit hooks cannot be removed: switched off at the end instead
    yield opened
    active[0] = False
    assert opened == [], f"files under depth/ were opened: {opened[:3]}"


def _bundled_fusion():
    from videomvs.weights import load_weights, resolve_weights

    path, _, meta = resolve_weights(None, "fusion")
    return path, meta, load_weights(path)


def test_keyframe_plan_is_the_online_buffer(synthetic_scene):
    from videomvs.adapt import keyframe_plan, load_scene_without_depth, make_windows
    from videomvs.keyframes import keyframe_lines

    scene = load_scene_without_depth(synthetic_scene)
    plan = [k for seg in keyframe_plan(scene.world_T_cam, 2) for k in seg]
    lines = [" ".join([scene.names[k.index]] + [scene.names[m] for m in k.measurement_indices]) for k in plan]
    assert lines == keyframe_lines(scene, 2)
    windows = make_windows([plan], 3)
    assert len(windows) == len(plan) - 2 and all(len(w) == 3 for w in windows)
    assert make_windows([plan[:2]], 3) == [plan[:2]]


def test_scene_is_loaded_without_opening_depth(synthetic_scene, no_depth_reads):
    from videomvs.adapt import load_scene_without_depth

    scene = load_scene_without_depth(synthetic_scene)
    assert not scene.has_depth and scene.root == synthetic_scene
    assert scene.image_paths[0].parent == synthetic_scene / "images"
    assert scene.image(0).shape == (128, 160, 3)


def test_short_offline_adaptation_lowers_the_photometric_loss(synthetic_scene, no_depth_reads):
    from videomvs.adapt import AdaptSettings, adapt_model, load_scene_without_depth

    _, _, model = _bundled_fusion()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    settings = AdaptSettings(steps=6, lr=1e-4, warmup_steps=1, subsequence=2, eval_windows=4, amp="off", guard=False)
    report = adapt_model(model, load_scene_without_depth(synthetic_scene), settings, network_size=SIZE,
                         progress=False, log=lambda _: None)
    assert report.steps == 6 and report.keyframes > 5
    assert report.photometric_after < report.photometric_before
    assert report.loss_after < report.loss_before
    changed = [k for k, v in model.state_dict().items() if v.is_floating_point() and not torch.equal(v, before[k])]
    assert changed and all(p.requires_grad for p in model.parameters())


def test_time_budget_stops_the_steps_and_says_so(synthetic_scene, monkeypatch):
    """The budget, not --steps, ends the run on a slow CPU: a clock that makes every step last 10 s stops a 60 s
    budget after a few steps, and the report and the log say so."""
    import videomvs.adapt as adapt_module
    from videomvs.adapt import AdaptSettings, adapt_model, load_scene_without_depth

    _, _, model = _bundled_fusion()
    clock = {"now": 0.0}
    real_loss = adapt_module.window_loss

    def slow_loss(*args, **kwargs):  # every window (training or measured) takes 10 s of this clock
        clock["now"] += 10.0
        return real_loss(*args, **kwargs)

    monkeypatch.setattr(adapt_module, "window_loss", slow_loss)
    monkeypatch.setattr(adapt_module.time, "perf_counter", lambda: clock["now"])
    lines: list[str] = []
    settings = AdaptSettings(steps=50, lr=1e-4, warmup_steps=1, subsequence=2, eval_windows=2, amp="off",
                             time_budget=100.0, short_budget=None, guard=False)
    report = adapt_model(model, load_scene_without_depth(synthetic_scene), settings, network_size=SIZE,
                         progress=False, log=lines.append)
    # 20 s measuring before, 20 s after: 60 s for steps of 10 s each
    assert report.stopped_by_budget and 4 <= report.steps <= 6
    assert report.seconds <= 100.0 + 1e-9
    assert any(line.startswith(f"time budget: stopping after {report.steps} of 50 steps") for line in lines)
    unbudgeted = AdaptSettings(steps=3, lr=1e-4, warmup_steps=1, subsequence=2, eval_windows=2, amp="off",
                               time_budget=None, short_budget=None, guard=False)
    report = adapt_model(model, load_scene_without_depth(synthetic_scene), unbudgeted, network_size=SIZE,
                         progress=False, log=lambda _: None)
    assert report.steps == 3 and not report.stopped_by_budget


@pytest.mark.parametrize("params", ["decoder-cell", "norm"])
def test_parameter_sets(params, synthetic_scene):
    from videomvs.adapt import AdaptSettings, adapt_model, load_scene_without_depth, select_parameters
    from videomvs.train.stages import group_of

    _, _, model = _bundled_fusion()
    trainable = {id(p) for p in select_parameters(model, params)}
    names = [n for n, p in model.named_parameters() if id(p) in trainable]
    if params == "decoder-cell":
        assert names and all(group_of(n) in ("decoder", "cell") for n in names)
    else:
        norms = {id(p) for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d) for p in m.parameters()}
        assert names and trainable == norms
    before = {k: v.clone() for k, v in model.state_dict().items()}
    settings = AdaptSettings(steps=1, subsequence=2, eval_windows=1, params=params, amp="off", guard=False)
    adapt_model(model, load_scene_without_depth(synthetic_scene), settings, network_size=SIZE, progress=False,
                log=lambda _: None)
    after = model.state_dict()
    frozen = [k for k, p in model.named_parameters() if id(p) not in trainable]
    assert all(torch.equal(after[k], before[k]) for k in frozen)
    if params == "norm":  # AdaBN: the running statistics were re-estimated on the scene
        stats = [k for k in after if k.endswith("running_mean")]
        assert stats and all(not torch.equal(after[k], before[k]) for k in stats)


def test_adapt_command_writes_provenance_and_predict_uses_it(synthetic_scene, tmp_path, no_depth_reads):
    from videomvs.io_utils import sha256_file
    from videomvs.weights import read_metadata

    base, _, _ = _bundled_fusion()
    scene = tmp_path / "nodepth"  # a scene without depth/ works
    shutil.copytree(synthetic_scene, scene, ignore=shutil.ignore_patterns("depth"))
    out = tmp_path / "adapted.safetensors"
    assert main(["adapt", str(scene), "--out", str(out), "--steps", "2", "--subsequence", "2", "--amp", "off",
                 "--max-frames", "24", "--no-progress", "--no-guard", "--min-keyframes", "2"]) == 0
    prov = read_metadata(out)["provenance"]
    info = prov["adaptation"]
    assert info["base_sha256"] == sha256_file(base) and info["scene"] == str(scene.resolve())
    assert info["report"]["steps"] == 2 and info["settings"]["loss"]["photometric"] == 1.0
    assert info["report"]["seconds"] > 0 and "loss_before" in info["report"] and info["created_utc"].endswith("Z")
    assert info["ground_truth_used"] is False and prov["input_size"] == list(SIZE)
    assert main(["predict", str(scene), "--weights", str(out), "--out", str(tmp_path / "pred"), "--no-progress"]) == 0
    config = json.loads((tmp_path / "pred" / "config.json").read_text())
    assert config["weights_metadata"]["provenance"]["adaptation"]["base_sha256"] == info["base_sha256"]
    # a second run into the same file is allowed (it is adapted weights), a foreign file is not
    assert main(["adapt", str(scene), "--out", str(out), "--steps", "1", "--subsequence", "2", "--amp", "off",
                 "--max-frames", "24", "--no-progress", "--no-guard", "--min-keyframes", "2"]) == 0
    foreign = tmp_path / "other.safetensors"
    foreign.write_bytes(b"x")
    assert main(["adapt", str(scene), "--out", str(foreign), "--steps", "1", "--no-progress"]) == 2
    assert foreign.read_bytes() == b"x"


def test_adapt_command_bad_input_exits_2(tmp_path, scene_factory, capsys):
    from tests.conftest import write_poses

    assert main(["adapt", str(tmp_path / "missing"), "--out", str(tmp_path / "a.safetensors")]) == 2
    assert "does not exist" in capsys.readouterr().err
    scene = scene_factory(n=4)
    assert main(["adapt", str(scene), "--out", str(tmp_path / "a.pt")]) == 2
    assert "must end in .safetensors" in capsys.readouterr().err
    write_poses(scene / "poses.txt", np.tile(np.eye(4), (4, 1, 1)))  # the camera never moves: no keyframe
    assert main(["adapt", str(scene), "--out", str(tmp_path / "a.safetensors"), "--no-progress"]) == 2
    assert "no keyframe" in capsys.readouterr().err
    assert not (tmp_path / "a.safetensors").exists()


def _adapter(scene_dir: Path, **settings):
    from videomvs.adapt import OnlineAdapter, OnlineAdaptSettings, load_scene_without_depth
    from videomvs.online import OnlineDepthPredictor

    _, _, model = _bundled_fusion()
    scene = load_scene_without_depth(scene_dir)
    predictor = OnlineDepthPredictor(model, scene.K, scene.image_size, network_size=SIZE,
                                     dtype="float32-exact")
    return scene, OnlineAdapter(predictor, OnlineAdaptSettings(amp="off", **settings))


def test_online_adapter_updates_and_never_reads_depth(synthetic_scene, no_depth_reads):
    from videomvs.online import predict_scene

    scene, adapter = _adapter(synthetic_scene, memory=8, replay=1)
    reference = [p.detach().clone() for p in adapter.model.decoder.parameters()]
    predictions = list(predict_scene(adapter, scene, progress=False))
    assert len(predictions) > 5 and adapter.stats.restores == 0
    assert adapter.stats.updates + adapter.stats.resets == len(predictions) and adapter.stats.updates > 0
    assert all(np.isfinite(p.depth).all() for p in predictions)
    assert any(not torch.equal(a, b) for a, b in zip(adapter.model.decoder.parameters(), reference))
    assert len(adapter.memory) == 8  # bounded memory of replayed keyframes
    assert "encode" not in vars(adapter.model)  # the encoder-capturing hook is gone after each step
    assert all(s.encoded is not None for s in adapter.memory)  # decoder-cell: the prediction's encoder outputs


def test_online_redecode_reproduces_the_prediction_when_nothing_changes(synthetic_scene):
    """Re-decoding from the captured encoder outputs gives the predictor's own depth (tiny learning rate)."""
    from videomvs.online import predict_scene

    depths = {}
    for redecode in (False, True):
        scene, adapter = _adapter(synthetic_scene, lr=1e-12, redecode=redecode)
        depths[redecode] = [p.depth for p in predict_scene(adapter, scene, progress=False)]
    assert len(depths[True]) == len(depths[False]) > 5
    for a, b in zip(depths[False], depths[True]):
        np.testing.assert_allclose(a, b, rtol=1e-4)


def test_online_every_n_keyframes(synthetic_scene):
    from videomvs.online import predict_scene

    scene, adapter = _adapter(synthetic_scene, every=3, lr=1e-9)
    n = len(list(predict_scene(adapter, scene, progress=False)))
    # keyframes 1, 4, 7, …: each is stepped on, or (base_check) sent back to the base weights
    assert adapter.stats.updates + adapter.stats.resets == (n + 2) // 3 and adapter.stats.updates > 0


@pytest.mark.parametrize("anchor", [1.0, 0.25])
def test_online_anchor_pulls_each_update_towards_the_base_weights(synthetic_scene, anchor):
    """anchor 1: every keyframe's update starts from the base weights; 0.25: a quarter of the deviation goes."""
    scene, adapter = _adapter(synthetic_scene, anchor=anchor, decay=0.0)
    base = [p.detach().clone() for p in adapter.params]
    starts, before = [], []
    real = adapter._adapt_once

    def watched(sample):
        starts.append([p.detach().clone() for p in adapter.params])
        return real(sample)

    adapter._adapt_once = watched
    for i in range(len(scene)):
        before.append([p.detach().clone() for p in adapter.params])
        if adapter.step(scene.image(i), scene.world_T_cam[i], index=i) is None:
            before.pop()  # not a keyframe: no update
        if adapter.stats.updates == 4:
            break
    assert len(starts) == len(before) == 4
    for start, prev in zip(starts, before):  # the weights each update started from
        for s, p, b in zip(start, prev, base):
            torch.testing.assert_close(s, b + (1 - anchor) * (p - b), rtol=1e-5, atol=1e-7)
    assert any(not torch.equal(p, b) for p, b in zip(adapter.params, base))  # the updates do change the weights
    if anchor == 1.0:
        assert all(all(torch.equal(s, b) for s, b in zip(start, base)) for start in starts)


def test_online_anchor_out_of_range_is_refused(synthetic_scene):
    with pytest.raises(ConfigError, match="anchor"):
        _adapter(synthetic_scene, anchor=1.5)


def test_online_guard_restores_weights_after_a_nan_loss(synthetic_scene):
    scene, adapter = _adapter(synthetic_scene, lr=1e-9)
    sabotaged = False
    for i in range(len(scene)):
        if adapter.stats.updates == 3 and not sabotaged:  # break the weights: the next keyframe's loss is NaN
            good = [p.detach().clone() for p in adapter.params]
            with torch.no_grad():
                for p in adapter.params:
                    p.fill_(float("nan"))
            sabotaged = True
        adapter.step(scene.image(i), scene.world_T_cam[i], index=i)
        if adapter.stats.restores:
            break
    assert sabotaged and adapter.stats.restores == 1 and adapter.stats.updates == 3
    assert all(torch.allclose(p, g) for p, g in zip(adapter.params, good))  # lr 1e-9: last good ≈ `good`
    assert adapter.predictor.state is None  # the state the broken weights made is dropped


def test_online_guard_skips_a_loss_spike(synthetic_scene, monkeypatch):
    scene, adapter = _adapter(synthetic_scene)
    real = adapter._sample_loss
    i = 0
    while adapter.stats.updates < adapter.settings.spike_warmup:
        adapter.step(scene.image(i), scene.world_T_cam[i], index=i)
        i += 1
    last_good = [p.clone() for p in adapter._good]  # the weights that gave the last healthy loss
    monkeypatch.setattr(adapter, "_sample_loss", lambda x, model=None: 10 * adapter.settings.spike_factor * real(x, model))
    updates = adapter.stats.updates
    while adapter.stats.restores == 0:
        adapter.step(scene.image(i), scene.world_T_cam[i], index=i)
        i += 1
    assert adapter.stats.updates == updates  # no step on the spike
    assert all(torch.equal(p, g) for p, g in zip(adapter.params, last_good))


def _stream_until(adapter, scene, condition) -> int:
    """Step through the scene until ``condition()`` holds; returns the index of the next frame."""
    for i in range(len(scene)):
        adapter.step(scene.image(i), scene.world_T_cam[i], index=i)
        if condition():
            return i + 1
    raise AssertionError("the condition never held")


def test_online_base_check_returns_to_the_base_weights_when_they_score_better(synthetic_scene):
    """Broken adapted weights lose against the base ones on the next keyframe: the weights go back to the base."""
    scene, adapter = _adapter(synthetic_scene, base_check=True, base_margin=0.0, anchor=0.2)
    base = [p.detach().clone() for p in adapter._base]
    i = _stream_until(adapter, scene, lambda: adapter.stats.updates >= 3)
    resets = adapter.stats.resets  # every keyframe is scored with both weights
    assert len(adapter.stats.base_losses) == adapter.stats.updates + resets
    with torch.no_grad():  # sabotage: far from the base weights, the self-supervised loss gets worse
        for p in adapter.params:
            p.add_(0.05 * torch.randn_like(p))
    updates = adapter.stats.updates
    for j in range(i, len(scene)):
        if adapter.step(scene.image(j), scene.world_T_cam[j], index=j) is not None:
            break
    assert adapter.stats.resets == resets + 1 and adapter.stats.updates == updates  # no step on that keyframe
    assert all(torch.equal(p, b) for p, b in zip(adapter.params, base))
    assert all(not p.requires_grad for p in adapter._base_model.parameters())  # the reference copy never learns


def test_online_accept_check_undoes_a_step_that_raises_the_keyframe_loss(synthetic_scene):
    """Huge steps make the keyframe's re-decoded loss worse: each is undone and the first prediction returned."""
    from videomvs.online import OnlineDepthPredictor, predict_scene

    scene, adapter = _adapter(synthetic_scene, lr=1.0, accept_check=True, anchor=1.0)
    base = [p.detach().clone() for p in adapter.params]
    adapted = [p.depth for p in predict_scene(adapter, scene, progress=False)]
    assert adapter.stats.updates == len(adapted) > 5 and adapter.stats.rejected == adapter.stats.updates
    assert all(torch.equal(p, b) for p, b in zip(adapter.params, base))  # every step was undone
    _, _, model = _bundled_fusion()
    plain = OnlineDepthPredictor(model, scene.K, scene.image_size, network_size=SIZE, dtype="float32-exact")
    for a, b in zip(adapted, (p.depth for p in predict_scene(plain, scene, progress=False))):
        np.testing.assert_allclose(a, b, rtol=1e-5)  # the predictor's own depths, as if nothing had adapted


def test_predict_adapt_online_cli(synthetic_scene, tmp_path, capsys):
    out = tmp_path / "pred"
    assert main(["predict", str(synthetic_scene), "--out", str(out), "--adapt", "online", "--no-progress"]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["adapt"] == "online" and config["online_adaptation"]["updates"] > 0
    assert (out / "metrics.json").is_file()
    assert main(["predict", str(synthetic_scene), "--out", str(tmp_path / "p2"), "--adapt", "online", "--dtype",
                 "bfloat16"]) == 2
    assert "float32 or float64" in capsys.readouterr().err
    assert main(["predict", str(synthetic_scene), "--out", str(tmp_path / "p3"), "--adapt", "online", "--adapt-lr",
                 "0"]) == 2
    assert main(["predict", str(synthetic_scene), "--out", str(tmp_path / "p4"), "--adapt", "online",
                 "--adapt-anchor", "1.5"]) == 2
    assert "--adapt-anchor" in capsys.readouterr().err
    assert main(["predict", str(synthetic_scene), "--out", str(tmp_path / "p5"), "--adapt", "online",
                 "--adapt-warmup", "0"]) == 2
    assert "--adapt-warmup" in capsys.readouterr().err
    settings = config["online_adaptation"]["settings"]
    assert settings["anchor"] == 0.2 and settings["base_check"] and settings["warmup"] == 20
    assert "resets" in config["online_adaptation"]
    out = tmp_path / "p6"  # the base check can be switched off
    assert main(["predict", str(synthetic_scene), "--out", str(out), "--adapt", "online", "--no-adapt-base-check",
                 "--max-frames", "12", "--no-progress"]) == 0
    assert not json.loads((out / "config.json").read_text())["online_adaptation"]["settings"]["base_check"]


def test_cli_defaults_are_the_settings_defaults():
    """The commands keep torch out of their imports, so their defaults are written twice: they must agree."""
    from videomvs.adapt import AdaptSettings, OnlineAdaptSettings
    from videomvs.commands.adapt import AdaptConfig
    from videomvs.commands.predict import PredictConfig

    for field in ("steps", "lr", "params", "subsequence", "measurement_frames", "amp", "time_budget",
                  "steps_per_window", "short_budget", "min_keyframes", "guard", "guard_every", "guard_max_scale",
                  "guard_max_change", "force"):
        assert getattr(AdaptConfig, field) == getattr(AdaptSettings, field), field
    for field in ("params", "lr", "anchor", "warmup", "base_check", "every", "steps"):
        assert getattr(PredictConfig, f"adapt_{field}") == getattr(OnlineAdaptSettings, field), field


def test_pair_network_adapts_offline_and_online(synthetic_scene):
    from videomvs.adapt import AdaptSettings, OnlineAdapter, OnlineAdaptSettings, adapt_model, load_scene_without_depth
    from videomvs.online import OnlineDepthPredictor, predict_scene
    from videomvs.weights import load_weights, resolve_weights

    model = load_weights(resolve_weights(None, "pair")[0])
    scene = load_scene_without_depth(synthetic_scene, max_frames=16)
    report = adapt_model(model, scene, AdaptSettings(steps=2, subsequence=2, eval_windows=2, amp="off", guard=False,
                                                       min_keyframes=1, min_train_windows=1),
                         network_size=SIZE, progress=False, log=lambda _: None)
    assert report.steps == 2 and np.isfinite(report.loss_after)
    predictor = OnlineDepthPredictor(model, scene.K, scene.image_size, network_size=SIZE,
                                     dtype="float32-exact")
    adapter = OnlineAdapter(predictor, OnlineAdaptSettings(params="all", amp="off"))
    predictions = list(predict_scene(adapter, scene, progress=False))
    assert predictions and adapter.stats.updates + adapter.stats.resets == len(predictions)
    assert adapter.stats.updates > 0
