"""Training: loss, sample crawling, augmentation, data order, stages, presets, and the train / export commands end
to end on tiny synthetic data (loss goes down on a fixed batch, bit-exact resume after SIGKILL and after a stop)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import translation_poses, write_tiny_scene
from videomvs.cli import main as cli_main
from videomvs.errors import ConfigError
from videomvs.models import build_network
from videomvs.train import checkpoint as ckpt_io
from videomvs.train.config import FusionTrainConfig, PairTrainConfig, config_from_dict, config_to_dict
from videomvs.train.data import (
    Augmentation,
    SceneFolderSource,
    StreamBatchSampler,
    TrainingDataset,
    color_jitter,
    crawl_pairs,
    crawl_samples,
    crawl_subsequences,
    gather_pairs,
    read_split,
    scale_interval,
)
from videomvs.train.loss import inverse_depth_l1, multiscale_inverse_depth_loss
from videomvs.train.objectives import FusionObjective, PairObjective
from videomvs.train.stages import apply_stage, fusion_stages, group_of, locate_step, pair_stages, set_train_mode

TINY_ARCH = {"n_planes": 8, "hyper_channels": 4}
TINY_ARGS = ["--preset", "small", "--arch.n-planes", "8", "--arch.hyper-channels", "4", "--data.image-size", "64x64",
             "--data.workers", "0", "--no-progress", "--log-every", "1"]


# ---------------------------------------------------------------------------------------------------------------
# fixtures


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """One intra-op thread: on a shared 2-core machine OpenMP threads that spin-wait slow tiny models ~30×."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)



@pytest.fixture(scope="module")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two tiny synthetic scenes on disk (64×64, 40 frames at 10 fps) and split files listing them."""
    from videomvs.synthetic import SyntheticConfig, write_scene

    root = tmp_path_factory.mktemp("synth")
    for seed in (3, 4):
        write_scene(SyntheticConfig(seed=seed, n_frames=40, width=64, height=64, texture_size=64, fps=10.0),
                    root / f"scene{seed}", progress=False)
    (root / "train.txt").write_text("# training scenes\nscene3\n")
    (root / "val.txt").write_text("scene4  # validation\n")
    return root


def _data_args(root: Path, val: bool = False) -> list[str]:
    args = ["--data.train-split", str(root / "train.txt")]
    if val:
        args += ["--data.val-split", str(root / "val.txt"), "--data.val-samples", "2"]
    return args


def _models_equal(a: dict, b: dict) -> bool:
    return set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)


def _optim_equal(a: dict, b: dict) -> bool:
    if a["param_groups"] != b["param_groups"] or set(a["state"]) != set(b["state"]):
        return False
    return all(torch.equal(a["state"][k][n], b["state"][k][n]) for k in a["state"] for n in a["state"][k])


def _metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


# ---------------------------------------------------------------------------------------------------------------
# loss


def test_inverse_depth_l1_hand_worked() -> None:
    # gt 2 m (inverse 0.5) and 4 m (inverse 0.25), one invalid pixel (0); prediction inverse 1.0 everywhere
    gt = torch.tensor([[[[2.0, 4.0], [0.0, 2.0]]]])
    pred = torch.ones(1, 1, 2, 2)
    s, n = inverse_depth_l1(pred, gt)
    assert float(n) == 3
    assert float(s) == pytest.approx(0.5 + 0.75 + 0.5)
    # a 1×1 scale takes the nearest ground-truth pixel (top-left, 2 m): |1/2 − 1| = 0.5
    loss = multiscale_inverse_depth_loss([torch.ones(1, 1, 1, 1), pred], gt)
    assert float(loss) == pytest.approx(0.5 + (0.5 + 0.75 + 0.5) / 3)


def test_loss_ignores_scales_without_valid_pixels_and_non_finite_gt() -> None:
    gt = torch.tensor([[[[0.0, float("nan")], [float("inf"), 0.0]]]])
    loss = multiscale_inverse_depth_loss([torch.ones(1, 1, 2, 2)], gt)
    assert float(loss) == 0.0
    with pytest.raises(ValueError, match="B, 1"):
        inverse_depth_l1(torch.ones(1, 2, 2), gt)


# ---------------------------------------------------------------------------------------------------------------
# crawling


def test_gather_pairs_forward_on_a_straight_line() -> None:
    # 0.05 m per frame, no rotation: pose distance |i − j|·0.05. Traced by hand:
    # * frames 0 … 11: no earlier frame is free (frames ≤ 6 have none, later ones were taken as measurements),
    #   so each pairs with the first free frame 3 ahead (0.15 m): (0,3) … (11,14);
    # * 12 … 16 find nothing (the look-ahead ends 5 frames before the end, j < 15), each loosening the thresholds
    #   twice (÷1.1): at frame 17 the minimum is 0.125/1.1¹⁰ = 0.048 < 0.05, so (17,16) is taken (and the
    #   thresholds reset); frame 18 then pairs with 15 (0.15 m); 19 finds no free frame.
    poses = translation_poses(20, (0.05, 0.0, 0.0))
    used: set = set()
    pairs = gather_pairs(poses, used, backward=False, min_distance=0.125, max_distance=0.325)
    assert pairs == [(i, i + 3) for i in range(12)] + [(17, 16), (18, 15)]
    assert (3, 0) in used and (0, 3) in used and len(used) == 2 * len(pairs)


def test_crawl_pairs_obey_thresholds_and_are_unique() -> None:
    poses = translation_poses(30, (0.04, 0.0, 0.0))
    pairs = crawl_pairs(poses)
    assert len(pairs) == len(set(pairs)) > 20
    assert not ({(j, i) for i, j in pairs} & set(pairs))
    for i, j in pairs:
        d = abs(i - j) * 0.04  # thresholds are at most loosened twice by 1.1 from ×0.666 … ×1.5
        assert 0.666 * 0.125 / 1.1**2 - 1e-9 <= d <= 1.5 * 0.325 * 1.1**2 + 1e-9 and d >= 0.05 - 1e-9


def test_crawl_subsequences_first_sample_and_thresholds() -> None:
    # 0.05 m per frame: in the first pass (×1, forward) consecutive frames must be ≥ 3 apart (0.15 m), so the
    # first subsequence is 0, 3, 6, …, 21.
    poses = translation_poses(40, (0.05, 0.0, 0.0))
    subs = crawl_subsequences(poses, 8)
    assert subs[0] == tuple(range(0, 24, 3))
    uses = np.zeros(40, dtype=int)
    for sub in subs:
        assert len(sub) == 8
        steps = np.diff(sub)
        assert (np.abs(steps) >= 2).all() and (np.sign(steps) == np.sign(steps[0])).all()
        for a, b in zip(sub[:-1], sub[1:]):
            d = abs(a - b) * 0.05
            assert any(m * 0.125 - 1e-9 <= d <= m * 0.325 + 1e-9 for m in (0.666, 0.8, 1.0, 1.25, 1.5))
        uses[list(sub)] += 1
    assert uses.max() <= 2
    assert any(s[1] < s[0] for s in subs), "backward passes give decreasing subsequences"
    # a non-finite pose is never part of a sample
    poses[9] = np.nan
    assert all(9 not in s for s in crawl_subsequences(poses, 8))


def test_read_split_errors(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    split = tmp_path / "split.txt"
    split.write_text("a\n\n# comment\nmissing\n")
    with pytest.raises(ConfigError, match=r"split.txt, line 4: scene folder .*missing"):
        read_split(split)
    split.write_text("a  # ok\n")
    assert read_split(split) == [tmp_path / "a"]
    with pytest.raises(ConfigError, match="not found"):
        read_split(tmp_path / "nope.txt")


# ---------------------------------------------------------------------------------------------------------------
# augmentation and dataset


def test_scale_interval_narrowing() -> None:
    assert scale_interval(1.0, 10.0, (0.666, 1.5), 0.25, 20.0) == (0.666, 1.5)
    assert scale_interval(0.3, 15.0, (0.666, 1.5), 0.25, 20.0) == pytest.approx((0.8333333, 1.3333333))
    assert scale_interval(0.2, 30.0, (0.666, 1.5), 0.25, 20.0) == (1.0, 1.0)  # cannot fit: no scaling


def test_color_jitter_stays_in_range_and_is_shared_by_frames() -> None:
    rng = np.random.default_rng(0)
    frame = rng.uniform(0, 1, (8, 8, 3)).astype(np.float32)
    out = color_jitter(np.stack([frame, frame]), np.random.default_rng(1))
    assert out.dtype == np.float32 and out.min() >= 0 and out.max() <= 1
    assert np.array_equal(out[0], out[1]) and not np.allclose(out[0], frame)


def test_dataset_scale_augmentation_scales_depth_and_translation(tmp_path: Path) -> None:
    scene = write_tiny_scene(tmp_path / "s", n=4, width=64, height=48, depth_mm=2000,
                             K=np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]]))
    source = SceneFolderSource(scene)
    from videomvs.train.data import Sample

    samples = [Sample(0, (0, 1, 2))]
    plain = TrainingDataset([source], samples, (32, 32), crop=True)[0]
    aug = Augmentation(color_jitter=False, random_reverse=False, scale_augmentation=True, scale_range=(0.666, 1.5),
                       scale_range_narrow=None)
    found = set()
    for epoch in range(6):
        item = TrainingDataset([source], samples, (32, 32), augmentation=aug, seed=5)[(epoch, 0)]
        s = float(item["scale"])
        found.add(round(s, 6))
        assert 0.666 <= s <= 1.5
        assert torch.allclose(item["depths"], plain["depths"] * s)
        assert torch.allclose(item["world_T_cam"][:, :3, 3], plain["world_T_cam"][:, :3, 3] * s)
        assert torch.equal(item["world_T_cam"][:, :3, :3], plain["world_T_cam"][:, :3, :3])
        assert torch.equal(item["images"], plain["images"])
    assert len(found) == 6  # a new factor per epoch
    # the sample is the same for the same (seed, epoch, index), whatever process asks
    again = TrainingDataset([source], samples, (32, 32), augmentation=aug, seed=5)[(3, 0)]
    first = TrainingDataset([source], samples, (32, 32), augmentation=aug, seed=5)[(3, 0)]
    assert torch.equal(again["depths"], first["depths"])
    # centre crop 64×48 → 48×48 then resize to 32: K = 50·32/48, cx = (31.5 − 8)·32/48
    assert plain["K"][0, 0].item() == pytest.approx(50 * 32 / 48, rel=1e-6)
    assert plain["K"][0, 2].item() == pytest.approx(23.5 * 32 / 48, rel=1e-6)
    assert plain["images"].shape == (3, 3, 32, 32) and plain["depths"].shape == (3, 1, 32, 32)


def test_dataset_scale_is_narrowed_to_the_plane_range(tmp_path: Path) -> None:
    from videomvs.train.data import Sample

    deep = SceneFolderSource(write_tiny_scene(tmp_path / "deep", n=3, width=32, height=32, depth_mm=19000))
    aug = Augmentation(color_jitter=False, random_reverse=False, scale_range_narrow=None)
    ds = TrainingDataset([deep], [Sample(0, (0, 1))], (32, 32), crop=False, augmentation=aug, seed=1)
    scales = [float(ds[(e, 0)]["scale"]) for e in range(24)]
    assert all(0.666 <= s <= 20.0 / 19.0 + 1e-6 for s in scales) and max(scales) > 1.0
    assert all(float(ds[(e, 0)]["depths"].max()) <= 20.0 + 1e-4 for e in range(8))


def test_dataset_random_reverse(tmp_path: Path) -> None:
    source = SceneFolderSource(write_tiny_scene(tmp_path / "s", n=4, width=32, height=32))
    from videomvs.train.data import Sample

    ds = TrainingDataset([source], [Sample(0, (0, 1, 2, 3))], (32, 32), crop=False,
                         augmentation=Augmentation(color_jitter=False, scale_augmentation=False), seed=0)
    orders = {tuple(ds[(e, 0)]["indices"].tolist()) for e in range(12)}
    assert orders == {(0, 1, 2, 3), (3, 2, 1, 0)}


def test_stream_sampler_is_deterministic_sharded_and_resumable() -> None:
    full = StreamBatchSampler(10, 2, seed=3)
    assert full.batches_per_epoch == 5
    it = iter(full)
    first = [next(it) for _ in range(7)]
    epoch0 = sorted(i for b in first[:5] for _, i in b)
    assert epoch0 == list(range(10)) and all(epoch == 1 for epoch, _ in first[5])
    resumed = iter(StreamBatchSampler(10, 2, seed=3, start=4))
    assert [next(resumed) for _ in range(3)] == first[4:7]
    ranks = [StreamBatchSampler(10, 2, seed=3, rank=r, world_size=2) for r in (0, 1)]
    shards = [sorted(i for k in range(2) for _, i in s.batch(k)) for s in ranks]
    assert not set(shards[0]) & set(shards[1]) and len(shards[0]) == len(shards[1]) == 4
    assert StreamBatchSampler(10, 2, seed=3, repeat_batches=1).batch(3) == full.batch(0)
    with pytest.raises(ConfigError, match="fewer than batch size"):
        StreamBatchSampler(3, 2, world_size=2)


# ---------------------------------------------------------------------------------------------------------------
# stages and presets


def test_stage_freezing() -> None:
    model = build_network("fusion", **TINY_ARCH)
    assert group_of("encoder.block0.down.0.weight") == "encoder" and group_of("cell.conv.weight") == "cell"
    stages = fusion_stages(FusionTrainConfig(out=Path("x")))
    assert [s.name for s in stages] == ["cell_decoder", "fpn_encoder", "everything", "cell_finetune"]
    assert stages[-1].lr == 5e-5 and stages[-1].warp == "pred" and stages[0].warp == "gt"
    params = apply_stage(model, stages[0])
    names = {n for n, p in model.named_parameters() if p.requires_grad}
    assert names and all(n.startswith(("cell.", "decoder.")) for n in names)
    assert len(params) == len(names)
    set_train_mode(model, stages[0])
    assert model.decoder.training and model.cell.training and not model.encoder.training
    assert not model.feature_extractor.training
    apply_stage(model, stages[2], freeze_bn=True)
    bn = model.encoder.aggregator0[1]
    assert isinstance(bn, torch.nn.BatchNorm2d) and not bn.weight.requires_grad
    assert model.encoder.aggregator0[0].weight.requires_grad
    pair = pair_stages(PairTrainConfig(out=Path("x"), steps=10, freeze_backbone_steps=4))
    assert [(s.name, s.steps) for s in pair] == [("backbone_frozen", 4), ("all", 6)]
    assert "feature_extractor" not in pair[0].trainable
    assert locate_step(pair, 0) == (0, 0) and locate_step(pair, 4) == (1, 0) and locate_step(pair, 9) == (1, 5)
    assert locate_step(pair, 10) == (2, 0)


def test_small_preset_size_and_flops(tmp_path: Path) -> None:
    from videomvs.models.presets import arch_from_preset, count_flops, preset_cost
    from videomvs.weights import load_weights, save_weights

    arch = arch_from_preset("small")
    assert arch.hyper_channels == 16 and arch.n_planes == 32
    cost = preset_cost("small", "fusion", (64, 64))
    model = build_network("fusion", **arch.to_dict())
    path = save_weights(model, tmp_path / "small.safetensors", provenance={"preset": "small"}, dtype=torch.float16)
    size = path.stat().st_size
    assert size <= 25_000_000
    assert cost.fp16_bytes <= size <= cost.fp16_bytes + 200_000  # + the JSON header
    assert cost.parameters == sum(p.numel() for p in model.parameters())
    assert load_weights(path).arch == arch  # the file rebuilds the small network
    # convolution FLOPs grow with the pixel count: 4× the pixels → ≈ 4× the FLOPs
    ratio = count_flops("pair", arch, (128, 64)) / count_flops("pair", arch, (64, 32))
    assert 3.8 < ratio < 4.05
    with pytest.raises(ValueError, match="unknown architecture preset"):
        arch_from_preset("huge")


def test_torchvision_mnasnet_key_mapping(tmp_path: Path) -> None:
    source = build_network("pair", **TINY_ARCH)
    inverse = {v: k for k, v in ckpt_io.TORCHVISION_MNASNET_LAYERS.items()}
    tv_state = {"classifier.1.weight": torch.zeros(1000, 1280)}
    for key, value in source.state_dict().items():
        if key.startswith("feature_extractor."):
            rest = key[len("feature_extractor."):]
            parts = rest.split(".")
            prefix = ".".join(parts[:2])
            tv_state[f"layers.{inverse[prefix]}.{'.'.join(parts[2:])}"] = value.clone()
    torch.save(tv_state, tmp_path / "mnasnet.pth")
    target = build_network("pair", **TINY_ARCH)
    n = ckpt_io.load_backbone_weights(target, tmp_path / "mnasnet.pth")
    assert n == sum(1 for k in source.state_dict() if k.startswith("feature_extractor."))
    for key, value in source.state_dict().items():
        if key.startswith("feature_extractor."):
            assert torch.equal(target.state_dict()[key], value)
    del tv_state["layers.13.0.layers.0.weight"]
    torch.save(tv_state, tmp_path / "broken.pth")
    from videomvs.errors import WeightsError

    with pytest.raises(WeightsError, match="1 missing keys"):
        ckpt_io.load_backbone_weights(target, tmp_path / "broken.pth")


def test_config_json_round_trip() -> None:
    cfg = FusionTrainConfig(out=Path("runs/x"), stages=("everything", "cell_finetune"), betas=(0.8, 0.99))
    back = config_from_dict(FusionTrainConfig, json.loads(json.dumps(config_to_dict(cfg))))
    assert back == cfg
    with pytest.raises(ConfigError, match="unknown option"):
        config_from_dict(PairTrainConfig, {"out": "x", "bogus": 1})


# ---------------------------------------------------------------------------------------------------------------
# objectives: the loss goes down on a fixed batch; AMP path


def _fixed_batch(root: Path, length: int) -> dict:
    source = SceneFolderSource(root / "scene3")
    samples = crawl_samples([source], length)
    return torch.utils.data.default_collate([TrainingDataset([source], samples[:2], (64, 64))[i] for i in (0, 1)])


@pytest.mark.parametrize("network", ["pair", "fusion"])
def test_overfits_a_fixed_batch(synth_root: Path, network: str) -> None:
    batch = _fixed_batch(synth_root, 2 if network == "pair" else 3)
    torch.manual_seed(0)
    model = build_network(network, **TINY_ARCH).train()
    objective = PairObjective(model) if network == "pair" else FusionObjective(model, warp="gt")
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(12):
        loss, info = objective(batch["images"], batch["depths"], batch["world_T_cam"], batch["K"])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert info["depth"].shape == (2, 1, 64, 64)
    assert losses[-1] < 0.8 * losses[0], losses
    assert sum(b < a for a, b in zip(losses[:-1], losses[1:])) >= 9, losses


@pytest.mark.parametrize("ablation", [{"cell": "gru"}, {"fusion": "naive"}, {"lstm_variant": 3}])
def test_fusion_ablations_train(synth_root: Path, ablation: dict) -> None:
    batch = _fixed_batch(synth_root, 3)
    model = build_network("fusion", **TINY_ARCH, **ablation).train()
    loss, _ = FusionObjective(model, warp="gt")(batch["images"], batch["depths"], batch["world_T_cam"], batch["K"])
    loss.backward()
    cell_grads = [p.grad for n, p in model.named_parameters() if group_of(n) == "cell"]
    assert cell_grads and all(g is not None and torch.isfinite(g).all() for g in cell_grads)


def test_fusion_pred_warp_and_bf16_autocast_on_cpu(synth_root: Path) -> None:
    batch = _fixed_batch(synth_root, 3)
    model = build_network("fusion", **TINY_ARCH).train()
    objective = FusionObjective(model, warp="pred", amp_dtype=torch.bfloat16)
    loss, info = objective(batch["images"], batch["depths"], batch["world_T_cam"], batch["K"])
    loss.backward()
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    assert model.cell.conv.weight.grad is not None and torch.isfinite(model.cell.conv.weight.grad).all()


def test_bf16_training_keeps_the_cost_volume_in_float32(synth_root: Path) -> None:
    """The matching loss must see the float32 cost volume of the bf16 features, not a bf16-rounded copy: on the
    rounded copy the feature scale ran away in training (TRAINING.md, "Finding"); only the encoder's input is
    rounded."""
    batch = _fixed_batch(synth_root, 2)
    model = build_network("pair", **TINY_ARCH).train().to(memory_format=torch.channels_last)
    objective = PairObjective(model, amp_dtype=torch.bfloat16, cost_loss_weight=1.0)
    images = batch["images"]
    feats = objective.batched_features(images)
    assert feats[0][0].dtype == torch.bfloat16
    seen = []
    encode = model.encode
    model.encode = lambda features, cost: seen.append(cost) or encode(features, cost)
    out = model.step(feats[1], [feats[0][0]], batch["world_T_cam"][:, 1], [batch["world_T_cam"][:, 0]], batch["K"],
                     images[:, 1], hooks=objective.hooks(images))
    cost = out.extras["cost_volume"]
    assert cost.dtype == torch.float32
    with torch.no_grad():
        exact = model.cost_volume(feats[1][0].float(), [feats[0][0].float()], batch["world_T_cam"][:, 1],
                                  [batch["world_T_cam"][:, 0]], batch["K"])
    torch.testing.assert_close(cost, exact, rtol=1e-5, atol=1e-5)
    assert not torch.equal(cost, cost.to(torch.bfloat16).float())  # i.e. not rounded to bf16
    assert seen[0].dtype == torch.bfloat16 and torch.equal(seen[0], cost.to(torch.bfloat16))


# ---------------------------------------------------------------------------------------------------------------
# commands end to end


def test_train_pair_overfit_cli_writes_run_folder(synth_root: Path, tmp_path: Path) -> None:
    run = tmp_path / "pair_overfit"
    status = cli_main(["train", "pair", "--out", str(run), *TINY_ARGS, *_data_args(synth_root, val=True),
                       "--steps", "10", "--freeze-backbone-steps", "0", "--batch-size", "2", "--lr", "1e-3",
                       "--overfit-batches", "1", "--val-every", "5", "--preview-every", "5", "--ckpt-every", "5"])
    assert status == 0
    train = [m for m in _metrics(run) if m["split"] == "train"]
    assert [m["step"] for m in train] == list(range(1, 11))
    assert train[-1]["loss"] < 0.85 * train[0]["loss"]
    val = [m for m in _metrics(run) if m["split"] == "val"]
    assert [m["step"] for m in val] == [5, 10] and all(np.isfinite(m["abs_inv"]) for m in val)
    saved = json.loads((run / "config.json").read_text())
    assert saved["network"] == "pair" and saved["resolved"]["arch"]["hyper_channels"] == 4
    assert saved["resolved"]["image_size"] == [64, 64] and saved["config"]["overfit_batches"] == 1
    assert [s for s, _ in ckpt_io.list_checkpoints(run)] == [5, 10]
    assert ckpt_io.best_checkpoint_path(run, "all").is_file()
    assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").iterdir())
    # the same folder again without --resume is refused, nothing is touched
    before = (run / "config.json").read_bytes()
    assert cli_main(["train", "pair", "--out", str(run), *TINY_ARGS, *_data_args(synth_root)]) == 2
    assert (run / "config.json").read_bytes() == before
    # --resume with a different architecture is refused
    assert cli_main(["train", "pair", "--out", str(run), "--resume", "--arch.hyper-channels", "8"]) == 2


def test_train_bad_input_writes_nothing(synth_root: Path, tmp_path: Path) -> None:
    run = tmp_path / "bad"
    assert cli_main(["train", "pair", "--out", str(run), *TINY_ARGS, "--data.train-split",
                     str(tmp_path / "missing.txt")]) == 2
    assert cli_main(["train", "pair", "--out", str(run), *TINY_ARGS]) == 2  # no data at all
    assert cli_main(["train", "fusion", "--out", str(run), *TINY_ARGS, *_data_args(synth_root),
                     "--init-from", str(tmp_path / "nowhere")]) == 2
    assert cli_main(["train", "pair", "--out", str(run), "--resume"]) == 2  # nothing to resume
    assert not run.exists()


def _pair_cmd(run: Path, root: Path, steps: int) -> list[str]:
    return [sys.executable, "-m", "videomvs.cli", "train", "pair", "--out", str(run), *TINY_ARGS, *_data_args(root),
            "--steps", str(steps), "--freeze-backbone-steps", "2", "--batch-size", "2", "--ckpt-every", "1",
            "--keep-checkpoints", "2", "--preview-every", "0"]


@pytest.mark.slow
def test_pair_resume_after_sigkill_is_bit_exact(synth_root: Path, tmp_path: Path) -> None:
    steps = 6
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    ref, killed = tmp_path / "ref", tmp_path / "killed"
    subprocess.run(_pair_cmd(ref, synth_root, steps), check=True, env=env, capture_output=True)
    proc = subprocess.Popen(_pair_cmd(killed, synth_root, steps), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not ckpt_io.step_checkpoint_path(killed, 2).is_file() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    still_running = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert still_running, "the run finished before it could be killed"
    at_kill = [s for s, _ in ckpt_io.list_checkpoints(killed)]
    assert at_kill and max(at_kill) < steps
    resumed = subprocess.run([sys.executable, "-m", "videomvs.cli", "train", "pair", "--out", str(killed), "--resume",
                              "--no-progress"], env=env, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming from" in resumed.stderr
    a = ckpt_io.load_checkpoint(ckpt_io.step_checkpoint_path(ref, steps))
    b = ckpt_io.load_checkpoint(ckpt_io.step_checkpoint_path(killed, steps))
    assert _models_equal(a["model"], b["model"])
    assert _optim_equal(a["optimizer"], b["optimizer"])
    assert [m["loss"] for m in _metrics(ref)] == [m["loss"] for m in _metrics(killed)]
    assert len(ckpt_io.list_checkpoints(killed)) == 2  # --keep-checkpoints


def test_fusion_stages_stop_resume_bit_exact_and_export(synth_root: Path, tmp_path: Path) -> None:
    from videomvs.train.loop import train
    import tyro

    from videomvs.train.config import TrainConfig

    # a pair checkpoint to start from (another seed: its random decoder differs from the fusion run's)
    pair_run = tmp_path / "pair"
    assert cli_main(["train", "pair", "--out", str(pair_run), *TINY_ARGS, *_data_args(synth_root),
                     "--steps", "1", "--batch-size", "1", "--freeze-backbone-steps", "0", "--seed", "1"]) == 0
    args = ["fusion", *TINY_ARGS, "--init-from", str(pair_run), "--data.synthetic-train", "1",
            "--data.synthetic-frames", "40", "--data.synthetic-fps", "10", "--data.synthetic-size", "64x64",
            "--data.synthetic-texture-size", "64", "--data.subsequence-length", "3", "--data.val-split",
            str(synth_root / "val.txt"), "--data.val-samples", "1", "--batch-size", "1",
            "--cell-decoder-steps", "1", "--fpn-encoder-steps", "1", "--everything-steps", "2",
            "--cell-finetune-steps", "1", "--val-every", "0", "--preview-every", "2", "--keep-checkpoints", "9"]
    ref = train(tyro.cli(TrainConfig, args=[*args, "--out", str(tmp_path / "ref")]))
    part = tmp_path / "part"
    train(tyro.cli(TrainConfig, args=[*args, "--out", str(part), "--stop-after", "3"]))
    assert [s for s, _ in ckpt_io.list_checkpoints(part)][-1] == 3
    assert ckpt_io.load_checkpoint(ckpt_io.step_checkpoint_path(part, 3))["stage_name"] == "everything"
    train(tyro.cli(TrainConfig, args=["fusion", "--out", str(part), "--resume", "--no-progress"]))
    a = ckpt_io.load_checkpoint(ckpt_io.latest_checkpoint(ref))
    b = ckpt_io.load_checkpoint(ckpt_io.latest_checkpoint(part))
    assert a["step"] == b["step"] == 5 and a["stage_name"] == "cell_finetune"
    assert _models_equal(a["model"], b["model"]) and _optim_equal(a["optimizer"], b["optimizer"])
    stages = [m["stage"] for m in _metrics(ref) if m["split"] == "train"]
    assert stages == ["cell_decoder", "fpn_encoder", "everything", "everything", "cell_finetune"]
    # the pair network's encoder was loaded, the last stage changed only the cell
    pair_state = ckpt_io.load_checkpoint(ckpt_io.latest_checkpoint(pair_run))["model"]
    first = ckpt_io.load_checkpoint(ckpt_io.step_checkpoint_path(ref, 1))["model"]
    assert torch.equal(first["encoder.block0.down.0.weight"], pair_state["encoder.block0.down.0.weight"])
    assert not torch.equal(first["decoder.head_full.0.weight"], pair_state["decoder.head_full.0.weight"])
    before_finetune = ckpt_io.load_checkpoint(ckpt_io.best_checkpoint_path(ref, "everything"))["model"]
    changed = {k.split(".")[0] for k in a["model"] if not torch.equal(a["model"][k], before_finetune[k])}
    assert changed == {"cell"}

    # export: fp16 weights that predict rebuilds (architecture from the metadata)
    out = tmp_path / "fusion.safetensors"
    assert cli_main(["export-weights", str(ref), "--out", str(out), "--fp16"]) == 0
    from videomvs.weights import load_weights, read_metadata

    meta = read_metadata(out)
    assert meta["network"] == "fusion" and meta["arch"]["hyper_channels"] == 4
    assert meta["provenance"]["step"] == 5 and meta["provenance"]["preset"] == "small"
    model = load_weights(out)
    assert torch.allclose(model.state_dict()["cell.conv.weight"], a["model"]["cell.conv.weight"].half().float())
    assert cli_main(["export-weights", str(ref), "--out", str(out)]) == 2  # exists, no --overwrite
    pred = tmp_path / "pred"
    assert cli_main(["predict", str(synth_root / "scene4"), "--out", str(pred), "--weights", str(out),
                     "--size", "64x64", "--max-frames", "12", "--no-progress"]) == 0
    assert (pred / "predictions.npz").is_file()


# ---------------------------------------------------------------------------------------------------------------
# learning-rate schedule and continuing a pair network


def test_stage_lr_cosine_hand_worked() -> None:
    from videomvs.train.stages import Stage, stage_lr

    stage = Stage("all", 11, 1e-3, ("encoder",))
    assert [stage_lr(stage, s) for s in (0, 5, 10)] == [1e-3] * 3  # constant = the paper
    # warm-up over 2 steps, then a half cosine over the 8 remaining step gaps down to 0.1 × lr
    lrs = [stage_lr(stage, s, "cosine", warmup_steps=2, min_factor=0.1) for s in range(11)]
    assert lrs[0] == pytest.approx(0.5e-3) and lrs[1] == pytest.approx(1e-3) and lrs[2] == pytest.approx(1e-3)
    assert lrs[6] == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5))  # half-way: cos(pi / 2) = 0
    assert lrs[10] == pytest.approx(1e-4)
    assert all(a >= b for a, b in zip(lrs[2:], lrs[3:]))
    with pytest.raises(ValueError, match="schedule"):
        stage_lr(stage, 0, "linear")


def test_pair_init_from_and_cosine_schedule_cli(synth_root: Path, tmp_path: Path) -> None:
    from videomvs.weights import save_weights

    first, second = tmp_path / "first", tmp_path / "second"
    common = [*TINY_ARGS, *_data_args(synth_root), "--freeze-backbone-steps", "0", "--batch-size", "1",
              "--preview-every", "0"]
    assert cli_main(["train", "pair", "--out", str(first), *common, "--steps", "2", "--seed", "1"]) == 0
    start = ckpt_io.load_checkpoint(ckpt_io.latest_checkpoint(first))["model"]
    assert cli_main(["train", "pair", "--out", str(second), *common, "--steps", "5", "--init-from", str(first),
                     "--lr", "1e-3", "--lr-schedule", "cosine", "--warmup-steps", "2", "--lr-min-factor", "0.2",
                     "--ckpt-every", "1", "--keep-checkpoints", "9"]) == 0
    lrs = [m["lr"] for m in _metrics(second) if m["split"] == "train"]
    assert lrs == pytest.approx([5e-4, 1e-3, 1e-3, 6e-4, 2e-4])
    saved = json.loads((second / "config.json").read_text())
    assert saved["config"]["init_from"] == str(first) and saved["config"]["lr_schedule"] == "cosine"
    # after one small step the weights are those of the first run, not the run's own seed-0 initialisation
    after_one = ckpt_io.load_checkpoint(ckpt_io.step_checkpoint_path(second, 1))["model"]
    torch.manual_seed(0)
    own_init = build_network("pair", **saved["resolved"]["arch"]).state_dict()
    key = "encoder.block0.down.0.weight"
    assert (after_one[key] - start[key]).abs().max() < 0.01
    assert (after_one[key] - own_init[key]).abs().max() > 0.05
    # a fusion network cannot seed a pair network
    fusion_file = tmp_path / "fusion.safetensors"
    save_weights(build_network("fusion", **saved["resolved"]["arch"]), fusion_file, provenance={"note": "test"})
    with pytest.raises(Exception, match="a pair network can only start from a pair network"):
        ckpt_io.load_initial_weights(build_network("pair", **saved["resolved"]["arch"]), fusion_file)


def test_cost_volume_matching_loss_hand_worked() -> None:
    from videomvs.geometry.planes import depth_planes
    from videomvs.train.loss import cost_volume_matching_loss

    n = 8
    planes = depth_planes(n, 0.25, 20.0).double()
    # ground truth exactly on plane 3 at every pixel; a peak there scores low, a peak elsewhere high
    gt = torch.full((1, 1, 4, 4), float(planes[3]))
    peak_right, peak_wrong = torch.zeros(1, n, 4, 4), torch.zeros(1, n, 4, 4)
    peak_right[:, 3], peak_wrong[:, 6] = 5.0, 5.0
    right = cost_volume_matching_loss(peak_right, gt, 0.25, 20.0)
    wrong = cost_volume_matching_loss(peak_wrong, gt, 0.25, 20.0)
    # standardised peak: z = 5 / std over 8 values with one 5 (unbiased) -> cross-entropy by hand
    z = (peak_right[0, :, 0, 0] - peak_right[0, :, 0, 0].mean()) / (peak_right[0, :, 0, 0].std() + 1e-5)
    expected = -torch.log_softmax(3.0 * z, 0)[3]
    assert float(right) == pytest.approx(float(expected), rel=1e-2) and float(wrong) > 5.0
    # the loss does not depend on the scale of the scores
    assert float(cost_volume_matching_loss(10 * peak_right, gt, 0.25, 20.0)) == pytest.approx(float(right), rel=1e-3)
    # half-way between planes 2 and 3 in inverse depth: the target is split evenly
    inv = 0.5 * (1 / planes[2] + 1 / planes[3])
    mid = torch.full((1, 1, 4, 4), float(1 / inv))
    two = torch.zeros(1, n, 4, 4)
    two[:, 2], two[:, 3] = 5.0, 5.0
    one = torch.zeros(1, n, 4, 4)
    one[:, 3] = 5.0
    assert float(cost_volume_matching_loss(two, mid, 0.25, 20.0)) < float(cost_volume_matching_loss(one, mid, 0.25, 20.0))
    # no valid pixel (no ground truth, or outside the planes) -> 0
    assert float(cost_volume_matching_loss(peak_right, torch.zeros(1, 1, 4, 4), 0.25, 20.0)) == 0.0
    assert float(cost_volume_matching_loss(peak_right, torch.full((1, 1, 4, 4), 50.0), 0.25, 20.0)) == 0.0
    with pytest.raises(ValueError, match="cost_bdhw"):
        cost_volume_matching_loss(torch.zeros(1, 1, 4, 4), gt, 0.25, 20.0)


def test_cost_loss_weight_trains_the_features_through_the_cost_volume() -> None:
    torch.manual_seed(0)
    model = build_network("pair", **TINY_ARCH).eval()  # BatchNorm statistics independent of how frames are batched
    images = torch.randn(2, 2, 3, 64, 64)
    depths = torch.rand(2, 2, 1, 64, 64) * 3 + 1
    poses = torch.eye(4).repeat(2, 2, 1, 1)
    poses[:, 1, 0, 3] = 0.2
    K = torch.tensor([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]]).repeat(2, 1, 1)
    plain, _ = PairObjective(model)(images, depths, poses, K)
    with_cost, _ = PairObjective(model, cost_loss_weight=0.5)(images, depths, poses, K)
    assert float(with_cost) > float(plain)
    assert float(with_cost) - float(plain) == pytest.approx(sum(float(PairObjective(
        model, cost_loss_weight=0.5).cost_loss(model.cost_volume(model.features(images[:, r])[0],
        [model.features(images[:, 1 - r])[0]], poses[:, r], [poses[:, 1 - r]], K), depths[:, r])) for r in (0, 1)),
        rel=1e-4)
    # the extra term alone: gradients reach the feature extractor, not the decoder
    model.zero_grad()
    extra = PairObjective(model, cost_loss_weight=0.5).cost_loss(
        model.cost_volume(model.features(images[:, 0])[0], [model.features(images[:, 1])[0]], poses[:, 0],
                          [poses[:, 1]], K), depths[:, 0])
    extra.backward()
    grads = {n.split(".")[0]: p.grad for n, p in model.named_parameters() if p.grad is not None}
    assert "feature_extractor" in grads and float(grads["feature_extractor"].abs().sum()) > 0
    assert "decoder" not in grads and "encoder" not in grads
    with pytest.raises(ConfigError, match="cost-loss-weight"):
        PairTrainConfig(out=Path("x"), cost_loss_weight=-1.0, data=dataclasses.replace(PairTrainConfig(out=Path("x")).data,
                        synthetic_train=1)).validate()


# ---------------------------------------------------------------------------------------------------------------
# BatchNorm statistics


def test_recalibrate_batchnorm_is_the_exact_average_and_restores_everything() -> None:
    from torch import nn

    from videomvs.train.batchnorm import recalibrate_batchnorm

    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4, momentum=0.0003), nn.ReLU()).eval()
    conv_before = model[0].weight.clone()
    batches = [torch.randn(2, 3, 8, 8) * (i + 1) + i for i in range(3)]
    assert recalibrate_batchnorm(model, model, batches) == 3
    with torch.no_grad():
        outs = [model[0](b) for b in batches]
    means = torch.stack([o.mean((0, 2, 3)) for o in outs]).mean(0)
    variances = torch.stack([o.permute(1, 0, 2, 3).flatten(1).var(1, unbiased=True) for o in outs]).mean(0)
    bn = model[1]
    assert torch.allclose(bn.running_mean, means, atol=1e-5) and torch.allclose(bn.running_var, variances, rtol=1e-4)
    assert bn.momentum == 0.0003 and not bn.training and not model.training
    assert torch.equal(model[0].weight, conv_before)
    # no batch: nothing changes
    mean = bn.running_mean.clone()
    assert recalibrate_batchnorm(model, model, []) == 0 and torch.equal(bn.running_mean, mean)


def test_bn_recalibration_in_training_and_export(synth_root: Path, tmp_path: Path) -> None:
    from videomvs.weights import load_weights

    args = [*TINY_ARGS, *_data_args(synth_root, val=True), "--steps", "2", "--freeze-backbone-steps", "0",
            "--batch-size", "1", "--val-every", "1", "--preview-every", "0"]
    plain, recal = tmp_path / "plain", tmp_path / "recal"
    assert cli_main(["train", "pair", "--out", str(plain), *args]) == 0
    assert cli_main(["train", "pair", "--out", str(recal), *args, "--bn-recalibration-batches", "2"]) == 0
    # nothing is frozen in pair training: the same losses and weights, only the running statistics differ
    assert [m["loss"] for m in _metrics(plain) if m["split"] == "train"] == \
        [m["loss"] for m in _metrics(recal) if m["split"] == "train"]
    a = ckpt_io.load_checkpoint(ckpt_io.latest_checkpoint(plain))["model"]
    b = ckpt_io.load_checkpoint(ckpt_io.latest_checkpoint(recal))["model"]
    key = "feature_extractor.layer1.1.running_mean"
    assert key in a and torch.equal(a["encoder.block0.down.0.weight"], b["encoder.block0.down.0.weight"])
    assert not torch.allclose(a[key], b[key])
    # export --recalibrate-bn re-estimates from the run's data: weights kept, statistics those of the trained run
    out = tmp_path / "pair.safetensors"
    assert cli_main(["export-weights", str(plain), "--out", str(out), "--recalibrate-bn", "2"]) == 0
    exported = load_weights(out).state_dict()
    assert torch.equal(exported["encoder.block0.down.0.weight"], a["encoder.block0.down.0.weight"])
    assert torch.allclose(exported[key], b[key], atol=1e-6)  # the same fixed batches as the training option
