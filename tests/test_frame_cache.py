"""The on-disk frame cache of synthetic training scenes (``--data.frame-cache``, ``videomvs prerender``): cached
frames are the rendered bytes, a fresh process reads them without rendering, keys follow the configuration and the
renderer, damaged files are rendered again, and a training run reads the cache without any change to its result."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from videomvs.cli import main as cli_main
from videomvs.synthetic import SyntheticConfig
from videomvs.train import checkpoint as ckpt_io
from videomvs.train import frame_cache
from videomvs.train.data import SyntheticSource
from videomvs.train.frame_cache import FrameCache, scene_key


def _config(**kw) -> SyntheticConfig:
    return SyntheticConfig(**({"seed": 3, "n_frames": 8, "width": 48, "height": 32, "texture_size": 32,
                               "fps": 10.0} | kw))


@pytest.fixture(autouse=True)
def one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_cached_frames_are_the_rendered_bytes(tmp_path: Path) -> None:
    plain = SyntheticSource(_config(), cache_frames=0)
    cached = SyntheticSource(_config(), cache_frames=0, frame_cache=tmp_path)
    for i in (5, 0, 5):  # out of order, and twice: a frame does not depend on what was rendered before
        image, depth = cached.frame(i)
        ref_image, ref_depth = plain.frame(i)
        assert image.dtype == np.uint8 and depth.dtype == np.float32
        assert np.array_equal(image, ref_image) and np.array_equal(depth, ref_depth)
    folders = list(tmp_path.iterdir())
    assert len(folders) == 1 and folders[0].name == scene_key(_config())
    assert sorted(p.name for p in folders[0].iterdir()) == ["000000.npz", "000005.npz", "cameras.npz", "scene.json"]
    assert cached.cached_on_disk(5) and not cached.cached_on_disk(1) and not plain.cached_on_disk(5)


def test_a_fresh_source_reads_the_disk_without_rendering(tmp_path: Path, monkeypatch) -> None:
    first = SyntheticSource(_config(), cache_frames=0, frame_cache=tmp_path)
    want = first.frame(2)
    fresh = SyntheticSource(_config(), cache_frames=0, frame_cache=tmp_path)

    def no_render(i):
        raise AssertionError(f"frame {i} was rendered although it is cached")

    monkeypatch.setattr(fresh, "_render", no_render)
    got = fresh.frame(2)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    with pytest.raises(AssertionError, match="rendered although"):
        fresh.frame(3)


def test_keys_follow_the_configuration_and_the_renderer(monkeypatch) -> None:
    base = scene_key(_config())
    assert base.startswith("procedural-seed3-") and base == scene_key(_config())
    assert scene_key(_config(seed=4)) != base
    assert scene_key(_config(fps=30.0)) != base
    assert scene_key(_config().with_options(("sensor",))) != base
    assert scene_key(_config(world="rooms")).startswith("rooms-seed3-")
    monkeypatch.setattr(frame_cache, "renderer_fingerprint", lambda: "another renderer")
    assert scene_key(_config()) != base


@pytest.mark.parametrize("damage", ["truncated", "wrong shape"])
def test_damaged_files_are_rendered_again(tmp_path: Path, damage: str) -> None:
    source = SyntheticSource(_config(), cache_frames=0, frame_cache=tmp_path)
    want = source.frame(1)
    path = FrameCache(tmp_path, _config()).path(1)
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[:100])
    else:
        np.savez(path, image=np.zeros((4, 4, 3), np.uint8), depth=np.zeros((4, 4), np.float32))
    assert FrameCache(tmp_path, _config()).load(1) is None
    again = SyntheticSource(_config(), cache_frames=0, frame_cache=tmp_path).frame(1)
    assert np.array_equal(again[0], want[0]) and np.array_equal(again[1], want[1])
    restored = FrameCache(tmp_path, _config()).load(1)
    assert restored is not None and np.array_equal(restored[1], want[1])


DATA = ["--data.synthetic-train", "2", "--data.synthetic-frames", "30", "--data.synthetic-fps", "10",
        "--data.synthetic-size", "64x64", "--data.synthetic-texture-size", "64"]


def test_prerender_parts_fill_the_cache(tmp_path: Path, capsys) -> None:
    cache = tmp_path / "frames"
    assert cli_main(["prerender", *DATA, "--data.frame-cache", str(cache), "--part", "1", "--parts", "2",
                     "--no-progress"]) == 0
    frames = {p.name.split("-")[1]: len(list(p.glob("0*.npz"))) for p in cache.iterdir()}
    assert frames == {"seed0": 0, "seed1": 30}  # both scenes' cameras are cached, only part 1's frames
    assert cli_main(["prerender", *DATA, "--data.frame-cache", str(cache), "--no-progress"]) == 0
    assert "30 frames rendered, 30 already cached, 2 scenes" in capsys.readouterr().out
    assert cli_main(["prerender", *DATA]) == 2  # no --data.frame-cache
    assert cli_main(["prerender", *DATA, "--data.frame-cache", str(cache), "--part", "2", "--parts", "2"]) == 2
    assert "--part" in capsys.readouterr().err


def test_training_is_unchanged_by_the_cache_and_a_resume_may_add_it(tmp_path: Path) -> None:
    tiny = ["--preset", "small", "--arch.n-planes", "8", "--arch.hyper-channels", "4", "--data.image-size",
            "64x64", "--data.workers", "0", "--no-progress", "--steps", "2", "--batch-size", "2",
            "--freeze-backbone-steps", "0", *DATA]
    cache = tmp_path / "frames"
    assert cli_main(["train", "pair", "--out", str(tmp_path / "ref"), *tiny]) == 0
    assert cli_main(["train", "pair", "--out", str(tmp_path / "part"), *tiny, "--stop-after", "1"]) == 0
    assert cli_main(["train", "pair", "--out", str(tmp_path / "part"), "--resume", "--data.frame-cache",
                     str(cache), "--no-progress"]) == 0
    assert any(cache.glob("*/*.npz"))
    assert cli_main(["train", "pair", "--out", str(tmp_path / "cached"), *tiny, "--data.frame-cache",
                     str(cache)]) == 0
    ref = ckpt_io.load_checkpoint(ckpt_io.latest_checkpoint(tmp_path / "ref"))["model"]
    for run in ("part", "cached"):
        got = ckpt_io.load_checkpoint(ckpt_io.latest_checkpoint(tmp_path / run))["model"]
        assert set(got) == set(ref) and all(torch.equal(got[k], ref[k]) for k in ref), run


def test_prerender_follows_a_run_so_that_it_renders_nothing(tmp_path: Path, monkeypatch, capsys) -> None:
    cache, run = tmp_path / "frames", tmp_path / "run"
    tiny = ["--preset", "small", "--arch.n-planes", "8", "--arch.hyper-channels", "4", "--data.image-size",
            "64x64", "--data.workers", "0", "--no-progress", "--steps", "4", "--batch-size", "2", "--log-every", "1",
            "--freeze-backbone-steps", "0", *DATA, "--data.frame-cache", str(cache)]
    assert cli_main(["train", "pair", "--out", str(run), *tiny, "--stop-after", "1"]) == 0
    before = set(cache.glob("*/*.npz"))
    assert cli_main(["prerender", "--run", str(run), "--lead-steps", "0", "--no-progress"]) == 0
    assert "followed" in capsys.readouterr().out and set(cache.glob("*/*.npz")) > before

    def no_render(self, i):
        raise AssertionError(f"{self.name} frame {i} was rendered by the training run")

    monkeypatch.setattr(SyntheticSource, "_render", no_render)
    assert cli_main(["train", "pair", "--out", str(run), "--resume", "--no-progress"]) == 0  # steps 2-4, all cached
    assert ckpt_io.latest_checkpoint(run).name == "step_000000004.pt"


def test_prerender_run_errors(tmp_path: Path, capsys) -> None:
    assert cli_main(["prerender", "--run", str(tmp_path)]) == 2
    assert "config.json not found" in capsys.readouterr().err
    run = tmp_path / "plain"
    assert cli_main(["train", "pair", "--out", str(run), "--preset", "small", "--arch.n-planes", "8",
                     "--arch.hyper-channels", "4", "--data.image-size", "64x64", "--data.workers", "0",
                     "--no-progress", "--steps", "1", "--batch-size", "2", "--freeze-backbone-steps", "0",
                     *DATA]) == 0
    assert cli_main(["prerender", "--run", str(run)]) == 2
    assert "no --data.frame-cache" in capsys.readouterr().err


def test_scenes_are_built_only_to_render_and_at_most_max_live_scenes(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(SyntheticSource, "max_live_scenes", 1)
    monkeypatch.setattr(SyntheticSource, "_live", type(SyntheticSource._live)())
    a = SyntheticSource(_config(seed=3), cache_frames=0, frame_cache=tmp_path)
    b = SyntheticSource(_config(seed=4), cache_frames=0, frame_cache=tmp_path)
    assert a._scene is None and b._scene is None and len(a) == 8 and a.K_33.shape == (3, 3)
    first = a.frame(2)
    assert a._scene is not None
    b.frame(2)
    assert a._scene is None and b._scene is not None  # the older scene was dropped
    again = SyntheticSource(_config(seed=3), cache_frames=0)._render(2)  # a rebuilt scene renders the same bytes
    assert np.array_equal(again[0], first[0]) and np.array_equal(again[1], first[1])

    # the cameras are cached with the frames: a new source of a cached scene builds no scene at all
    import videomvs.synthetic as synthetic

    def no_scene(config):
        raise AssertionError("a scene was built")

    monkeypatch.setattr(synthetic, "SyntheticScene", no_scene)
    cached = SyntheticSource(_config(seed=3), cache_frames=0, frame_cache=tmp_path)
    assert np.array_equal(cached.world_T_cam, a.world_T_cam) and np.array_equal(cached.K_33, a.K_33)
    assert np.array_equal(cached.frame(2)[1], first[1])


def test_without_a_limit_a_source_owns_its_scene(monkeypatch) -> None:
    monkeypatch.setattr(SyntheticSource, "max_live_scenes", 0)
    monkeypatch.setattr(SyntheticSource, "_live", type(SyntheticSource._live)())
    a = SyntheticSource(_config(seed=5), cache_frames=0)
    a.frame(0)
    assert a._scene is not None and len(SyntheticSource._live) == 0  # nothing keeps it alive after the source


def test_the_in_memory_cache_holds_at_most_cache_frames_frames_over_all_sources(monkeypatch) -> None:
    monkeypatch.setattr(SyntheticSource, "_frames", type(SyntheticSource._frames)())
    a, b = SyntheticSource(_config(), cache_frames=2), SyntheticSource(_config(seed=4), cache_frames=2)
    renders = []
    for source in (a, b):
        render = source._render
        monkeypatch.setattr(source, "_render", lambda i, render=render, source=source: renders.append(
            (source.config.seed, i)) or render(i))
    a_image = a.frame(0)[0]
    a.frame(1)
    b_image = b.frame(0)[0]  # a third frame: the least recent, a's frame 0, is dropped (a limit per source kept it)
    assert len(SyntheticSource._frames) == 2 and not np.array_equal(a_image, b_image)
    assert np.array_equal(a.frame(1)[0], SyntheticSource(_config(), cache_frames=0).frame(1)[0])
    assert renders == [(3, 0), (3, 1), (4, 0)]  # frame 1 of a came from memory
    assert np.array_equal(a.frame(0)[0], a_image) and renders[-1] == (3, 0)  # rendered again
    import pickle

    c = SyntheticSource(_config(seed=4), cache_frames=2)
    copy = pickle.loads(pickle.dumps(c))  # a copy (as in a spawned data worker) has its own key
    assert copy._token not in (b._token, c._token) and np.array_equal(copy.frame(0)[0], b_image)
