"""scripts/v4_long.sh (the v4 campaign's long legs): a leg renders its frames into the frame cache (one prerender
process per core), then trains, is exported, evaluated, recorded with its chunks (steps, wall and CPU time per
process) and carried as fp16 weights for the next leg; a failed prerender stops it before training; a killed leg
resumes; a recorded leg is not run again in a new session. The CLI is a stand-in."""

from __future__ import annotations

import json
from pathlib import Path

from _v4_fake import run_script


def _run(tmp_path: Path, root: Path, *, what: str = "run", **env_extra: str) -> tuple[int, list[str]]:
    env = {"V4L_ROOT": str(root), "V4_ROOT": str(root / "ablation"), "V4L_RESULTS": str(tmp_path / "long.jsonl"),
           "V4L_CARRY": str(tmp_path / "carry"), "V4L_TRAIN_CORES": "none", "V4L_RANKS": "1", "V4L_RENDER_CORES": "none",
           "V4_VAL_SEEDS": "1", "V4_AMP": "off", **env_extra}
    rc, calls, output = run_script(tmp_path, "v4_long.sh", what, env)
    assert rc in (0, 1, 2, 137), output
    return rc, calls


def test_a_leg_renders_its_frames_then_trains_is_recorded_carried_and_not_run_again(tmp_path):
    rc, calls = _run(tmp_path, tmp_path / "s1", V4L_RENDER_CORES="0 0", V4L_LEGS="pair-1")
    assert rc == 0
    names = [c.split()[0] for c in calls]
    assert names.count("train") == 1 and names.count("prerender") == 2 and names.count("evaluate-suite") == 1
    assert names.index("train") > max(i for i, n in enumerate(names) if n == "prerender")  # frames first
    renders = [c for c in calls if c.startswith("prerender")]
    assert all("--data.synthetic-train 200" in c and "--data.frame-cache" in c for c in renders)
    assert {c.split("--part ")[1].split()[0] for c in renders} == {"0", "1"}
    train = next(c for c in calls if c.startswith("train"))
    assert "--init-from src/videomvs/weights/pairnet.safetensors" in train and "--steps 2000" in train and "--batch-size 8" in train
    assert "--data.frame-cache" in train and "--data.live-scenes 16" in train
    row = json.loads((tmp_path / "long.jsonl").read_text())
    assert row["arm"] == "pair-1" and row["metrics"]["v3world"]["abs_rel"] == 0.25
    roles = [c["role"] for c in row["chunks"]]
    assert sorted(roles) == ["prerender", "prerender", "train"]
    train_chunk = next(c for c in row["chunks"] if c["role"] == "train")
    assert (train_chunk["start_step"], train_chunk["end_step"], train_chunk["rc"]) == (0, 2000, 0)
    assert train_chunk["wall_s"] >= 1.0
    assert (tmp_path / "carry" / "pair-1.safetensors").is_file()
    assert any("--fp16" in c for c in calls if c.startswith("export-weights"))
    rc, calls = _run(tmp_path, tmp_path / "s2", V4L_LEGS="pair-1")  # a new session: the run folders are gone, the record is kept
    assert rc == 0 and not any(c.startswith("train") for c in calls)


def test_a_failed_prerender_stops_the_leg_before_training(tmp_path):
    rc, calls = _run(tmp_path, tmp_path / "s1", V4L_RENDER_CORES="0", FAKE_RENDER_FAIL="1")
    assert rc != 0 and not any(c.startswith("train") for c in calls)
    assert not (tmp_path / "long.jsonl").exists()


def test_a_killed_leg_stops_the_chain_and_resumes(tmp_path):
    rc, calls = _run(tmp_path, tmp_path / "s1", FAKE_DIE="1", V4L_STEPS_SCALE="0.01", V4L_LEGS="pair-1")
    assert rc == 137 and not (tmp_path / "long.jsonl").exists()
    assert not (tmp_path / "s1" / "pair-1" / ".done").exists()
    rc, calls = _run(tmp_path, tmp_path / "s1", V4L_STEPS_SCALE="0.01", V4L_LEGS="pair-1")
    assert rc == 0
    train = next(c for c in calls if c.startswith("train"))
    assert "--resume" in train and "--steps 20" in train and "--warmup-steps 1" in train
    chunks = json.loads((tmp_path / "long.jsonl").read_text())["chunks"]
    assert [(c["start_step"], c["end_step"], c["rc"]) for c in chunks] == [(0, 2, 137), (2, 20, 0)]


def test_baseline_records_the_bundled_weights(tmp_path):
    rc, calls = _run(tmp_path, tmp_path / "s1", what="baseline")
    assert rc == 0
    suites = [c for c in calls if c.startswith("evaluate-suite")]
    assert len(suites) == 2 and "pairnet.safetensors" in suites[0] and "fusionnet.safetensors" in suites[1]
    rows = [json.loads(line) for line in (tmp_path / "long.jsonl").read_text().splitlines()]
    assert [r["arm"] for r in rows] == ["v3-pair", "v3-fusion"]


def test_the_global_batch_must_split_evenly_between_the_processes(tmp_path):
    rc, calls = _run(tmp_path, tmp_path / "s1", V4L_RANKS="3")
    assert rc == 2 and not any(c.startswith("train") for c in calls)


def test_the_fusion_leg_starts_from_the_carried_pair_network(tmp_path):
    rc, calls = _run(tmp_path, tmp_path / "s1", V4L_LEGS="fusion-1")
    assert rc == 2 and not any(c.startswith("train") for c in calls)  # no carried pair-1 weights yet
    rc, calls = _run(tmp_path, tmp_path / "s1", V4L_LEGS="pair-1 fusion-1")  # pair-1, then fusion-1 from its carry
    assert rc == 0
    trains = [c for c in calls if c.startswith("train")]
    assert [t.split()[1] for t in trains] == ["pair", "fusion"]
    fusion = trains[1]
    assert f"--init-from {tmp_path / 'carry' / 'pair-1.safetensors'}" in fusion and "--init-decoder" in fusion
    assert "--batch-size 2" in fusion and "--everything-steps 5520" in fusion and "--cell-finetune-steps 1380" in fusion
    rows = [json.loads(line) for line in (tmp_path / "long.jsonl").read_text().splitlines()]
    assert [r["arm"] for r in rows] == ["pair-1", "fusion-1"] and (tmp_path / "carry" / "fusion-1.safetensors").is_file()


def test_real_wants_the_two_legs(tmp_path):
    rc, calls = _run(tmp_path, tmp_path / "s1", what="real")
    assert rc == 2 and calls == []


def _diag(tmp_path: Path, **scores: float) -> dict[str, str]:
    """Full-length records of the diagnosis arms (f_control=..., f_lowlr=..., f_fbn=..., f_fbn_lowlr=...; also a
    half-length line each), their run folders and a ps sampling log of their training."""
    diag, lines, rows = tmp_path / "diag", [], []
    for k, (key, value) in enumerate(scores.items()):
        arm = key.replace("_", "-")
        run = diag / arm
        (run / "checkpoints").mkdir(parents=True)
        (run / "checkpoints" / "step_000001000.pt").touch()
        lines += [f"{1000 + k} {10 * k + 1}:1:{100 * k}:{run} {10 * k + 2}:{10 * k + 1}:5:{run}",
                  f"{1600 + k} {10 * k + 1}:1:{700 + 100 * k}:{run} {10 * k + 2}:{10 * k + 1}:30:{run}"]
        rows += [{"arm": arm, "steps_scale": scale, "metrics": {"all": {"abs_rel": value}}} for scale in (0.5, 1)]
    (diag / "cpu.log").write_text("\n".join(sorted(lines)) + "\n")
    (tmp_path / "diag.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return {"V4L_DIAG_ROOT": str(diag), "V4L_DIAG_RESULTS": str(tmp_path / "diag.jsonl")}


def _fusion2(tmp_path: Path, scores: str, diag: dict[str, str], baseline: bool = True) -> tuple[int, list[str]]:
    """pair-1 (and the v3 baseline) in one session, then fusion-2 in the next; fusion-2's calls."""
    if baseline:
        assert _run(tmp_path, tmp_path / "s1", what="baseline", FAKE_SCORES=scores)[0] == 0
    assert _run(tmp_path, tmp_path / "s1", V4L_LEGS="pair-1", FAKE_SCORES=scores)[0] == 0
    return _run(tmp_path, tmp_path / "s2", V4L_RENDER_CORES="0", FAKE_SCORES=scores, V4L_LEGS="fusion-2", **diag)


def test_fusion_2_continues_the_winning_diagnosis_arm_when_it_beats_v3_fusion(tmp_path):
    # f-lowlr beats f-control by more than 2 %; f-fbn-lowlr is within 2 % of it and freezes BatchNorm: it wins
    diag = _diag(tmp_path, f_control=0.200, f_lowlr=0.195, f_fbn=0.30, f_fbn_lowlr=0.197)
    rc, calls = _fusion2(tmp_path, "fusionnet.safetensors=0.21", diag)
    assert rc == 0
    carry = tmp_path / "carry" / "f-fbn-lowlr.safetensors"
    export = next(c for c in calls if c.startswith("export-weights"))
    assert export.startswith(f"export-weights {tmp_path / 'diag' / 'f-fbn-lowlr'} --checkpoint last --fp16 --out {carry}")
    train = next(c for c in calls if c.startswith("train"))
    assert f"--init-from {carry}" in train and "--init-decoder" not in train and "--freeze-bn" in train
    assert "--stages everything " in train and "--everything-steps 4500" in train and "--lr 5e-5" in train
    assert "cell_finetune" not in train and "--data.synthetic-seed 2000" in train and "--batch-size 2" in train
    rows = [json.loads(line) for line in (tmp_path / "long.jsonl").read_text().splitlines()]
    assert rows[-1]["arm"] == "fusion-2" and "f-fbn-lowlr.safetensors; seeds from 2000" in rows[-1]["recipe"]
    arm = next(c for c in rows[-1]["chunks"] if c["role"] == "arm")  # the arm's CPU time counts for the leg
    assert (arm["cpu_s"], arm["wall_s"], arm["end_step"]) == (1030.0, 600.0, 1000)
    assert sorted(c["role"] for c in rows[-1]["chunks"]) == ["arm", "prerender", "train"]


def test_fusion_2_starts_from_pair_1_with_the_winners_recipe_when_it_does_not_beat_v3_fusion(tmp_path):
    # f-lowlr within 2 % of f-control, the frozen arms far behind: f-control wins, and loses to v3-fusion
    diag = _diag(tmp_path, f_control=0.215, f_lowlr=0.212, f_fbn=0.25, f_fbn_lowlr=0.24)
    rc, calls = _fusion2(tmp_path, "fusionnet.safetensors=0.21", diag)
    assert rc == 0 and not any(c.startswith("export-weights") and "diag" in c for c in calls)
    train = next(c for c in calls if c.startswith("train"))
    assert f"--init-from {tmp_path / 'carry' / 'pair-1.safetensors'}" in train and "--init-decoder" in train
    assert "--stages cell_decoder fpn_encoder everything " in train and "--everything-steps 2050" in train
    assert "--lr 2e-4" in train and "--freeze-bn" not in train and "--batch-size 4" in train  # BatchNorm sees 2+
    rows = [json.loads(line) for line in (tmp_path / "long.jsonl").read_text().splitlines()]
    assert all(c["role"] != "arm" for c in rows[-1]["chunks"]) and rows[-1]["recipe"].endswith("global batch 4")


def test_fusion_2_needs_the_records_it_is_resolved_from(tmp_path):
    diag = _diag(tmp_path, f_control=0.2, f_lowlr=0.19, f_fbn=0.2, f_fbn_lowlr=0.2)
    rc, calls = _fusion2(tmp_path, "", diag, baseline=False)  # v3-fusion was never scored
    assert rc == 2 and not any(c.startswith("train") for c in calls)
    full = [line for line in (tmp_path / "diag.jsonl").read_text().splitlines() if '"f-fbn"' not in line
            or '"steps_scale": 0.5' in line]
    (tmp_path / "diag.jsonl").write_text("\n".join(full) + "\n")
    assert _run(tmp_path, tmp_path / "s1", what="baseline")[0] == 0
    rc, calls = _run(tmp_path, tmp_path / "s2", V4L_LEGS="fusion-2", **diag)  # f-fbn: only a half-length record
    assert rc == 2 and not any(c.startswith("train") for c in calls)


def test_a_held_leg_runs_only_when_named(tmp_path):
    held = "pair-1 fusion-1 fusion-2 fusion-3"
    rc, calls = _run(tmp_path, tmp_path / "s1", V4L_HELD=held)
    assert rc == 0 and not any(c.startswith(("train", "prerender")) for c in calls)
    rc, calls = _run(tmp_path, tmp_path / "s1", V4L_HELD=held, V4L_LEGS="pair-1")
    assert rc == 0 and any(c.startswith("train pair") for c in calls)


def _fusion3(tmp_path: Path, fusion2: float) -> list[str]:
    """fusion-2 continues f-fbn-lowlr (abs-rel 0.197) and scores FUSION2; then fusion-3's calls."""
    diag = _diag(tmp_path, f_control=0.200, f_lowlr=0.195, f_fbn=0.30, f_fbn_lowlr=0.197)
    scores = f"fusionnet.safetensors=0.21 fusion-2.safetensors={fusion2}"
    assert _fusion2(tmp_path, scores, diag)[0] == 0
    rc, calls = _run(tmp_path, tmp_path / "s3", V4L_RENDER_CORES="0", FAKE_SCORES=scores, V4L_LEGS="fusion-2 fusion-3",
                     **diag)
    assert rc == 0
    trains = [c for c in calls if c.startswith("train")]
    assert len(trains) == 1 and "/fusion-3" in trains[0]  # fusion-2 is recorded
    assert all("--data.synthetic-seed 2200" in c for c in calls if c.startswith("prerender"))
    return trains[0].split()


def test_fusion_3_continues_fusion_2_when_rule_l1_carries_it(tmp_path):
    train = " ".join(_fusion3(tmp_path, 0.19))
    assert f"--init-from {tmp_path / 'carry' / 'fusion-2.safetensors'}" in train and "--freeze-bn" in train
    assert "--stages everything " in train and "--everything-steps 3000" in train and "--lr 5e-5" in train
    assert "--data.synthetic-seed 2200" in train


def test_fusion_3_goes_back_to_fusion_2s_start_when_fusion_2_lost(tmp_path):
    train = " ".join(_fusion3(tmp_path, 0.20))
    assert f"--init-from {tmp_path / 'carry' / 'f-fbn-lowlr.safetensors'}" in train
    assert "--everything-steps 3000" in train and "--freeze-bn" in train and "--lr 5e-5" in train
