"""The detector network's forward pass in numpy: a stateful LSTM stack, one step or a chunk.

The network is the paper's (§4): LSTM layers (200 → 100 units), a dense ReLU layer, one
sigmoid output. The weights are torch's layout (:class:`torch.nn.LSTM`): per layer
``weight_ih`` (4H × in), ``weight_hh`` (4H × H) and one bias (``bias_ih + bias_hh``, 4H), the
gates stacked in torch's order input, forget, cell, output. Per step, with x the input and
(h, c) the state::

    z = W_ih x + W_hh h + b;   i, f, g, o = σ(z_i), σ(z_f), tanh(z_g), σ(z_o)
    c ← f c + i g;             h ← o tanh(c)

:meth:`StreamingLstm.run` takes a chunk of samples and does the non-recurrent work (the input
projections of each layer, the dense layers) as one matrix product per chunk; only
``W_hh h`` is step by step. Its output is the same as stepping one sample at a time. The rows
of the σ gates (i, f, o) are stored halved, so that one ``tanh`` over z gives every gate
(σ(z) = (1 + tanh(z/2)) / 2; halving is exact in floating point), and each step works in
preallocated buffers: a step is one matrix-vector product and ten array operations per layer
(bench/pipeline.py times it).

Chunks of :data:`companion.onnxnet.MIN_STEPS` steps or more go to onnxruntime where it is
installed (:mod:`companion.onnxnet`: the same network built from the same weights, 2.5× faster
a step on a long chunk, 1.6× on a pull's five steps); both read and write the one state, so a
chunk may go either way. ``runtime="numpy"`` keeps every chunk in numpy. No torch, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from companion.onnxnet import OrtNetwork

Array = NDArray[np.floating]

__all__ = ["RUNTIMES", "LayerWeights", "NetworkWeights", "Runtime", "StreamingLstm"]


@dataclass(frozen=True, slots=True)
class LayerWeights:
    """One LSTM layer in torch's layout (gates i, f, g, o)."""

    weight_ih: Array  # (4H, in)
    weight_hh: Array  # (4H, H)
    bias: Array  # (4H,)

    @property
    def hidden(self) -> int:
        return int(self.weight_hh.shape[1])


@dataclass(frozen=True, slots=True)
class NetworkWeights:
    """The whole network: LSTM layers, then a dense ReLU layer, then one sigmoid output."""

    layers: tuple[LayerWeights, ...]
    dense_weight: Array  # (D, H_last)
    dense_bias: Array  # (D,)
    out_weight: Array  # (1, D)
    out_bias: Array  # (1,)

    @property
    def n_inputs(self) -> int:
        return int(self.layers[0].weight_ih.shape[1])

    def astype(self, dtype: type[np.floating] | np.dtype[np.floating]) -> NetworkWeights:
        def c(a: Array) -> Array:
            return np.ascontiguousarray(a, dtype=dtype)

        return NetworkWeights(
            tuple(LayerWeights(c(w.weight_ih), c(w.weight_hh), c(w.bias)) for w in self.layers),
            c(self.dense_weight), c(self.dense_bias), c(self.out_weight), c(self.out_bias))


def _sigmoid(z: Array) -> Array:
    # tanh form: no overflow warnings for large |z|, same value as 1 / (1 + e^-z)
    out: Array = 0.5 * (1.0 + np.tanh(0.5 * z))
    return out


Runtime = Literal["auto", "numpy"]
RUNTIMES: tuple[Runtime, ...] = ("auto", "numpy")
"""The values of ``runtime`` (the command lines' ``--network``)."""


class StreamingLstm:
    """The network with its state carried from call to call; :meth:`reset` zeroes it.

    ``runtime``: ``"auto"`` (long chunks in onnxruntime where it is installed and the dtype is
    float32, the others in numpy; :attr:`runtime` says which) or ``"numpy"`` (every chunk)."""

    def __init__(self, weights: NetworkWeights, dtype: type[np.floating] = np.float32,
                 runtime: Runtime = "auto") -> None:
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime {runtime!r}: expected one of {', '.join(RUNTIMES)}")
        self.dtype = np.dtype(dtype)
        self.w = weights.astype(self.dtype)
        # transposed copies, so that a chunk (n × in) multiplies from the left, with the rows
        # of the σ gates halved: tanh(z) then gives tanh(z_g) and 2σ(z_ifo) − 1
        halves = [_gate_scale(lw.hidden, self.dtype) for lw in self.w.layers]
        self._wih_t = [np.ascontiguousarray((lw.weight_ih * s[:, None]).T)
                       for lw, s in zip(self.w.layers, halves, strict=True)]
        self._whh_t = [np.ascontiguousarray((lw.weight_hh * s[:, None]).T)
                       for lw, s in zip(self.w.layers, halves, strict=True)]
        self._bias = [lw.bias * s for lw, s in zip(self.w.layers, halves, strict=True)]
        self._dense_t = np.ascontiguousarray(self.w.dense_weight.T)
        self._out_t = np.ascontiguousarray(self.w.out_weight.T)
        self.h = [np.zeros(lw.hidden, self.dtype) for lw in self.w.layers]
        self.c = [np.zeros(lw.hidden, self.dtype) for lw in self.w.layers]
        self._ort: OrtNetwork | None = None
        self._min_ort = 0
        #: which runtime runs the chunks, in words (for the log and the bench)
        self.runtime = "numpy"
        if runtime == "auto" and self.dtype == np.float32:
            from companion import onnxnet  # imported here: it imports this module

            self._ort, self.runtime = onnxnet.session_for(self.w)
            self._min_ort = onnxnet.MIN_STEPS

    @property
    def n_inputs(self) -> int:
        return self.w.n_inputs

    def reset(self) -> None:
        """Zero the state (the paper resets it when the drone hovers, waiting)."""
        for h, c in zip(self.h, self.c, strict=True):
            h.fill(0.0)
            c.fill(0.0)

    def step(self, x: Array) -> float:
        """One sample (``n_inputs`` values) in, the probability out."""
        return float(self.run(np.asarray(x, self.dtype).reshape(1, -1))[0])

    def run(self, x: Array) -> Array:
        """A chunk of samples (n × ``n_inputs``) in order; one probability per sample."""
        seq = np.asarray(x, self.dtype)
        if seq.ndim != 2 or seq.shape[1] != self.n_inputs:
            raise ValueError(f"expected samples of shape (n, {self.n_inputs}), got {seq.shape}")
        if self._ort is not None and seq.shape[0] >= self._min_ort:
            return self._ort.run(np.ascontiguousarray(seq), self.h, self.c)
        for layer in range(len(self.w.layers)):
            seq = self._layer(layer, seq)
        dense = np.maximum(seq @ self._dense_t + self.w.dense_bias, 0.0)
        p: Array = _sigmoid(dense @ self._out_t + self.w.out_bias)[:, 0]
        return p

    def _layer(self, layer: int, seq: Array) -> Array:
        """One LSTM layer over a chunk (n × in) → its outputs h (n × H), the state carried."""
        hidden = self.w.layers[layer].hidden
        whh_t = self._whh_t[layer]
        zx = seq @ self._wih_t[layer]  # (n, 4H): the input projection of the whole chunk
        zx += self._bias[layer]
        out = np.empty((seq.shape[0], hidden), self.dtype)
        z = np.empty(4 * hidden, self.dtype)  # tanh of the pre-activations
        a = np.empty(4 * hidden, self.dtype)  # (1 + z) / 2: the σ gates
        ig = np.empty(hidden, self.dtype)
        i, f, o = a[:hidden], a[hidden:2 * hidden], a[3 * hidden:]
        g = z[2 * hidden:3 * hidden]
        h, c = self.h[layer], self.c[layer]
        matmul, add, multiply, tanh = np.matmul, np.add, np.multiply, np.tanh
        for k in range(seq.shape[0]):
            matmul(h, whh_t, out=z)
            add(z, zx[k], out=z)
            tanh(z, out=z)
            multiply(z, 0.5, out=a)
            add(a, 0.5, out=a)
            multiply(c, f, out=c)  # c ← f c + i g
            multiply(i, g, out=ig)
            add(c, ig, out=c)
            h = out[k]
            tanh(c, out=h)  # h ← o tanh(c)
            multiply(h, o, out=h)
        if seq.shape[0]:
            self.h[layer][:] = h
        return out


def _gate_scale(hidden: int, dtype: np.dtype[np.floating]) -> Array:
    """½ for the rows of the σ gates (i, f, o), 1 for the cell gate g (torch's order i, f, g, o)."""
    s = np.full(4 * hidden, 0.5, dtype)
    s[2 * hidden:3 * hidden] = 1.0
    return s
