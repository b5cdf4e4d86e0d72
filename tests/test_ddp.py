"""Data-parallel training: two processes under torchrun (gloo on CPU) keep identical parameters, and learn."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from videomvs.train import checkpoint as ckpt_io


def _write_data(root: Path) -> Path:
    from videomvs.synthetic import SyntheticConfig, write_scene

    write_scene(SyntheticConfig(seed=5, n_frames=40, width=64, height=64, texture_size=64, fps=10.0),
                root / "scene", progress=False)
    split = root / "train.txt"
    split.write_text("scene\n")
    return split


@pytest.mark.slow
def test_two_process_ddp_replicas_stay_identical(tmp_path: Path) -> None:
    split = _write_data(tmp_path)
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "videomvs.cli", "train", "pair", "--out", str(run), "--preset", "small",
           "--arch.n-planes", "8", "--arch.hyper-channels", "4", "--data.train-split", str(split),
           "--data.image-size", "64x64", "--data.workers", "0", "--steps", "3", "--freeze-backbone-steps", "1",
           "--batch-size", "1", "--log-every", "1", "--ckpt-every", "3", "--no-progress", "--threads", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    replicas = json.loads((run / "replicas.json").read_text())
    assert replicas["step"] == 3
    assert len(replicas["checksums"]) == 2 and replicas["identical"] is True
    assert replicas["checksums"][0] == replicas["checksums"][1]

    saved = json.loads((run / "config.json").read_text())
    assert saved["resolved"]["world_size"] == 2 and saved["resolved"]["global_batch_size"] == 2
    # the replicas learned: the saved parameters differ from the seeded initialisation, in both stages' modules
    from videomvs.train.config import config_from_dict, PairTrainConfig
    from videomvs.train.loop import build_model, parameter_checksum

    cfg = config_from_dict(PairTrainConfig, saved["config"])
    initial = build_model(cfg)
    trained = ckpt_io.load_checkpoint(ckpt_io.step_checkpoint_path(run, 3))
    init_state = initial.state_dict()
    for key in ("decoder.head_full.0.weight", "feature_extractor.layer1.0.weight"):
        assert not torch.equal(init_state[key], trained["model"][key]), key
    initial.load_state_dict(trained["model"])
    assert parameter_checksum(initial) == replicas["checksums"][0]  # the checkpoint is the replicas' state
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2, 3]  # only rank 0 writes
