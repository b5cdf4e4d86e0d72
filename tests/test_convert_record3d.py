"""Record3D .r3d archives (LZFSE and LZ4 depth): round trip from a synthetic scene, bad and truncated input."""

from __future__ import annotations

import json
import zipfile

import pytest
from _captures import assert_consistent, assert_round_trip, cli_error, render_capture, write_record3d

from videomvs.convert import convert
from videomvs.convert.common import ConvertOptions
from videomvs.data.scene import load_scene


@pytest.fixture(scope="module")
def cap():
    return render_capture(8)


@pytest.mark.parametrize("codec", ["lzfse", "lz4"])
def test_round_trip_and_axes(tmp_path, cap, codec):
    src = write_record3d(tmp_path / "desk.r3d", cap, codec=codec)
    convert("record3d", src, tmp_path / "out", log=lambda s: None)
    scene = load_scene(tmp_path / "out", require_depth=True)
    assert_round_trip(scene, cap, list(range(8)))
    assert json.loads((tmp_path / "out" / "conversion.json").read_text())["scene"] == "desk"
    assert_consistent(scene)


def test_unpacked_folder_and_thinning(tmp_path, cap):
    src = write_record3d(tmp_path / "desk.r3d", cap)
    with zipfile.ZipFile(src) as zf:
        zf.extractall(tmp_path / "desk")
    convert("record3d", tmp_path / "desk", tmp_path / "out", ConvertOptions(max_fps=4), log=lambda s: None)
    assert load_scene(tmp_path / "out").names == ["000000.png", "000003.png", "000006.png"]


def test_bad_inputs(tmp_path, cap, capsys):
    src = write_record3d(tmp_path / "a.r3d", cap)
    src.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    line = cli_error(capsys, ["convert", "record3d", str(src), "--out", str(tmp_path / "o")])
    assert "a.r3d: not a Record3D .r3d archive" in line and not (tmp_path / "o").exists()
    src = write_record3d(tmp_path / "b.r3d", cap)
    with zipfile.ZipFile(src) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    members["rgbd/5.depth"] = members["rgbd/5.depth"][:40]  # a cut depth member
    with zipfile.ZipFile(src, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    line = cli_error(capsys, ["convert", "record3d", str(src), "--out", str(tmp_path / "o")])
    assert "b.r3d: rgbd/5.depth" in line and not (tmp_path / "o").exists()
    meta = json.loads(members["metadata"])
    del meta["dw"]
    members["metadata"] = json.dumps(meta).encode()
    with zipfile.ZipFile(src, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    line = cli_error(capsys, ["convert", "record3d", str(src), "--out", str(tmp_path / "o")])
    assert "b.r3d: metadata: no 'dw'" in line
