"""videomvs: DeepVideoMVS (Duzceker et al., CVPR 2021) on current PyTorch.

Online dense depth from posed video with a plane-sweep cost volume and a
ConvLSTM at the bottleneck whose hidden state is warped between frames.
See ``docs/conventions.md`` for frames, axes and units.
"""

__version__ = "0.1.0"
