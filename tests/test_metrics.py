"""Depth metrics on hand-computed arrays, and ``videomvs evaluate`` end to end."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from videomvs.cli import main as cli_main
from videomvs.metrics import METRIC_NAMES, depth_metrics, evaluate_predictions, format_table

VIDEOMVS = Path(sys.executable).with_name("videomvs")

# three valid pixels (gt 1, 2, 4 with pred 1.25, 2, 2); gt 0.4 is below 0.5 m and ignored
GT = np.array([[1.0, 2.0], [4.0, 0.4]], dtype=np.float32)
PRED = np.array([[1.25, 2.0], [2.0, 9.0]], dtype=np.float32)
EXPECTED = {
    "abs": (0.25 + 0 + 2) / 3,
    "abs_rel": (0.25 / 1 + 0 + 2 / 4) / 3,
    "abs_inv": (abs(1 - 1 / 1.25) + 0 + abs(1 / 4 - 1 / 2)) / 3,
    "sq_rel": (0.0625 / 1 + 0 + 4 / 4) / 3,
    "rmse": math.sqrt((0.0625 + 0 + 4) / 3),
    "delta1": 1 / 3,  # ratios 1.25, 1, 2: 1.25 is not < 1.25
    "delta2": 2 / 3,  # 1.25² = 1.5625
    "delta3": 2 / 3,  # 1.25³ = 1.953125 < 2
}


def test_metrics_by_hand():
    m = depth_metrics(PRED, GT)
    assert tuple(m) == METRIC_NAMES
    for name, value in EXPECTED.items():
        assert m[name] == pytest.approx(value, rel=1e-12), name
    assert EXPECTED["abs_inv"] == pytest.approx(0.15) and EXPECTED["rmse"] == pytest.approx(1.1636866, rel=1e-6)


def test_max_depth_and_invalid_ground_truth():
    m = depth_metrics(PRED, GT, max_depth=3.0)  # keeps gt 1 and 2 only
    assert m["abs"] == pytest.approx(0.125) and m["abs_rel"] == pytest.approx(0.125)
    assert m["rmse"] == pytest.approx(math.sqrt(0.0625 / 2))
    assert (m["delta1"], m["delta2"]) == (0.5, 1.0)
    gt = GT.copy()
    gt[1, 0] = np.nan  # NaN, inf and 0 are ignored like the 0.4 m pixel
    gt[1, 1] = np.inf
    assert depth_metrics(PRED, gt) == depth_metrics(PRED, GT, max_depth=3.0)
    m = depth_metrics(PRED, GT, min_depth=1.5)
    assert m["abs"] == pytest.approx(1.0)  # gt 2 and 4


def test_no_valid_pixel_gives_nan():
    m = depth_metrics(np.ones((2, 2)), np.array([[0.0, 0.3], [np.nan, 0.0]]))
    assert set(m) == set(METRIC_NAMES) and all(math.isnan(v) for v in m.values())


def test_prediction_is_upsampled_nearest():
    pred = np.array([[1.0, 2.0]], dtype=np.float32)  # 1×2 -> 2×4: [[1, 1, 2, 2], [1, 1, 2, 2]]
    assert depth_metrics(pred, np.array([[1.0, 1, 2, 2], [1, 1, 2, 2]]))["abs"] == 0.0
    assert depth_metrics(pred, np.ones((2, 4)))["abs"] == pytest.approx(0.5)


def test_invalid_prediction_is_an_error():
    with pytest.raises(ValueError, match="finite and positive"):
        depth_metrics(np.array([[0.0, 1.0]]), np.array([[1.0, 1.0]]))
    with pytest.raises(ValueError):
        depth_metrics(np.ones((2, 2, 1)), np.ones((2, 2)))


def test_evaluate_predictions_mean_skips_empty_frames():
    empty_gt = np.zeros((2, 2), np.float32)
    result = evaluate_predictions([PRED, PRED, PRED], [GT, empty_gt, np.where(GT > 3, 0, GT)], names=["a", "b", "c"])
    assert result["n_frames"] == 3 and result["n_scored"] == 2
    assert [f["name"] for f in result["per_frame"]] == ["a", "b", "c"]
    assert all(math.isnan(result["per_frame"][1][k]) for k in METRIC_NAMES)
    assert result["mean"]["abs"] == pytest.approx((0.75 + 0.125) / 2)
    assert result["mean"]["delta1"] == pytest.approx((1 / 3 + 1 / 2) / 2)
    none = evaluate_predictions([PRED], [empty_gt])
    assert none["n_scored"] == 0 and all(math.isnan(v) for v in none["mean"].values())
    with pytest.raises(ValueError):
        evaluate_predictions([PRED], [GT, GT])


def test_format_table_is_aligned():
    table = format_table(depth_metrics(PRED, GT))
    header, values = table.splitlines()
    assert header.split() == list(METRIC_NAMES)
    assert values.split()[0] == "0.7500" and values.split()[5] == "0.3333"
    assert len(header) == len(values)
    for name in METRIC_NAMES:  # each value ends in the column of its name
        end = header.index(name) + len(name)
        assert values[end - 1] != " " and (end == len(values) or values[end] == " ")
    assert "nan" in format_table({name: math.nan for name in METRIC_NAMES})


# ---------------------------------------------------------------------------------------------------------------
# videomvs evaluate


def _write_predictions(directory: Path, names, depth) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    p = len(names)
    np.savez(
        directory / "predictions.npz",
        names=np.array(names),
        depth=np.asarray(depth, dtype=np.float32),
        K=np.eye(3, dtype=np.float32),
        world_T_cam=np.tile(np.eye(4, dtype=np.float32), (p, 1, 1)),
    )


def test_evaluate_command_end_to_end(scene_factory, tmp_path, capsys):
    scene = scene_factory(n=4, depth_mm=2000)  # 16×12 ground truth, 2 m everywhere
    run_dir = tmp_path / "run"
    depth = np.full((2, 6, 8), 2.5, np.float32)  # half resolution, 2.5 m
    depth[1, :3] = 2.0  # frame 2: top half exact (upsampled nearest: rows 0..5 of 12)
    _write_predictions(run_dir, ["00001.png", "00003.png"], depth)
    assert cli_main(["evaluate", str(run_dir), str(scene)]) == 0
    out = capsys.readouterr().out
    assert "abs_rel" in out and "2 of 2 frames scored" in out
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert set(metrics) >= {"mean", "per_frame", "n_frames"} and metrics["n_frames"] == 2
    assert list(metrics["mean"]) == list(METRIC_NAMES)
    first, second = metrics["per_frame"]
    assert first["name"] == "00001.png" and second["name"] == "00003.png"
    assert first["abs"] == pytest.approx(0.5) and first["abs_rel"] == pytest.approx(0.25)
    assert (first["delta1"], first["delta2"]) == (0.0, 1.0)  # ratio 1.25 exactly
    assert second["abs"] == pytest.approx(0.25) and second["delta1"] == pytest.approx(0.5)
    assert metrics["mean"]["abs"] == pytest.approx(0.375)
    # --max-depth below the ground truth: nothing is scored, the JSON holds nulls
    assert cli_main(["evaluate", str(run_dir), str(scene), "--max-depth", "1.5"]) == 0
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["mean"]["abs"] is None and metrics["per_frame"][0]["rmse"] is None and metrics["n_scored"] == 0


def test_evaluate_command_errors(scene_factory, tmp_path, capsys):
    scene = scene_factory("scene", n=3)
    no_depth = scene_factory("nodepth", n=3, depth=False)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    # missing predictions.npz (as a subprocess: no traceback, exit 2)
    proc = subprocess.run([str(VIDEOMVS), "evaluate", str(run_dir), str(scene)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "predictions.npz" in proc.stderr and "does not exist" in proc.stderr
    _write_predictions(run_dir, ["00000.png", "00009.png"], np.ones((2, 6, 8)))
    assert cli_main(["evaluate", str(run_dir), str(scene)]) == 2
    assert "00009.png" in capsys.readouterr().err
    _write_predictions(run_dir, ["00000.png"], np.ones((1, 6, 8)))
    assert cli_main(["evaluate", str(run_dir), str(no_depth)]) == 2
    assert "depth" in capsys.readouterr().err
    (run_dir / "predictions.npz").write_bytes(b"garbage")
    assert cli_main(["evaluate", str(run_dir), str(scene)]) == 2
    assert "not a readable .npz" in capsys.readouterr().err
    np.savez(run_dir / "predictions.npz", names=np.array(["00000.png"]))
    assert cli_main(["evaluate", str(run_dir), str(scene)]) == 2
    assert "missing array(s) depth" in capsys.readouterr().err
    assert not (run_dir / "metrics.json").exists()
