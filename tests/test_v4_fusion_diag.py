"""scripts/v4_fusion_diag.sh (why the v4 campaign's leg fusion-1 lost): two fusion arms from pair-1's carried weights
in parallel, each with its own data and rate, scored and recorded once; a recorded arm is not run again. The CLI is a
stand-in."""

from __future__ import annotations

import json
from pathlib import Path

from _v4_fake import run_script


def _run(tmp_path: Path, arms: str) -> tuple[int, list[str]]:
    env = {"V4D_ROOT": str(tmp_path / "diag"), "V4D_RESULTS": str(tmp_path / "diag.jsonl"), "V4D_ARMS": arms,
           "V4D_CORES": "none none", "V4D_VAL": str(tmp_path / "val"), "V4D_FRAMES": str(tmp_path / "frames"),
           "V4D_STEPS_SCALE": "0.01", "V4_AMP": "off",
           "V4P_EVERY": "0.2", "V4P_WAIT": "30", "FAKE_TRAIN_SLEEP": "1"}
    rc, calls, output = run_script(tmp_path, "v4_fusion_diag.sh", "", env)
    assert rc == 0, output
    return rc, calls


def test_two_arms_train_with_their_own_rate_and_data_and_are_recorded_once(tmp_path):
    _, calls = _run(tmp_path, "f-control f-lowlr")
    names = [c.split()[0] for c in calls]
    assert names[:2] == ["prerender", "prerender"] and "train" not in names[:2]  # the frames first
    assert all("--data.synthetic-seed 2000" in c for c in calls if c.startswith("prerender"))
    trains = {c.split("--out ")[1].split()[0].rsplit("/", 1)[1]: c for c in calls if c.startswith("train")}
    assert sorted(trains) == ["f-control", "f-lowlr"]
    assert "--lr 2e-4" in trains["f-control"] and "--lr 5e-5" in trains["f-lowlr"]
    for c in trains.values():
        assert "--init-from campaign/v4/pair-1.safetensors" in c and "--init-decoder" in c
        assert "--data.scale-range 0.5 2.0" in c and "--stages cell_decoder fpn_encoder everything" in c
        assert "--everything-steps 8" in c and f"--data.frame-cache {tmp_path / 'frames'}" in c
    rows = [json.loads(line) for line in (tmp_path / "diag.jsonl").read_text().splitlines()]
    assert sorted(r["arm"] for r in rows) == ["f-control", "f-lowlr"]
    assert all(r["metrics"]["all"]["abs_rel"] == 0.27 and r["wall_s"] >= 0 for r in rows)
    _, calls = _run(tmp_path, "f-control f-noscale")  # f-control is recorded: only f-noscale runs
    trains = [c for c in calls if c.startswith("train")]
    assert len(trains) == 1 and "--data.scale-range" not in trains[0] and "/f-noscale" in trains[0]


def test_the_frozen_batchnorm_arms_add_freeze_bn_and_the_cpu_time_is_sampled(tmp_path):
    _, calls = _run(tmp_path, "f-fbn f-fbn-lowlr")
    trains = {c.split("--out ")[1].split()[0].rsplit("/", 1)[1]: c for c in calls if c.startswith("train")}
    assert sorted(trains) == ["f-fbn", "f-fbn-lowlr"] and all("--freeze-bn" in c for c in trains.values())
    assert "--lr 2e-4" in trains["f-fbn"] and "--lr 5e-5" in trains["f-fbn-lowlr"]
    rows = [json.loads(line) for line in (tmp_path / "diag.jsonl").read_text().splitlines()]
    assert all(r["recipe"].endswith("; --freeze-bn; last checkpoint") for r in rows)
    poll = (tmp_path / "diag" / "x0.01" / "cpu.log").read_text().splitlines()  # sampled while the arms trained
    assert poll and all(line.split()[0].isdigit() for line in poll)
    assert any("/x0.01/f-fbn-lowlr " in line + " " for line in poll)  # an arm's process, by its run folder
