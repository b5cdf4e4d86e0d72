"""``videomvs prerender --data.frame-cache DIR --data.synthetic-train N ...``: fill a training run's frame cache.

Renders every frame of the synthetic training (and ``--data.synthetic-val``) scenes that ``videomvs train`` with
the same ``--data.*`` options would read, into the on-disk cache of :mod:`videomvs.train.frame_cache`, so that a
training run on another core (or a later chunk of a campaign) reads them instead of rendering. Frames already in
the cache are skipped; ``--part K --parts N`` takes every N-th scene from the K-th, for several processes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from videomvs.errors import ConfigError
from videomvs.train.config import DataConfig


@dataclass
class PrerenderConfig:
    """Render the synthetic frames of a training configuration into its --data.frame-cache folder."""

    data: DataConfig = field(default_factory=DataConfig)
    """The training run's data options (the same --data.* flags as `videomvs train`)."""
    part: int = 0
    """Render scenes part, part + parts, part + 2·parts, ... (0-based)."""
    parts: int = 1
    """Number of parts the scenes are split into."""
    progress: bool = True
    """Show progress (plain lines when not on a terminal)."""


def run(cfg: PrerenderConfig) -> int:
    """Render the missing frames; returns 0."""
    from videomvs.log import progress as progress_bar
    from videomvs.train.data import SyntheticSource, build_sources, source_options

    d = cfg.data
    if d.frame_cache is None:
        raise ConfigError("prerender needs --data.frame-cache DIR (the folder the training run reads)")
    if d.synthetic_train + d.synthetic_val == 0:
        raise ConfigError("prerender needs synthetic scenes: --data.synthetic-train N and/or --data.synthetic-val N")
    if not 0 <= cfg.part < cfg.parts:
        raise ConfigError(f"need 0 <= --part < --parts, got --part {cfg.part} --parts {cfg.parts}")
    options = source_options(d) | {"cache_frames": 0}
    sources = build_sources(None, None, d.synthetic_train, d.synthetic_seed, **options)
    sources += build_sources(None, None, d.synthetic_val, d.synthetic_seed + 1_000_000, **options)
    mine = [s for k, s in enumerate(sources) if k % cfg.parts == cfg.part and isinstance(s, SyntheticSource)]
    t0, rendered, total = time.perf_counter(), 0, sum(len(s) for s in mine)
    bar = progress_bar(total=total, desc="prerender", unit="frame", disable=not cfg.progress)
    for source in mine:
        for i in range(len(source)):
            if source.cached_on_disk(i):
                bar.update(1)
                continue
            source.frame(i)
            rendered += 1
            bar.update(1)
    bar.close()
    print(f"prerender: {rendered} frames rendered, {total - rendered} already cached, {len(mine)} scenes, "
          f"{time.perf_counter() - t0:.1f} s -> {d.frame_cache}")
    return 0
