"""Layer-normalised ConvLSTM cell of DeepVideoMVS (paper eq. 1).

``[i, f, o, g] = W * [x, h_warped]`` (3×3, no bias); ``i, f, o = σ(·)`` without normalisation;
``g = ELU(LN(g))``; ``c = LN(f ⊙ c_prev + i ⊙ g)``; ``h = o ⊙ ELU(c)``. LN is a parameter-free layer norm over the
H×W positions of each channel (eps 1e-5). ELU with α = 1 equals the official CELU. The hidden state is warped into
the current view by the caller (:class:`videomvs.models.FusionNet`), the cell state is not.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class LayerNormConvLSTMCell(nn.Module):
    """Args: input_channels, hidden_channels, kernel_size (odd)."""

    def __init__(self, input_channels: int = 512, hidden_channels: int = 512, kernel_size: int = 3) -> None:
        super().__init__()
        self.hidden_channels = hidden_channels
        self.conv = nn.Conv2d(input_channels + hidden_channels, 4 * hidden_channels, kernel_size,
                              padding=kernel_size // 2, bias=False)

    def initial_state(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Zero (hidden, cell), each (B, hidden, h, w) like ``x``'s batch and size."""
        b, _, h, w = x.shape
        zeros = x.new_zeros(b, self.hidden_channels, h, w)
        return zeros, zeros.clone()

    def forward(
        self, x: torch.Tensor, hidden: torch.Tensor, cell: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Args: x (B, C_in, h, w); hidden (already warped) and cell (B, C_h, h, w).
        Returns: (hidden, cell) of the next step."""
        gates = self.conv(torch.cat([x, hidden], dim=1))
        cc_i, cc_f, cc_o, cc_g = torch.split(gates, self.hidden_channels, dim=1)
        i = torch.sigmoid(cc_i)
        f = torch.sigmoid(cc_f)
        o = torch.sigmoid(cc_o)
        size = list(cc_g.shape[-2:])
        g = F.elu(F.layer_norm(cc_g, size))
        c_next = F.layer_norm(f * cell + i * g, size)
        h_next = o * F.elu(c_next)
        return h_next, c_next
