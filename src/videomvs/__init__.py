"""videomvs: DeepVideoMVS (Duzceker et al., CVPR 2021) on current PyTorch.

Online dense depth from posed video with a plane-sweep cost volume and a
ConvLSTM at the bottleneck whose hidden state is warped between frames.
See ``docs/conventions.md`` for frames, axes and units.
"""

import os as _os

# OpenMP worker threads sleep instead of spin-waiting between parallel regions. With spinning (libgomp's default)
# torch's threads starve when another process shares the cores (measured here: `predict` 8–11× slower on 2 threads
# than on 1); passive waiting costs little when the machine is idle. It must be set before torch loads its OpenMP
# runtime, so it takes effect for the command line and for `import videomvs` before `import torch`; an explicit
# OMP_WAIT_POLICY in the environment wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
