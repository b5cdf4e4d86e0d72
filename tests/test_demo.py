"""The README's first command: ``videomvs demo`` on the embedded synthetic scene with the bundled weights."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from videomvs.weights import BUNDLED_DIR, bundled_weights, read_metadata


def test_bundled_weights_are_small_and_documented():
    for network in ("pair", "fusion"):
        path = bundled_weights(network)
        assert path is not None and path.parent == BUNDLED_DIR, f"no bundled {network} weights"
        assert path.stat().st_size <= 25 * 2**20
        meta = read_metadata(path)
        assert meta["network"] == network
        prov = meta["provenance"]
        assert prov["source"].startswith("trained with videomvs train") and prov["input_size"] == [160, 128]
        assert "note" in prov and "step" in prov


@pytest.mark.slow
def test_demo_writes_everything(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "videomvs.cli", "demo", "--out", str(out), "--cache-dir", str(tmp_path / "cache"),
         "--frames", "60", "--no-progress", "--threads", "2"],
        capture_output=True, text=True,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "fusionnet" in proc.stdout and "note:" in proc.stdout  # says which weights, with provenance
    for name in ["prediction/predictions.npz", "prediction/metrics.json", "strip.png", "video.mp4", "mesh/mesh.ply",
                 "mesh/mesh_preview.png", "mesh_gt/mesh.ply", "mesh_metrics.json", "recording.rrd", "mesh.rrd"]:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    metrics = json.loads((out / "prediction" / "metrics.json").read_text())
    assert metrics["n_frames"] >= 2 and 0 < metrics["mean"]["abs_rel"] < 10
    mesh = json.loads((out / "mesh_metrics.json").read_text())
    assert {"accuracy", "completeness", "chamfer", "precision", "recall", "fscore"} <= set(mesh)
    import cv2

    strip = cv2.imread(str(out / "strip.png"))
    assert strip is not None and strip.shape[1] > 4 * 100 and np.std(strip) > 10
    # the cached scene is reused on a second run
    again = subprocess.run(
        [sys.executable, "-m", "videomvs.cli", "demo", "--out", str(tmp_path / "demo2"), "--cache-dir",
         str(tmp_path / "cache"), "--frames", "60", "--no-progress", "--no-reconstruction", "--no-video",
         "--no-rerun", "--network", "pair"],
        capture_output=True, text=True,
    )
    assert again.returncode == 0, again.stderr[-2000:]
    assert "(cached)" in again.stdout
