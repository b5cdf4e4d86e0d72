"""Outputs that are never corrupted (issue 15): ``videomvs.outputs`` and its use in predict, fuse, video, convert.

Each test names the defect it guards. Networks are tiny and randomly initialised (seed 0), scenes are 40×32;
commands run in-process through :func:`videomvs.cli.main` (exit status 2 = a clear user error).
"""

from __future__ import annotations

import errno
import hashlib
import os
import signal
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import translation_poses
from videomvs.cli import main

W, H = 40, 32


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread (``--threads 1`` sets it for the whole process); restored afterwards."""
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def _weights(path: Path, nan: bool = False) -> Path:
    from videomvs.models import build_network
    from videomvs.weights import save_weights

    torch.manual_seed(0)
    model = build_network("pair", hyper_channels=4, n_planes=8)
    if nan:
        with torch.no_grad():
            next(iter(model.parameters())).fill_(float("nan"))
    return save_weights(model, path, provenance={"source": "random test weights"})


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    return _weights(tmp_path_factory.mktemp("weights") / "pair.safetensors")


def predict_args(scene: Path, out: Path, weights: Path, *extra) -> list[str]:
    return ["predict", str(scene), "--out", str(out), "--weights", str(weights), "--size", "64x64",
            "--no-progress", "--threads", "1", *map(str, extra)]


def tree_digest(folder: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``folder`` (hidden ones included)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def leftovers(folder: Path) -> list[str]:
    """Hidden temporaries and lock files directly in ``folder``."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") and ("tmp" in p.name or
                                                                                 p.name.endswith(".lock")))


def stems(folder: Path) -> list[str]:
    return sorted(p.stem for p in folder.glob("*.png"))


# ----------------------------------------------------------------------------------------------------------------
# 1. an --out that is (or overlaps) the scene is refused before anything is loaded
def test_predict_refuses_an_out_that_overlaps_the_scene(scene_factory, weights, tmp_path, capsys):
    scene = scene_factory(n=6, width=W, height=H)
    before = tree_digest(scene)
    cases = {scene: "is the scene folder itself", scene / "depth": "lies in the scene's depth/",
             scene / "images" / "x": "lies in the scene's images/", tmp_path: "contains the scene folder",
             scene / ".." / "scene": "is the scene folder itself"}
    for out, message in cases.items():
        capsys.readouterr()
        assert main(predict_args(scene, out, weights)) == 2, out
        captured = capsys.readouterr()
        assert message in captured.err and "weights:" not in captured.out, out  # before the model is loaded
    assert tree_digest(scene) == before  # the ground truth is intact
    assert leftovers(tmp_path) == [] and leftovers(scene) == []
    # inside the scene but outside images/ and depth/ is fine
    assert main(predict_args(scene, scene / "predictions", weights)) == 0
    assert {k: v for k, v in tree_digest(scene).items() if not k.startswith("predictions/")} == before


def test_fuse_video_and_convert_refuse_their_inputs(scene_factory, weights, tmp_path, capsys):
    scene = scene_factory(n=6, width=W, height=H)
    pred = tmp_path / "pred"
    assert main(predict_args(scene, pred, weights)) == 0
    before = tree_digest(scene)
    capsys.readouterr()
    fuse = ["fuse", "-", str(scene), "--ground-truth", "--voxel", "0.1", "--max-depth", "5"]
    assert main(fuse + ["--out", str(scene)]) == 2
    assert "is the scene folder itself" in capsys.readouterr().err
    assert main(fuse + ["--out", str(scene / "depth" / "mesh")]) == 2
    assert "depth/" in capsys.readouterr().err
    assert main(["video", str(pred), str(scene), "--out", str(scene / "images" / "v.mp4")]) == 2
    assert "lies in the scene's images/" in capsys.readouterr().err
    assert tree_digest(scene) == before
    # convert into its own source, or a folder that contains it
    src = tmp_path / "capture"
    (src / "sparse" / "0").mkdir(parents=True)
    for out in (src, tmp_path):
        assert main(["convert", "colmap", str(src), "--out", str(out)]) == 2
        assert "the input" in capsys.readouterr().err
    assert main(["convert", "colmap", str(src), "--out", str(tmp_path / "x"), "--images-dir",
                 str(tmp_path / "x" / "im")]) == 2
    assert "contains the input" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------------------------
# 2. no keyframe: a clear error, nothing written
@pytest.mark.parametrize("case", ["one-frame", "static", "nan-poses", "index-all-lost"])
def test_zero_keyframes_is_a_clear_error(case, scene_factory, weights, tmp_path, capsys):
    extra: list = []
    if case == "one-frame":
        scene = scene_factory(n=1, width=W, height=H)
    elif case == "static":
        scene = scene_factory(n=6, width=W, height=H, poses=np.tile(np.eye(4), (6, 1, 1)))
    elif case == "nan-poses":
        scene = scene_factory(n=6, width=W, height=H, poses=np.full((6, 4, 4), np.nan))
    else:
        scene = scene_factory(n=6, width=W, height=H)
        (tmp_path / "index.txt").write_text("TRACKING LOST\nTRACKING LOST\n")
        extra = ["--keyframes", tmp_path / "index.txt"]
    out = tmp_path / "out"
    assert main(predict_args(scene, out, weights, *extra)) == 2
    err = capsys.readouterr().err
    assert "no keyframe was predicted" in err and "Nothing was written" in err
    assert not out.exists() and leftovers(tmp_path) == []


# ----------------------------------------------------------------------------------------------------------------
# 3. a run replaces its outputs as a whole; a folder it did not write needs --overwrite
def test_a_shorter_run_leaves_no_stale_outputs(scene_factory, weights, tmp_path):
    scene = scene_factory(n=8, width=W, height=H)
    out = tmp_path / "out"
    assert main(predict_args(scene, out, weights)) == 0
    assert len(stems(out / "depth")) == 7
    (out / "notes.txt").write_text("mine\n")  # not an output of predict: kept
    (out / "mesh").mkdir()
    (out / "mesh" / "mesh.ply").write_text("fuse's\n")
    assert main(predict_args(scene, out, weights, "--max-frames", 3)) == 0
    with np.load(out / "predictions.npz") as data:
        names = sorted(Path(str(n)).stem for n in data["names"])
        assert data["depth"].shape[0] == len(names) == 2
    assert stems(out / "depth") == names and stems(out / "preview") == names
    assert (out / "notes.txt").read_text() == "mine\n" and (out / "mesh" / "mesh.ply").is_file()
    assert len((out / "keyframes.txt").read_text().splitlines()) == 2
    # a run on a scene without ground truth removes the old metrics.json
    bare = scene_factory("bare", n=8, width=W, height=H, depth=False)
    assert main(predict_args(bare, out, weights)) == 0
    assert not (out / "metrics.json").exists() and (out / "notes.txt").is_file()
    assert leftovers(tmp_path) == [] and not [p for p in out.iterdir() if "tmp" in p.name]


def test_a_foreign_folder_needs_overwrite(scene_factory, weights, tmp_path, capsys):
    scene = scene_factory(n=6, width=W, height=H)
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious\n")
    assert main(predict_args(scene, out, weights)) == 2
    assert "did not write" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]
    assert main(predict_args(scene, out, weights, "--overwrite")) == 0
    assert (out / "thesis.tex").read_text() == "precious\n" and (out / "predictions.npz").is_file()
    assert (out / ".videomvs-predict.json").is_file()
    assert main(predict_args(scene, out, weights)) == 0  # now it is predict's folder
    # an empty folder is fine without --overwrite
    (tmp_path / "empty").mkdir()
    assert main(predict_args(scene, tmp_path / "empty", weights)) == 0


def test_fuse_replaces_progressive_meshes(scene_factory, tmp_path):
    scene = scene_factory(n=4, width=W, height=H)
    out = tmp_path / "mesh"
    fuse = ["fuse", "-", str(scene), "--out", str(out), "--ground-truth", "--voxel", "0.1", "--max-depth", "5"]
    assert main(fuse + ["--progressive", "1"]) == 0
    assert len(list((out / "progressive").glob("*.ply"))) == 4
    assert main(fuse + ["--max-frames", "2", "--rerun", str(out / "fuse.rrd")]) == 0
    assert not (out / "progressive").exists() and (out / "fuse.rrd").is_file()
    assert main(fuse + ["--max-frames", "2", "--no-preview"]) == 0
    assert not (out / "fuse.rrd").exists() and not (out / "mesh_preview.png").exists()  # the old run's files
    assert leftovers(tmp_path) == []


# ----------------------------------------------------------------------------------------------------------------
# 4. one run at a time per output; 10. stale temporaries of killed runs are removed
HOLD_LOCK = textwrap.dedent("""
    import fcntl, os, sys, time
    fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)  # the lock file .OUT.lock beside --out
    fcntl.flock(fd, fcntl.LOCK_EX)
    os.write(fd, f"{os.getpid()}\\n".encode())
    print("locked", flush=True)
    time.sleep(60)
""")


def test_a_second_run_into_the_same_out_fails_at_once(scene_factory, weights, tmp_path, capsys):
    scene = scene_factory(n=6, width=W, height=H)
    out = tmp_path / "out"
    stale = tmp_path / ".out.predict-tmp-abcd1234"  # looks stale, but a live run holds the lock
    stale.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(tmp_path / ".out.lock")], stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert main(predict_args(scene, out, weights)) == 2
        err = capsys.readouterr().err
        assert "being written by another videomvs run" in err and f"process {holder.pid}" in err
        assert main(["fuse", "-", str(scene), "--out", str(out), "--ground-truth"]) == 2  # any command
        assert "another videomvs run" in capsys.readouterr().err
        assert not out.exists() and stale.is_dir()
    finally:
        holder.kill()
        holder.wait()
    assert main(predict_args(scene, out, weights)) == 0  # the lock is free: the stale temporary goes too
    assert leftovers(tmp_path) == []


def test_convert_takes_the_lock(tmp_path, capsys):
    import fcntl

    src = tmp_path / "capture"
    src.mkdir()
    with open(tmp_path / ".scene.lock", "w") as fh:  # another process's lock (flock is per open file)
        fcntl.flock(fh, fcntl.LOCK_EX)
        assert main(["convert", "colmap", str(src), "--out", str(tmp_path / "scene")]) == 2
        assert "another videomvs run" in capsys.readouterr().err


def test_stale_temporaries_of_the_same_command_are_removed(scene_factory, weights, tmp_path):
    scene = scene_factory(n=6, width=W, height=H)
    ours = [tmp_path / ".out.predict-tmp-k1ll3d00", tmp_path / ".out.predict-tmp-k1ll3d01"]
    others = [tmp_path / ".out.fuse-tmp-k1ll3d00", tmp_path / ".other.predict-tmp-k1ll3d00"]
    for p in ours + others:
        (p / "depth").mkdir(parents=True)
        (p / "depth" / "00001.png").write_bytes(b"junk")
    (tmp_path / ".out.lock").write_text("12345\n")  # left by a killed run: flock is free
    assert main(predict_args(scene, tmp_path / "out", weights)) == 0
    assert not any(p.exists() for p in ours) and all(p.is_dir() for p in others)
    assert not (tmp_path / ".out.lock").exists()


KILLABLE = textwrap.dedent("""
    import sys, time
    import videomvs.io_utils
    write = videomvs.io_utils.write_png_atomic
    calls = []
    def slow(path, image):  # the depth and preview PNGs of two keyframes, then wait to be killed
        write(path, image)
        calls.append(path)
        if len(calls) == 4:
            print("ready", flush=True)
            time.sleep(60)
    videomvs.io_utils.write_png_atomic = slow
    from videomvs.cli import main
    sys.exit(main(sys.argv[1:]))
""")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killed_and_terminated_runs(sig, scene_factory, weights, tmp_path):
    scene = scene_factory(n=6, width=W, height=H)
    out = tmp_path / "out"
    assert main(predict_args(scene, out, weights, "--max-frames", 3) + ["--size", "32x32"]) == 0  # other files
    before = tree_digest(out)
    proc = subprocess.Popen([sys.executable, "-c", KILLABLE, *predict_args(scene, out, weights)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if line.strip() == "ready":
                break
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert tree_digest(out) == before  # the previous outputs are untouched
    if sig == signal.SIGTERM:  # cleaned up on the way out
        assert proc.returncode == 143 and "terminated" in err
        assert leftovers(tmp_path) == []
    else:  # nothing could run: the temporary folder stays until the next run into the same --out
        assert proc.returncode == -signal.SIGKILL
        assert [n for n in leftovers(tmp_path) if "predict-tmp" in n]
        assert main(predict_args(scene, out, weights)) == 0
        assert leftovers(tmp_path) == [] and len(stems(out / "depth")) == 5


def test_an_interrupt_leaves_the_previous_outputs(scene_factory, weights, tmp_path, monkeypatch, capsys):
    import videomvs.io_utils

    scene = scene_factory(n=6, width=W, height=H)
    out = tmp_path / "out"
    assert main(predict_args(scene, out, weights, "--max-frames", 3) + ["--size", "32x32"]) == 0  # other files
    before = tree_digest(out)
    write, calls = videomvs.io_utils.write_png_atomic, []

    def interrupted(path, image):
        write(path, image)
        calls.append(path)
        if len(calls) == 4:
            raise KeyboardInterrupt

    monkeypatch.setattr(videomvs.io_utils, "write_png_atomic", interrupted)
    assert main(predict_args(scene, out, weights, "--rerun", out / "recording.rrd")) == 130
    assert tree_digest(out) == before and leftovers(tmp_path) == []
    assert not list(out.glob(".*tmp*"))


# ----------------------------------------------------------------------------------------------------------------
# 5. non-finite predictions
@pytest.mark.parametrize("dtype", ["float32-exact", "float32"])
def test_nan_weights_are_a_clear_error(scene_factory, weights, tmp_path, capsys, dtype):
    """The network as it is propagates the NaNs to the depth (refused per keyframe); the prepared one refuses the
    weights before predicting (its fused ReLU would turn the NaNs into finite, wrong depth)."""
    scene = scene_factory(n=6, width=W, height=H, depth=False)  # no ground truth: no metric trips over the NaNs
    nan = _weights(tmp_path / "nan.safetensors", nan=True)
    out = tmp_path / "out"
    assert main(predict_args(scene, out, nan) + ["--dtype", dtype]) == 2
    err = capsys.readouterr().err
    if dtype == "float32-exact":
        assert "keyframe 00001.png" in err and "not a finite positive depth" in err
    else:
        assert f"{nan}: feature_extractor." in err and "non-finite (NaN/inf) values" in err
    assert not out.exists() and leftovers(tmp_path) == []
    # a failed run into an earlier run's folder leaves it as it was
    assert main(predict_args(scene, out, weights)) == 0
    before = tree_digest(out)
    assert main(predict_args(scene, out, nan) + ["--dtype", dtype]) == 2
    assert tree_digest(out) == before and leftovers(tmp_path) == []


# ----------------------------------------------------------------------------------------------------------------
# 6. OS errors: checked before the model loads, clear errors while writing
def _unwritable_folder(tmp_path: Path) -> Path:
    if os.geteuid() != 0:
        folder = tmp_path / "read-only"
        folder.mkdir()
        folder.chmod(0o555)
        return folder
    try:  # root writes anywhere but in sysfs
        (Path("/sys") / ".videomvs-probe").mkdir()
    except OSError:
        return Path("/sys")
    (Path("/sys") / ".videomvs-probe").rmdir()
    pytest.skip("no unwritable folder for root here")


def test_os_errors_are_clear_and_come_before_the_model(scene_factory, weights, tmp_path, monkeypatch, capsys):
    scene = scene_factory(n=6, width=W, height=H)
    (tmp_path / "file").write_text("x\n")
    cases = {tmp_path / "file": "is an existing file", tmp_path / "file" / "sub": "is a file, not a folder",
             _unwritable_folder(tmp_path) / "videomvs-out": "cannot write in"}
    for out, message in cases.items():
        capsys.readouterr()
        assert main(predict_args(scene, out, weights)) == 2, out
        captured = capsys.readouterr()
        assert message in captured.err and "weights:" not in captured.out, (out, captured.err)
    assert (tmp_path / "file").read_text() == "x\n"
    # disk full while writing: a clear error, nothing under the final name
    import videomvs.io_utils

    def full(path, image):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(videomvs.io_utils, "write_png_atomic", full)
    out = tmp_path / "out"
    assert main(predict_args(scene, out, weights)) == 2
    assert "No space left on device" in capsys.readouterr().err
    assert not out.exists() and leftovers(tmp_path) == []


# ----------------------------------------------------------------------------------------------------------------
# video: one file, atomic, replaces only its own files
def test_video_replaces_only_its_own_file(scene_factory, weights, tmp_path, capsys):
    import imageio.v2 as imageio

    scene = scene_factory(n=6, width=W, height=H)
    pred = tmp_path / "pred"
    assert main(predict_args(scene, pred, weights)) == 0
    video = ["video", str(pred), str(scene)]
    assert main(video) == 0 and main(video) == 0  # PRED_DIR/video.mp4 twice: it is ours
    assert len([f for f in imageio.get_reader(str(pred / "video.mp4"))]) == 5  # the marker box does not disturb readers
    other = tmp_path / "holiday.mp4"
    other.write_bytes(b"\0\0\0\x18ftypisom someone else's video")
    assert main(video + ["--out", str(other)]) == 2
    assert "was not written by 'videomvs video'" in capsys.readouterr().err
    assert other.read_bytes().endswith(b"someone else's video")
    assert main(video + ["--out", str(other), "--overwrite"]) == 0
    assert len([f for f in imageio.get_reader(str(other))]) == 5
    assert leftovers(tmp_path) == [] and leftovers(pred) == []


# ----------------------------------------------------------------------------------------------------------------
# 11. streamed predictions.npz
def test_save_npz_streamed_equals_numpy(tmp_path):
    from videomvs.outputs import RawArray, save_npz_streamed

    rng = np.random.default_rng(0)
    depth = rng.random((5, 7, 9)).astype(np.float32)
    raw = tmp_path / "depth.f32"
    with open(raw, "wb") as fh:
        for d in depth:
            fh.write(d.tobytes())
    arrays = {"names": np.array(["a.png", "bb.png"]), "K": np.eye(3, dtype=np.float32),
              "index": np.zeros((0, 2), np.int64)}
    save_npz_streamed(tmp_path / "ours.npz", {"names": arrays["names"],
                                              "depth": RawArray(raw, np.dtype(np.float32), depth.shape),
                                              "K": arrays["K"], "index": arrays["index"]})
    np.savez_compressed(tmp_path / "numpy.npz", names=arrays["names"], depth=depth, K=arrays["K"],
                        index=arrays["index"])
    ours, ref = zipfile.ZipFile(tmp_path / "ours.npz"), zipfile.ZipFile(tmp_path / "numpy.npz")
    assert ours.namelist() == ref.namelist()
    for name in ref.namelist():
        assert ours.read(name) == ref.read(name), name
    with pytest.raises(ValueError, match="expected"):
        save_npz_streamed(tmp_path / "bad.npz", {"depth": RawArray(raw, np.dtype(np.float32), (6, 7, 9))})


def test_predictions_are_streamed_to_disk(scene_factory, weights, tmp_path):
    """Memory stays flat: the writer keeps no depth map or ground truth, only small per-frame data."""
    from videomvs.commands import predict

    scene = scene_factory(n=8, width=W, height=H, poses=translation_poses(8))
    kept = []
    add = predict.PredictionWriter.add

    def spy(self, pred):
        add(self, pred)
        kept.append(self)

    predict.PredictionWriter.add = spy
    try:
        assert main(predict_args(scene, tmp_path / "out", weights)) == 0
    finally:
        predict.PredictionWriter.add = add
    writer = kept[-1]
    arrays = [v for v in vars(writer).values() if isinstance(v, np.ndarray) and v.size > 16]
    nested = [a for v in vars(writer).values() if isinstance(v, list) for a in v
              if isinstance(a, np.ndarray) and a.size > 16]
    assert arrays == [] and nested == []


def test_a_swap_that_fails_half_way_is_undone(tmp_path, monkeypatch):
    import videomvs.outputs as outputs

    out = tmp_path / "out"
    with outputs.output_folder(out, command="demo") as tmp:
        for name in ("a.txt", "b.txt"):
            (tmp / name).write_text("old\n")
    rename, calls = os.rename, []

    def flaky(src, dst):
        calls.append(src)
        if len(calls) == 3:  # a.txt swapped in; then the disk fails moving the old b.txt aside
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(src))
        rename(src, dst)

    monkeypatch.setattr(outputs.os, "rename", flaky)
    with pytest.raises(outputs.OutputError, match="Input/output error"):
        with outputs.output_folder(out, command="demo") as tmp:
            for name in ("a.txt", "b.txt"):
                (tmp / name).write_text("new\n")
    monkeypatch.undo()
    assert {p.name: p.read_text() for p in out.glob("*.txt")} == {"a.txt": "old\n", "b.txt": "old\n"}
    assert leftovers(tmp_path) == []
