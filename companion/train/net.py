"""The detector network in torch, for training (paper §4: LSTM 200 → LSTM 100 → dense ReLU →
sigmoid, dropout between layers). :meth:`Net.export` gives the weights the numpy runtime
(:mod:`companion.lstm`) runs; the two agree to 1e-5 (tests/test_detector.py).
"""

from __future__ import annotations

import itertools
from typing import cast

import numpy as np
import torch
from torch import nn

from companion.lstm import LayerWeights, NetworkWeights
from companion.model import Architecture

__all__ = ["Net"]


class Net(nn.Module):
    def __init__(self, n_inputs: int, arch: Architecture) -> None:
        super().__init__()
        self.arch = arch
        sizes = (n_inputs, *arch.lstm)
        self.lstms = nn.ModuleList(nn.LSTM(a, b, batch_first=True) for a, b in itertools.pairwise(sizes))
        self.drop = nn.Dropout(arch.dropout)
        self.dense = nn.Linear(sizes[-1], arch.dense)
        self.out = nn.Linear(arch.dense, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (batch, steps, inputs) from zero state → logits (batch, steps)."""
        h = x
        for lstm in self.lstms:
            h, _ = lstm(h)
            h = self.drop(h)
        h = torch.relu(self.dense(h))
        h = self.drop(h)
        return self.out(h).squeeze(-1)  # type: ignore[no-any-return]

    def export(self) -> NetworkWeights:
        """The weights in the runtime's layout (torch's gate order, the two biases summed)."""
        def a(t: torch.Tensor) -> np.ndarray:
            return t.detach().cpu().numpy().astype(np.float32).copy()

        layers = []
        for m in self.lstms:
            assert isinstance(m, nn.LSTM)
            w_ih, w_hh = cast(torch.Tensor, m.weight_ih_l0), cast(torch.Tensor, m.weight_hh_l0)
            b_ih, b_hh = cast(torch.Tensor, m.bias_ih_l0), cast(torch.Tensor, m.bias_hh_l0)
            layers.append(LayerWeights(a(w_ih), a(w_hh), a(b_ih + b_hh)))
        return NetworkWeights(tuple(layers), a(self.dense.weight), a(self.dense.bias), a(self.out.weight),
                              a(self.out.bias))
