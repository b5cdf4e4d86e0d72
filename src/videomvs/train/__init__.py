"""Training of the pair and fusion networks as the paper's supplementary describes (``docs/training.md``).

Modules: :mod:`~videomvs.train.config` (dataclass configs), :mod:`~videomvs.train.data` (frame sources, sample
crawling by pose distance, augmented datasets, data order), :mod:`~videomvs.train.loss` (multi-scale inverse-depth
L1), :mod:`~videomvs.train.stages` (which modules learn when), :mod:`~videomvs.train.objectives` (training forward
passes), :mod:`~videomvs.train.checkpoint` (checkpoints, RNG states, initial weights) and
:mod:`~videomvs.train.loop` (the trainer: :func:`~videomvs.train.loop.train`). Nothing heavy is imported here.
"""
