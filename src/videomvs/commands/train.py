"""``videomvs train pair|fusion --out RUN ...``: train the networks as the paper's supplementary describes.

See ``docs/training.md``. The options are the fields of :class:`videomvs.train.config.PairTrainConfig` and
:class:`videomvs.train.config.FusionTrainConfig`; ``--resume`` continues a run bit for bit. Under
``torchrun --nproc_per_node=K -m videomvs.cli train ...`` (or ``torchrun ... $(which videomvs) train ...``) the
run is data-parallel over K processes.
"""

from __future__ import annotations

from videomvs.train.config import FusionTrainConfig, PairTrainConfig, TrainConfig

__all__ = ["TrainConfig", "run"]


def run(config: PairTrainConfig | FusionTrainConfig) -> int:
    """Train (or resume); returns 0."""
    from videomvs.train.loop import train

    train(config)
    return 0
