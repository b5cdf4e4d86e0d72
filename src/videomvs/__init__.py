"""videomvs: DeepVideoMVS (Duzceker et al., CVPR 2021) on current PyTorch.

Online dense depth from posed video with a plane-sweep cost volume and a
ConvLSTM at the bottleneck whose hidden state is warped between frames.
See ``docs/conventions.md`` for frames, axes and units.
"""

from videomvs._openmp import choose_wait_policy as _choose_wait_policy

# OpenMP threads sleep instead of spin-waiting when other processes are busy on the cores (videomvs._openmp).
_choose_wait_policy()

__version__ = "0.1.0"
