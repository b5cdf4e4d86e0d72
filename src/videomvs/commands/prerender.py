"""``videomvs prerender``: render synthetic training frames into a frame cache (``--data.frame-cache``) ahead of
training, from another core.

Two modes:

- ``videomvs prerender --data.frame-cache DIR --data.synthetic-train N ...`` (the same ``--data.*`` options as
  ``videomvs train``) renders every frame of those scenes, scene by scene (``--part K --parts N`` takes every
  N-th scene from the K-th, for several processes).
- ``videomvs prerender --run RUN`` follows a training run that uses a frame cache: from its ``config.json`` it
  rebuilds the training samples and the data order (a pure function of the seed and the step,
  :class:`videomvs.train.data.StreamBatchSampler`), and renders the frames of the batches the run will read next,
  ``--lead-steps`` ahead of the last step it logged, until its last step. A run reads frames at random from
  all its scenes, so rendering scene by scene helps it only in proportion to what is done; following its order
  helps from the first batch. Start it after the run has written its ``config.json``; stop it when the run stops
  (it also ends by itself after the run's last step).

Frames already in the cache are skipped; the cache is written atomically, so the training process and any number
of prerender processes may write the same frame.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from videomvs.errors import ConfigError
from videomvs.train.config import DataConfig


@dataclass
class PrerenderConfig:
    """Render synthetic training frames into a --data.frame-cache folder, ahead of a training run."""

    data: DataConfig = field(default_factory=DataConfig)
    """The training data options (the same --data.* flags as `videomvs train`); not used with --run."""
    run: Path | None = None
    """A training run folder to follow: render the frames of its next batches, in its data order (its
    config.json names the scenes, the seed and the frame cache)."""
    live_scenes: int = 16
    """With --run: scene objects kept alive in this process (the run's batches jump between scenes; each is about
    0.1 GB). Without --run scenes are rendered one after the other and only one is alive."""
    lead_steps: int = 10
    """With --run: start this many steps ahead of the run's last logged step (and jump there again when the run
    catches up)."""
    part: int = 0
    """Without --run: render scenes part, part + parts, part + 2·parts, ... (0-based)."""
    parts: int = 1
    """Without --run: number of parts the scenes are split into."""
    progress: bool = True
    """Show progress (plain lines when not on a terminal)."""


def run(cfg: PrerenderConfig) -> int:
    """Render the missing frames; returns 0."""
    if cfg.run is not None:
        return _follow(cfg)
    d = cfg.data
    if d.frame_cache is None:
        raise ConfigError("prerender needs --data.frame-cache DIR (the folder the training run reads) or --run RUN")
    if d.synthetic_train + d.synthetic_val == 0:
        raise ConfigError("prerender needs synthetic scenes: --data.synthetic-train N and/or --data.synthetic-val N")
    if not 0 <= cfg.part < cfg.parts:
        raise ConfigError(f"need 0 <= --part < --parts, got --part {cfg.part} --parts {cfg.parts}")
    sources = (_sources(d, d.synthetic_train, d.synthetic_seed, live_scenes=1)
               + _sources(d, d.synthetic_val, d.synthetic_seed + 1_000_000, live_scenes=1))
    mine = [s for k, s in enumerate(sources) if k % cfg.parts == cfg.part]
    frames = [(s, i) for s in mine for i in range(len(s))]
    rendered, seconds = _render(frames, cfg.progress)
    print(f"prerender: {rendered} frames rendered, {len(frames) - rendered} already cached, {len(mine)} scenes, "
          f"{seconds:.1f} s -> {d.frame_cache}")
    return 0


def _sources(d: DataConfig, count: int, seed: int, *, live_scenes: int) -> list:
    from videomvs.train.data import SyntheticSource, build_sources, source_options

    if count == 0:
        return []
    options = source_options(d) | {"cache_frames": 0, "live_scenes": live_scenes}
    sources = build_sources(None, None, count, seed, **options)
    return [s for s in sources if isinstance(s, SyntheticSource)]


def _render(frames: list, progress: bool) -> tuple[int, float]:
    """Render the (source, index) frames not on disk yet; returns (frames rendered, seconds)."""
    from videomvs.log import progress as progress_bar

    t0, rendered = time.perf_counter(), 0
    for source, i in progress_bar(frames, desc="prerender", unit="frame", disable=not progress):
        if not source.cached_on_disk(i):
            source.frame(i)
            rendered += 1
    return rendered, time.perf_counter() - t0


def logged_step(run: Path) -> int:
    """The last training step in ``RUN/metrics.jsonl`` (0 when there is none yet)."""
    path = run / "metrics.jsonl"
    if not path.is_file():
        return 0
    with path.open("rb") as f:
        f.seek(max(0, path.stat().st_size - 8192))
        lines = f.read().decode("utf-8", errors="replace").splitlines()
    for line in reversed(lines):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue  # a partial first line of the tail, or a line being written
        if record.get("split") == "train" and "step" in record:
            return int(record["step"])
    return 0


def _follow(cfg: PrerenderConfig) -> int:
    """Render a run's next batches, ahead of it, until its last step."""
    from videomvs.train.config import FusionTrainConfig, PairTrainConfig, config_from_dict
    from videomvs.train.data import StreamBatchSampler, crawl_options, crawl_samples
    from videomvs.train.runlog import saved_run_config
    from videomvs.train.stages import stages_for

    saved = saved_run_config(cfg.run)
    if saved is None:
        raise ConfigError(f"--run: {cfg.run / 'config.json'} not found (start the training run first)")
    kind = {"pair": PairTrainConfig, "fusion": FusionTrainConfig}.get(saved.get("network"))
    if kind is None:
        raise ConfigError(f"{cfg.run / 'config.json'}: network {saved.get('network')!r} is not pair or fusion")
    train_cfg = config_from_dict(kind, saved["config"], str(cfg.run / "config.json"))
    d = train_cfg.data
    if d.frame_cache is None:
        raise ConfigError(f"{cfg.run}: the run has no --data.frame-cache, so it would not read prerendered frames")
    if d.train_split is not None:
        raise ConfigError(f"{cfg.run}: --run follows runs on synthetic scenes only (this one has a train split)")
    sources = _sources(d, d.synthetic_train, d.synthetic_seed, live_scenes=cfg.live_scenes)
    length = 2 if train_cfg.network == "pair" else d.subsequence_length
    samples = crawl_samples(sources, length, **crawl_options(d))
    sampler = StreamBatchSampler(len(samples), train_cfg.batch_size, seed=train_cfg.seed)
    total = sum(stage.steps for stage in stages_for(train_cfg))
    position = logged_step(cfg.run) + cfg.lead_steps
    rendered, t0, last_line = 0, time.perf_counter(), time.perf_counter()
    while position < total:
        position = max(position, logged_step(cfg.run) + cfg.lead_steps)
        if position >= total:
            break
        frames = [(sources[samples[index].source], i) for _, index in sampler.batch(position)
                  for i in samples[index].indices]
        rendered += _render(frames, False)[0]
        position += 1
        if cfg.progress and time.perf_counter() - last_line > 60:
            last_line = time.perf_counter()
            print(f"prerender: step {position}/{total} (run at {logged_step(cfg.run)}), {rendered} frames rendered",
                  flush=True)
    print(f"prerender: followed {cfg.run} to step {total}: {rendered} frames rendered in "
          f"{time.perf_counter() - t0:.1f} s")
    return 0
