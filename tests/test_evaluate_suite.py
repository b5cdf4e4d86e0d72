"""``videomvs evaluate-suite``: discovery, keyframe selections, caching, and tables equal to directly computed metrics.

The suite root holds the real HoloLens scene (``ROOT/hololens-dataset/000`` → ``shared/data/hololens-000``, whose
official index files live in the scene's own ``indices/``) and two synthetic scenes (``ROOT/synthetic/s1``, ``s2``,
with index files in ``ROOT/indices/``). Networks are tiny and randomly initialised with a fixed seed: the numbers say
nothing about accuracy, but every table value is recomputed here independently of the suite.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from videomvs.cli import main
from videomvs.data.scene import load_scene
from videomvs.keyframes import keyframe_lines
from videomvs.metrics import METRIC_NAMES, depth_metrics
from videomvs.suite import (
    SceneRef,
    Setting,
    SuiteError,
    discover_scenes,
    every_k_lines,
    find_index_file,
)
from videomvs.errors import ConfigError, SceneError

MAX_FRAMES = 25
SIZE = (128, 96)
BASE = ["--max-frames", str(MAX_FRAMES), "--size", f"{SIZE[0]}x{SIZE[1]}", "--no-progress", "--threads", "1"]
# float32 pinned: --dtype auto picks bfloat16 on CPUs with native bf16, and the cache keys below assume float32.
COMMON = [*BASE, "--dtype", "float32"]


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: much faster than two on the shared 2-core machines; restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _weights(path: Path, network: str, seed: int) -> Path:
    from videomvs.models import build_network
    from videomvs.weights import save_weights

    torch.manual_seed(seed)
    return save_weights(build_network(network, hyper_channels=4, n_planes=8), path,
                        provenance={"source": f"random test weights, seed {seed}"})


@pytest.fixture(scope="module")
def suite(tmp_path_factory, hololens_dir):
    from videomvs.synthetic import SyntheticConfig, write_scene

    base = tmp_path_factory.mktemp("suite")
    root = base / "root"
    (root / "hololens-dataset").mkdir(parents=True)
    os.symlink(hololens_dir, root / "hololens-dataset" / "000")
    for seed, name in ((1, "s1"), (2, "s2")):
        write_scene(SyntheticConfig(seed=seed, n_frames=24, width=128, height=96, texture_size=64, min_speed=1.0,
                                    max_speed=2.0), root / "synthetic" / name, progress=False)
    (root / "indices").mkdir()
    for name in ("s1", "s2"):
        lines = keyframe_lines(load_scene(root / "synthetic" / name), 2)
        (root / "indices" / f"keyframe+synthetic+{name}+nmeas+2").write_text("\n".join(lines) + "\n")
    return {
        "base": base,
        "root": root,
        "fusion": _weights(base / "fusion.safetensors", "fusion", 0),
        "fusion_b": _weights(base / "fusion_b.safetensors", "fusion", 1),
    }


def _run(args, capsys) -> tuple[int, str, str]:
    status = main(["evaluate-suite", *[str(a) for a in args]])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _cache(out: Path, dataset: str, scene: str, label: str) -> dict[str, np.ndarray]:
    (path,) = sorted((out / "cache" / dataset / scene).glob(f"{label}-*.npz"))
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="module")
def main_run(suite):
    """online and every-10, 1 and 2 measurement frames, over all three scenes."""
    out = suite["base"] / "out"
    status = main(["evaluate-suite", str(suite["root"]), "--weights", str(suite["fusion"]), "--out", str(out),
                   "--keyframes", "online", "every-10", "--measurement-frames", "1", "2", *COMMON])
    assert status == 0
    return out


# ----------------------------------------------------------------------------------------------------------------
def _direct_frames(scene_dir: Path, weights: Path, n_measurement: int) -> list[dict]:
    """Per-keyframe metrics computed here, without the suite: online predictor + depth_metrics."""
    from videomvs.online import OnlineDepthPredictor, predict_scene
    from videomvs.weights import load_weights

    scene = load_scene(scene_dir, max_frames=MAX_FRAMES)
    predictor = OnlineDepthPredictor(load_weights(weights), scene.K, scene.image_size, network_size=SIZE,
                                     n_measurement=n_measurement, dtype="float32")
    import cv2

    # the official protocol: ground truth nearest-resized to the network resolution
    return [{"index": p.index,
             **depth_metrics(p.depth_hw, cv2.resize(scene.depth(p.index), SIZE, interpolation=cv2.INTER_NEAREST))}
            for p in predict_scene(predictor, scene, max_frames=MAX_FRAMES, progress=False)]


def test_table1_equals_metrics_computed_directly(suite, main_run):
    root = suite["root"]
    frames = {
        "hololens-dataset": {"000": _direct_frames(root / "hololens-dataset" / "000", suite["fusion"], 2)},
        "synthetic": {s: _direct_frames(root / "synthetic" / s, suite["fusion"], 2) for s in ("s1", "s2")},
    }
    table = {row["metric"]: row for row in _read_csv(main_run / "online-nmeas2" / "table1.csv")}
    assert list(table) == [*METRIC_NAMES, "n_keyframes"]
    assert list(table["abs"]) == ["metric", "hololens-dataset", "synthetic", "all"]
    everything = [f for per_scene in frames.values() for fs in per_scene.values() for f in fs]
    for dataset, per_scene in [*frames.items(), ("all", None)]:
        pool = everything if per_scene is None else [f for fs in per_scene.values() for f in fs]
        assert int(table["n_keyframes"][dataset]) == len(pool) > 0
        for m in METRIC_NAMES:
            expected = float(np.mean([f[m] for f in pool]))  # every keyframe has valid ground truth here
            assert float(table[m][dataset]) == pytest.approx(expected, rel=1e-6, abs=1e-9), (dataset, m)
    # pooled over keyframes, not the mean of the scene means (the two synthetic scenes differ in length)
    s1, s2 = frames["synthetic"]["s1"], frames["synthetic"]["s2"]
    assert len(s1) != len(s2)
    mean_of_means = (np.mean([f["abs_rel"] for f in s1]) + np.mean([f["abs_rel"] for f in s2])) / 2
    assert abs(float(table["abs_rel"]["synthetic"]) - mean_of_means) > 1e-4
    # the markdown shows the same numbers to 4 decimals
    md = (main_run / "online-nmeas2" / "table1.md").read_text()
    assert "| metric | hololens-dataset | synthetic | all |" in md
    assert f"| abs_rel | {float(table['abs_rel']['hololens-dataset']):.4f} |" in md
    # the per-scene and per-keyframe tables
    scenes = {(r["dataset"], r["scene"]): r for r in _read_csv(main_run / "online-nmeas2" / "scenes.csv")}
    assert set(scenes) == {("hololens-dataset", "000"), ("synthetic", "s1"), ("synthetic", "s2")}
    for (dataset, scene), row in scenes.items():
        fs = frames[dataset][scene]
        assert int(row["n_keyframes"]) == int(row["n_scored"]) == len(fs)
        assert float(row["rmse"]) == pytest.approx(np.mean([f["rmse"] for f in fs]), rel=1e-6)
    per_frame = [r for r in _read_csv(main_run / "online-nmeas2" / "frames.csv") if r["scene"] == "000"]
    assert [int(r["frame_index"]) for r in per_frame] == [f["index"] for f in frames["hololens-dataset"]["000"]]


def test_online_measurement_frames_follow_the_official_buffer(suite, main_run, hololens_dir):
    official = (hololens_dir / "indices" / "keyframe+hololens-dataset+000+nmeas+2").read_text().split("\n")
    scene = load_scene(hololens_dir, check_files=False)
    for n in (1, 2):
        cached = _cache(main_run, "hololens-dataset", "000", f"online-nmeas{n}")
        assert cached["measurement_index"].shape[1] == n
        names = [str(x) for x in cached["names"]]
        assert names == [line.split()[0] for line in official[: len(names)]]
        if n == 2:
            for row, line in zip(cached["measurement_index"], official):
                assert [scene.names[j] for j in row if j >= 0] == line.split()[1:]
        assert cached["depth"].shape[1:] == (SIZE[1], SIZE[0])


def test_every_10_setting(main_run):
    for n in (1, 2):
        for dataset, scene in (("hololens-dataset", "000"), ("synthetic", "s1"), ("synthetic", "s2")):
            cached = _cache(main_run, dataset, scene, f"every-10-nmeas{n}")
            np.testing.assert_array_equal(cached["frame_index"], [10, 20])
            expected = [[0], [10]] if n == 1 else [[0, -1], [0, 10]]
            np.testing.assert_array_equal(cached["measurement_index"], expected)


def test_study_table_and_plots(main_run):
    rows = _read_csv(main_run / "study.csv")
    assert [(r["setting"], r["dataset"]) for r in rows] == [
        (s, d) for s in ("online-nmeas1", "online-nmeas2", "every-10-nmeas1", "every-10-nmeas2")
        for d in ("hololens-dataset", "synthetic", "all")
    ]
    for row in rows:
        table = {r["metric"]: r for r in _read_csv(main_run / row["setting"] / "table1.csv")}
        for m in METRIC_NAMES:
            assert float(row[m]) == float(table[m][row["dataset"]])
    md = (main_run / "study.md").read_text()
    assert md.count("| every-10-nmeas") == 2 and md.count("| online-nmeas") == 2
    import cv2

    for label in ("online-nmeas1", "every-10-nmeas2"):
        image = cv2.imread(str(main_run / label / "abs_rel.png"))
        assert image is not None and image.shape[0] > 200 and image.shape[1] > 400
        assert image.std() > 5  # not a blank canvas


def test_rerun_reuses_cached_predictions(suite, main_run, capsys, tmp_path):
    import shutil

    out = shutil.copytree(main_run, tmp_path / "out")  # leave the module's run alone for the other tests
    args = [suite["root"], "--weights", suite["fusion"], "--out", out, "--keyframes", "online", "every-10",
            "--measurement-frames", "1", "2", *COMMON]
    caches = sorted((out / "cache").rglob("*.npz"))
    assert len(caches) == 12
    stamps = [p.stat().st_mtime_ns for p in caches]
    table = (out / "online-nmeas2" / "table1.csv").read_text()
    status, stdout, _ = _run(args, capsys)
    assert status == 0
    assert "0 scene run(s) predicted, 12 read from the cache" in stdout
    assert [p.stat().st_mtime_ns for p in caches] == stamps
    assert (out / "online-nmeas2" / "table1.csv").read_text() == table
    # --score-at full: the cached predictions upsampled to the ground truth's resolution
    status, stdout, _ = _run([*args, "--score-at", "full"], capsys)
    assert status == 0 and "0 scene run(s) predicted, 12 read from the cache" in stdout
    cached = _cache(out, "synthetic", "s1", "online-nmeas2")
    scene = load_scene(suite["root"] / "synthetic" / "s1")
    full = [depth_metrics(d, scene.depth(int(i))) for d, i in zip(cached["depth"], cached["frame_index"])]
    (row,) = [r for r in _read_csv(out / "online-nmeas2" / "scenes.csv") if r["scene"] == "s1"]
    for m in METRIC_NAMES:
        assert float(row[m]) == pytest.approx(np.mean([f[m] for f in full]), rel=1e-9)
    assert (out / "online-nmeas2" / "table1.csv").read_text() != table
    status, stdout, _ = _run(args, capsys)
    assert status == 0 and (out / "online-nmeas2" / "table1.csv").read_text() == table
    # a damaged cache file is predicted again, never trusted
    (damaged,) = (out / "cache" / "synthetic" / "s2").glob("every-10-nmeas1-*.npz")
    damaged.write_bytes(b"not an npz")
    status, stdout, _ = _run(args, capsys)
    assert status == 0 and "1 scene run(s) predicted, 11 read from the cache" in stdout
    assert (out / "online-nmeas2" / "table1.csv").read_text() == table
    # other weights: a different cache key, so new predictions beside the old ones
    status, stdout, _ = _run([suite["root"], "--weights", suite["fusion_b"], "--out", out, "--datasets",
                           "synthetic", "--keyframes", "every-10", *COMMON], capsys)
    assert status == 0 and "2 scene run(s) predicted, 0 read from the cache" in stdout
    assert len(list((out / "cache").rglob("*.npz"))) == 14
    assert "hololens-dataset" not in (out / "every-10-nmeas2" / "table1.csv").read_text()


def test_indices_mode_matches_online(suite, main_run, capsys):
    out = suite["base"] / "out-indices"
    status, text, err = _run([suite["root"], "--weights", suite["fusion"], "--out", out, "--keyframes", "indices",
                              *COMMON], capsys)
    assert status == 0, err
    import json

    info = json.loads((out / "suite.json").read_text())
    sources = {s["scene"]: s["index_files"]["indices-nmeas2"] for s in info["scenes"]}
    hololens_index = suite["root"] / "hololens-dataset" / "000" / "indices" / "keyframe+hololens-dataset+000+nmeas+2"
    assert Path(sources["000"]) == hololens_index  # the scene's own indices/ (no ROOT/indices file for it)
    assert Path(sources["s1"]) == suite["root"] / "indices" / "keyframe+synthetic+s1+nmeas+2"
    # the index files hold the online buffer's choices, so the metrics are those of the online run
    online = _read_csv(main_run / "online-nmeas2" / "frames.csv")
    indices = _read_csv(out / "indices-nmeas2" / "frames.csv")
    assert [(r["scene"], r["name"]) for r in indices] == [(r["scene"], r["name"]) for r in online]
    for a, b in zip(indices, online):
        for m in METRIC_NAMES:
            assert float(a[m]) == pytest.approx(float(b[m]), rel=1e-5, abs=1e-6)


# ----------------------------------------------------------------------------------------------------------------
def test_every_k_lines_hand_worked():
    names = [f"f{i:02d}" for i in range(40)]
    moving = np.tile(np.eye(4), (40, 1, 1))
    assert every_k_lines(moving[:25], names[:25], 10, 2) == ["f10 f00", "f20 f00 f10"]
    assert every_k_lines(moving[:25], names[:25], 10, 1) == ["f10 f00", "f20 f10"]
    assert every_k_lines(moving, names, 20, 3) == ["f20 f00"]
    # a frame without a pose moves the walk one frame on
    gap = moving.copy()
    gap[10:13] = np.nan
    assert every_k_lines(gap[:25], names[:25], 10, 2) == ["f13 f00", "f23 f00 f13"]
    # more than lost_after frames without a pose: the buffer restarts
    lost = moving.copy()
    lost[10:15] = np.inf
    assert every_k_lines(lost, names, 10, 2, lost_after=2) == ["TRACKING LOST", "f25 f15", "f35 f15 f25"]
    with pytest.raises(ValueError):
        every_k_lines(moving, names[:3], 10, 2)


def test_discovery_and_index_file_rules(tmp_path, scene_factory):
    root = tmp_path / "root"
    a = scene_factory("root/ds_b/x")
    scene_factory("root/ds_a/y")
    (root / "ds_a" / "notes").mkdir()  # not a scene
    (root / "empty").mkdir()  # no scenes: not a dataset
    (root / "indices").mkdir()
    refs = discover_scenes(root)
    assert [r.label for r in refs] == ["ds_a/y", "ds_b/x"]
    assert [r.label for r in discover_scenes(root, ["ds_b", "ds_a"])] == ["ds_b/x", "ds_a/y"]
    assert discover_scenes(root, exclude=[root / "ds_a"])[0].label == "ds_b/x"
    with pytest.raises(SuiteError, match="no scenes for dataset.*nope.*ds_a, ds_b"):
        discover_scenes(root, ["nope"])
    with pytest.raises(SuiteError, match="looks like a dataset folder"):
        discover_scenes(root / "ds_a")
    with pytest.raises(SuiteError, match="is a scene folder"):
        discover_scenes(a)
    with pytest.raises(SuiteError, match="does not exist"):
        discover_scenes(tmp_path / "missing")
    ref = SceneRef("ds_b", "x", a)
    with pytest.raises(SceneError, match=r"indices/keyframe\+ds_b\+x\+nmeas\+2"):
        find_index_file(root, ref, 2)
    (a / "indices").mkdir()
    (a / "indices" / "keyframe+other+x+nmeas+2").write_text("")
    assert find_index_file(root, ref, 2) == a / "indices" / "keyframe+other+x+nmeas+2"
    (a / "indices" / "keyframe+third+x+nmeas+2").write_text("")
    with pytest.raises(SceneError, match="2 index files match"):
        find_index_file(root, ref, 2)
    (root / "indices" / "keyframe+ds_b+x+nmeas+2").write_text("")
    assert find_index_file(root, ref, 2) == root / "indices" / "keyframe+ds_b+x+nmeas+2"
    assert Setting("every-20", 1).every == 20 and Setting("every-20", 1).label == "every-20-nmeas1"
    with pytest.raises(ConfigError):
        Setting("every-x", 2)
    with pytest.raises(ConfigError):
        Setting("online", 0)


def test_bad_input_is_reported_before_writing(suite, tmp_path, capsys, scene_factory):
    out = tmp_path / "out"
    weights = suite["fusion"]
    # a scene of the suite without an index file
    root = tmp_path / "root"
    (root / "synthetic").mkdir(parents=True)
    os.symlink(suite["root"] / "synthetic" / "s1", root / "synthetic" / "s1")
    status, _, err = _run([root, "--weights", weights, "--out", out, "--keyframes", "indices", *COMMON], capsys)
    assert status == 2 and "synthetic/s1: no keyframe index file" in err
    assert "keyframe+synthetic+s1+nmeas+2" in err and "Traceback" not in err
    # a scene without ground truth
    scene_factory("root/nodepth/z", depth=False)
    status, _, err = _run([root, "--weights", weights, "--out", out, *COMMON], capsys)
    assert status == 2 and "depth" in err and "nodepth" in err
    # a missing dataset, a wrong root, a bad option
    status, _, err = _run([suite["root"], "--weights", weights, "--out", out, "--datasets", "scannet", *COMMON],
                          capsys)
    assert status == 2 and "scannet" in err and "hololens-dataset, synthetic" in err
    status, _, err = _run([suite["root"] / "synthetic", "--weights", weights, "--out", out, *COMMON], capsys)
    assert status == 2 and "dataset folder" in err
    status, _, err = _run([suite["root"], "--weights", weights, "--out", out, "--measurement-frames", "0", *COMMON],
                          capsys)
    assert status == 2 and "--measurement-frames" in err
    status, _, err = _run([suite["root"], "--weights", weights, "--out", out, "--crop", "--score-at", "full",
                           *COMMON], capsys)
    assert status == 2 and "--crop" in err
    status, _, err = _run([suite["root"], "--weights", tmp_path / "none.safetensors", "--out", out, *COMMON], capsys)
    assert status == 2 and "none.safetensors" in err
    assert not out.exists()


def test_bfloat16_predictions_get_their_own_cache_and_close_tables(suite, main_run, capsys, tmp_path):
    import shutil

    out = shutil.copytree(main_run, tmp_path / "out-bf16")
    args = [suite["root"], "--weights", suite["fusion"], "--out", out, "--datasets", "synthetic",
            "--keyframes", "every-10", *BASE]
    reference = {r["scene"]: r for r in _read_csv(out / "every-10-nmeas2" / "scenes.csv")}
    status, stdout, _ = _run([*args, "--dtype", "bfloat16"], capsys)
    assert status == 0 and "2 scene run(s) predicted, 0 read from the cache" in stdout  # a new cache key
    for row in _read_csv(out / "every-10-nmeas2" / "scenes.csv"):
        if row["scene"] in ("s1", "s2"):
            assert float(row["abs_rel"]) == pytest.approx(float(reference[row["scene"]]["abs_rel"]), rel=0.05)
