"""Torch detector networks for the network tests (imported after ``pytest.importorskip("torch")``)."""

from __future__ import annotations

import numpy as np
import torch

from companion.model import Architecture
from companion.train.net import Net


def saturating_net(n_in: int, arch: Architecture, seed: int = 0) -> Net:
    """A network with its weights at twice the default init, so that the gates saturate sometimes."""
    torch.manual_seed(seed)
    net = Net(n_in, arch)
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(2.0)
    return net.eval()


def torch_p(net: Net, x: np.ndarray) -> np.ndarray:
    """P of torch's whole-sequence forward pass over ``x`` (steps × inputs)."""
    with torch.no_grad():
        out: np.ndarray = torch.sigmoid(net(torch.from_numpy(x[None].astype(np.float32))))[0].numpy()
    return out
