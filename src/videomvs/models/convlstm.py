"""Recurrent cells of the DeepVideoMVS fusion network: the ConvLSTM of paper eq. 1, the variants of the
supplementary's activation/normalisation study, and the supplementary's ConvGRU.

All cells share one interface: ``initial_state(x) -> (hidden, cell)`` and ``forward(x, hidden, cell) ->
(hidden, cell)`` with tensors (B, C, h, w); the caller (:class:`videomvs.models.FusionNet`) warps the hidden state
into the current view beforehand (the cell state is never warped). "LN" below is a parameter-free layer norm over
the h×w positions of each channel (eps 1e-5); ELU has α = 1 (equal to the official CELU); ``*`` is a 3×3
convolution without bias of the concatenation ``[x, h]``; ``i, f, o, g`` are its four chunks of C channels.

ConvLSTM variants (``ArchConfig.lstm_variant``; the supplementary's "Configuration-1 … 5"):

=== ======================================================================================================
 1  ELU in place of tanh, no normalisation: ``g = ELU(g)``, ``c = f⊙c + i⊙g``, ``h = o⊙ELU(c)``
 2  the standard (textbook) ConvLSTM: ``g = tanh(g)``, ``c = f⊙c + i⊙g``, ``h = o⊙tanh(c)``
 3  as 2 with tanh scaled by one learnable scalar α (initialised to 1, parameter ``alpha``) in both places:
    ``g = α·tanh(g)``, ``h = o⊙α·tanh(c)``
 4  ELU with LN on all four gate pre-activations and on the cell state: ``i, f, o = σ(LN(·))``,
    ``g = ELU(LN(g))``, ``c = LN(f⊙c + i⊙g)``, ``h = o⊙ELU(c)``
 5  as 4 without the LNs before the sigmoids — paper eq. 1 and the official cell (default):
    ``i, f, o = σ(·)``, ``g = ELU(LN(g))``, ``c = LN(f⊙c + i⊙g)``, ``h = o⊙ELU(c)``
=== ======================================================================================================

The ConvGRU (supplementary eq. of "ConvLSTM vs. ConvGRU") has no cell state:
``u, r = σ(w_u * [x, h]), σ(w_r * [x, h])``, ``o = ELU(LN(w_o * [x, h⊙r]))``, ``h' = LN(u⊙h + (1 − u)⊙o)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from videomvs.models.blocks import cat_channels, is_channels_last

LSTMVariant = Literal[1, 2, 3, 4, 5]
CellKind = Literal["lstm", "gru"]

LSTM_VARIANTS: dict[int, str] = {
    1: "ELU in place of tanh, no normalisation",
    2: "standard tanh ConvLSTM, no normalisation",
    3: "tanh scaled by a learnable alpha, no normalisation",
    4: "ELU, layer norm on all four gate pre-activations and on the cell state",
    5: "ELU, layer norm on the candidate and the cell state only (paper eq. 1, default)",
}
"""Short descriptions of the ConvLSTM variants of the supplementary's study, by number."""


@dataclass(frozen=True)
class _VariantSpec:
    activation: Literal["elu", "tanh"]
    learnable_alpha: bool
    norm_sigmoid_gates: bool
    norm_candidate_and_cell: bool


_SPECS: dict[int, _VariantSpec] = {
    1: _VariantSpec("elu", False, False, False),
    2: _VariantSpec("tanh", False, False, False),
    3: _VariantSpec("tanh", True, False, False),
    4: _VariantSpec("elu", False, True, True),
    5: _VariantSpec("elu", False, False, True),
}


def _check_variant(variant: object) -> int:
    if isinstance(variant, bool) or not isinstance(variant, int) or variant not in _SPECS:
        raise ValueError(f"lstm_variant must be one of {sorted(_SPECS)}, got {variant!r}")
    return variant


def _check_inputs(x: torch.Tensor, hidden: torch.Tensor, cell: torch.Tensor, channels: int) -> None:
    if x.dim() != 4 or hidden.dim() != 4 or cell.dim() != 4:
        raise ValueError(
            f"cell inputs must be (B, C, h, w); got x {tuple(x.shape)}, hidden {tuple(hidden.shape)}, "
            f"cell {tuple(cell.shape)}"
        )
    if hidden.shape[1] != channels or hidden.shape != cell.shape:
        raise ValueError(
            f"hidden and cell must both be (B, {channels}, h, w); got {tuple(hidden.shape)} and {tuple(cell.shape)}"
        )
    if x.shape[0] != hidden.shape[0] or x.shape[-2:] != hidden.shape[-2:]:
        raise ValueError(f"x {tuple(x.shape)} and hidden {tuple(hidden.shape)} differ in batch or size")


def _gate_conv(conv: nn.Conv2d, x: torch.Tensor, hidden: torch.Tensor) -> torch.Tensor:
    """``conv([x, hidden])`` run in the convolution's weight dtype (bfloat16 in a bfloat16 network) and returned in
    the state's dtype, so that the gates, layer norms and states stay in the state's precision."""
    weight = conv.weight
    inputs = cat_channels([x.to(hidden.dtype), hidden]).to(weight.dtype)
    if is_channels_last(weight):  # the weight's layout, else oneDNN reorders the (large) weight on every call
        inputs = inputs.contiguous(memory_format=torch.channels_last)
    return conv(inputs).to(hidden.dtype)


class LayerNormConvLSTMCell(nn.Module):
    """ConvLSTM cell; ``variant`` selects the activation/normalisation configuration (module docstring).

    Args:
        input_channels: channels of the input ``x``.
        hidden_channels: channels C of the hidden and cell states.
        kernel_size: odd size of the square gate convolution.
        variant: 1 … 5 (see :data:`LSTM_VARIANTS`); 5, the paper's cell, is the default.

    Parameters: ``conv.weight`` (4C, C_in + C, k, k) — the official ``lstm_cell.conv.weight`` layout, gate order
    i, f, o, g — for every variant, plus the scalar ``alpha`` for variant 3 only.
    """

    def __init__(
        self, input_channels: int = 512, hidden_channels: int = 512, kernel_size: int = 3, variant: int = 5
    ) -> None:
        super().__init__()
        if kernel_size % 2 != 1:
            raise ValueError(f"kernel_size must be odd, got {kernel_size}")
        self.variant = _check_variant(variant)
        self._spec = _SPECS[self.variant]
        self.hidden_channels = hidden_channels
        self.conv = nn.Conv2d(input_channels + hidden_channels, 4 * hidden_channels, kernel_size,
                              padding=kernel_size // 2, bias=False)
        if self._spec.learnable_alpha:
            self.alpha = nn.Parameter(torch.ones(()))

    def extra_repr(self) -> str:
        return f"variant={self.variant}"

    def initial_state(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Zero (hidden, cell), each (B, hidden, h, w) like ``x``'s batch and size."""
        b, _, h, w = x.shape
        zeros = x.new_zeros(b, self.hidden_channels, h, w)
        return zeros, zeros.clone()

    def _act(self, t: torch.Tensor) -> torch.Tensor:
        if self._spec.activation == "elu":
            return F.elu(t)
        out = torch.tanh(t)
        return self.alpha * out if self._spec.learnable_alpha else out

    def forward(
        self, x: torch.Tensor, hidden: torch.Tensor, cell: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Args: x (B, C_in, h, w); hidden (already warped) and cell (B, C, h, w).
        Returns: (hidden, cell) of the next step, each (B, C, h, w)."""
        _check_inputs(x, hidden, cell, self.hidden_channels)
        spec = self._spec
        gates = _gate_conv(self.conv, x, hidden)
        cc_i, cc_f, cc_o, cc_g = torch.split(gates, self.hidden_channels, dim=1)
        size = list(cc_g.shape[-2:])
        if spec.norm_sigmoid_gates:
            cc_i, cc_f, cc_o = (F.layer_norm(t, size) for t in (cc_i, cc_f, cc_o))
        i = torch.sigmoid(cc_i)
        f = torch.sigmoid(cc_f)
        o = torch.sigmoid(cc_o)
        if spec.norm_candidate_and_cell:
            g = self._act(F.layer_norm(cc_g, size))
            c_next = F.layer_norm(f * cell + i * g, size)
        else:
            g = self._act(cc_g)
            c_next = f * cell + i * g
        h_next = o * self._act(c_next)
        return h_next, c_next


class ConvGRUCell(nn.Module):
    """Layer-normalised ConvGRU of the supplementary (module docstring); it has no cell state.

    Args:
        input_channels: channels of the input ``x``.
        hidden_channels: channels C of the hidden state.
        kernel_size: odd size of the square convolutions.

    Parameters: ``conv_gates.weight`` (2C, C_in + C, k, k), chunks u then r, and ``conv_candidate.weight``
    (C, C_in + C, k, k), both without bias. The ``cell`` argument and result exist only for a uniform cell API:
    the input is ignored and the returned cell is zeros.
    """

    def __init__(self, input_channels: int = 512, hidden_channels: int = 512, kernel_size: int = 3) -> None:
        super().__init__()
        if kernel_size % 2 != 1:
            raise ValueError(f"kernel_size must be odd, got {kernel_size}")
        self.hidden_channels = hidden_channels
        self.conv_gates = nn.Conv2d(input_channels + hidden_channels, 2 * hidden_channels, kernel_size,
                                    padding=kernel_size // 2, bias=False)
        self.conv_candidate = nn.Conv2d(input_channels + hidden_channels, hidden_channels, kernel_size,
                                        padding=kernel_size // 2, bias=False)

    def initial_state(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Zero (hidden, cell), each (B, hidden, h, w) like ``x``'s batch and size (the cell stays unused)."""
        b, _, h, w = x.shape
        zeros = x.new_zeros(b, self.hidden_channels, h, w)
        return zeros, zeros.clone()

    def forward(
        self, x: torch.Tensor, hidden: torch.Tensor, cell: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Args: x (B, C_in, h, w); hidden (already warped) (B, C, h, w); cell (B, C, h, w), ignored.
        Returns: (hidden, zeros) of the next step, each (B, C, h, w)."""
        _check_inputs(x, hidden, cell, self.hidden_channels)
        gates = _gate_conv(self.conv_gates, x, hidden)
        cc_u, cc_r = torch.split(gates, self.hidden_channels, dim=1)
        u = torch.sigmoid(cc_u)
        r = torch.sigmoid(cc_r)
        size = list(hidden.shape[-2:])
        o = F.elu(F.layer_norm(_gate_conv(self.conv_candidate, x, hidden * r), size))
        h_next = F.layer_norm(u * hidden + (1.0 - u) * o, size)
        return h_next, torch.zeros_like(h_next)


def build_cell(
    kind: str, input_channels: int, hidden_channels: int, kernel_size: int = 3, lstm_variant: int = 5
) -> LayerNormConvLSTMCell | ConvGRUCell:
    """The recurrent cell ``kind`` (``"lstm"`` with ``lstm_variant`` 1 … 5, or ``"gru"``, which ignores it)."""
    if kind == "lstm":
        return LayerNormConvLSTMCell(input_channels, hidden_channels, kernel_size, lstm_variant)
    if kind == "gru":
        return ConvGRUCell(input_channels, hidden_channels, kernel_size)
    raise ValueError(f"unknown recurrent cell {kind!r} (expected 'lstm' or 'gru')")
