"""The detector network run by onnxruntime: the same weights, whole chunks in one call.

:class:`~companion.lstm.StreamingLstm` steps the recurrence in numpy, about twenty numpy calls
a step; onnxruntime's LSTM kernel runs a whole chunk of steps in C++ in one call. Measured on
this project's 2-core machine, single-threaded, the paper's network (3 → 200 → 100 → 50 → 1):
a chunk of 60 steps 24 µs a step against numpy's 62, a pull's chunk of 5 steps 287 µs against
450, but one step 177 µs against 138 (onnxruntime's cost per call). So
:class:`~companion.lstm.StreamingLstm` hands chunks of :data:`MIN_STEPS` steps or more to
:class:`OrtNetwork` and keeps the others; both read and write the same state.

The graph is built from :class:`~companion.lstm.NetworkWeights` when a model is loaded, so the
safetensors file stays the only copy of the weights: one ONNX ``LSTM`` node a layer (the gates
reordered from torch's i, f, g, o to ONNX's i, o, f, c; torch's one bias as ``Wb``, ``Rb``
zero), a ``MatMul`` + ``Add`` + ``Relu`` dense layer and a ``MatMul`` + ``Add`` + ``Sigmoid``
output. Its ``ModelProto`` is written here in protobuf's wire format (:func:`model_bytes`,
some sixty lines) rather than with the ``onnx`` package, whose import alone takes 2.6 s and
18 MB here: more than the service's whole start-up budget. The tests parse these bytes with
``onnx`` and run its checker.

onnxruntime's telemetry (1.29 and later) is turned off before it is imported
(``ORT_DISABLE_TELEMETRY=1``, unless the environment sets it).

Optional: where onnxruntime is not installed (it has no wheel for 32-bit ARM) or cannot run the
graph, :func:`session_for` says why and the numpy path runs every chunk, with the same outputs
to 1e-6.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from companion.lstm import NetworkWeights

__all__ = ["MIN_STEPS", "OrtNetwork", "model_bytes", "session_for"]

MIN_STEPS = 3
"""Chunks of at least this many steps go to onnxruntime (fewer: numpy is cheaper per call)."""

OPSET = 14  # LSTM-14 (the layout attribute), Squeeze-13 (axes as an input)
IR_VERSION = 7  # onnxruntime reads IR 3 and newer; 7 is the IR of opsets 12 to 14

# ONNX enums (onnx.proto): TensorProto.DataType, AttributeProto.AttributeType
_FLOAT, _INT64 = 1, 7
_ATTR_INT = 2


# ----------------------------------------------------------------------------- protobuf wire


def _varint(n: int) -> bytes:
    out = bytearray()
    n &= (1 << 64) - 1  # int64 fields: negative values as their 64-bit two's complement
    while True:
        b, n = n & 0x7F, n >> 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _int(field: int, n: int) -> bytes:
    return _varint(field << 3) + _varint(n)


def _bytes(field: int, data: bytes | str) -> bytes:
    raw = data.encode() if isinstance(data, str) else data
    return _varint(field << 3 | 2) + _varint(len(raw)) + raw


def _tensor(name: str, a: NDArray[np.generic]) -> bytes:
    """TensorProto: dims (1), data_type (2), name (8), raw_data (9, little-endian)."""
    kind = {np.dtype(np.float32): _FLOAT, np.dtype(np.int64): _INT64}[a.dtype]
    raw = np.ascontiguousarray(a, a.dtype.newbyteorder("<")).tobytes()
    return b"".join(_int(1, d) for d in a.shape) + _int(2, kind) + _bytes(8, name) + _bytes(9, raw)


def _value_info(name: str, dims: Sequence[int | str]) -> bytes:
    """ValueInfoProto (1 name, 2 type) of a float tensor; a str dim is symbolic (dim_param)."""
    dim = b"".join(_bytes(1, _bytes(2, d) if isinstance(d, str) else _int(1, d)) for d in dims)
    tensor_type = _int(1, _FLOAT) + _bytes(2, dim)  # TypeProto.Tensor: elem_type, shape
    return _bytes(1, name) + _bytes(2, _bytes(1, tensor_type))


def _node(op: str, inputs: Sequence[str], outputs: Sequence[str], **ints: int) -> bytes:
    """NodeProto: input (1), output (2), op_type (4), attribute (5: name 1, i 3, type 20)."""
    attrs = b"".join(_bytes(5, _bytes(1, k) + _int(3, v) + _int(20, _ATTR_INT)) for k, v in ints.items())
    return (b"".join(_bytes(1, s) for s in inputs) + b"".join(_bytes(2, s) for s in outputs)
            + _bytes(4, op) + attrs)


def _onnx_gates(a: NDArray[np.float32], hidden: int) -> NDArray[np.float32]:
    """Rows in torch's gate order i, f, g, o → ONNX's i, o, f, c."""
    i, f, g, o = (a[k * hidden:(k + 1) * hidden] for k in range(4))
    return np.concatenate([i, o, f, g])


def model_bytes(weights: NetworkWeights) -> bytes:
    """The network as a serialised ONNX ``ModelProto``.

    Inputs: ``x`` (T × 1 × inputs) and per layer ``h<k>``, ``c<k>`` (1 × 1 × hidden, the
    state before the chunk). Outputs: ``p`` (T × 1 × 1) and ``h<k>_out``, ``c<k>_out`` (the
    state after it).
    """
    w = weights.astype(np.float32)
    nodes, inits = [], []
    inputs = [_value_info("x", ["T", 1, w.n_inputs])]
    outputs = [_value_info("p", ["T", 1, 1])]
    seq = "x"
    inits.append(_tensor("axis1", np.array([1], np.int64)))
    for k, lw in enumerate(w.layers):
        hid = lw.hidden
        inits += [_tensor(f"W{k}", _onnx_gates(lw.weight_ih, hid)[None]),
                  _tensor(f"R{k}", _onnx_gates(lw.weight_hh, hid)[None]),
                  _tensor(f"B{k}", np.concatenate([_onnx_gates(lw.bias, hid),
                                                   np.zeros(4 * hid, np.float32)])[None])]
        inputs += [_value_info(f"h{k}", [1, 1, hid]), _value_info(f"c{k}", [1, 1, hid])]
        outputs += [_value_info(f"h{k}_out", [1, 1, hid]), _value_info(f"c{k}_out", [1, 1, hid])]
        nodes.append(_node("LSTM", [seq, f"W{k}", f"R{k}", f"B{k}", "", f"h{k}", f"c{k}"],
                           [f"Y{k}", f"h{k}_out", f"c{k}_out"], hidden_size=hid))
        nodes.append(_node("Squeeze", [f"Y{k}", "axis1"], [f"S{k}"]))  # T × 1 × 1 × H → T × 1 × H
        seq = f"S{k}"
    inits += [_tensor("Wd", np.ascontiguousarray(w.dense_weight.T)), _tensor("bd", w.dense_bias),
              _tensor("Wo", np.ascontiguousarray(w.out_weight.T)), _tensor("bo", w.out_bias)]
    nodes += [_node("MatMul", [seq, "Wd"], ["d0"]), _node("Add", ["d0", "bd"], ["d1"]),
              _node("Relu", ["d1"], ["d2"]), _node("MatMul", ["d2", "Wo"], ["o0"]),
              _node("Add", ["o0", "bo"], ["o1"]), _node("Sigmoid", ["o1"], ["p"])]
    graph = (b"".join(_bytes(1, n) for n in nodes) + _bytes(2, "detector")
             + b"".join(_bytes(5, t) for t in inits) + b"".join(_bytes(11, v) for v in inputs)
             + b"".join(_bytes(12, v) for v in outputs))
    opset = _bytes(1, "") + _int(2, OPSET)  # OperatorSetIdProto: the default domain
    return (_int(1, IR_VERSION) + _bytes(2, "handover-companion") + _bytes(7, graph)
            + _bytes(8, opset))


# ----------------------------------------------------------------------------- the session


class OrtNetwork:
    """An onnxruntime session of the network; :meth:`run` reads and writes the state given."""

    def __init__(self, session: object, layers: int) -> None:
        self._session = session
        self._run = session.run  # type: ignore[attr-defined]
        self._state_names = [f"{v}{k}" for k in range(layers) for v in ("h", "c")]
        self._out_names = ["p"] + [f"{n}_out" for n in self._state_names]

    def run(self, x: NDArray[np.float32], h: list[NDArray[np.float32]],
            c: list[NDArray[np.float32]]) -> NDArray[np.float32]:
        """P for a chunk ``x`` (n × inputs, float32), from the state ``h``, ``c`` (one vector
        per layer), which is overwritten with the state after the chunk."""
        feeds = {"x": x[:, None, :]}
        state = [v for pair in zip(h, c, strict=True) for v in pair]
        for name, v in zip(self._state_names, state, strict=True):
            feeds[name] = v.reshape(1, 1, -1)
        got = self._run(self._out_names, feeds)
        for v, new in zip(state, got[1:], strict=True):
            v[:] = new.reshape(-1)
        p: NDArray[np.float32] = got[0].reshape(-1)
        return p


def session_for(weights: NetworkWeights) -> tuple[OrtNetwork | None, str]:
    """An :class:`OrtNetwork` for ``weights``, single-threaded, and the runtime in words; None
    and the reason where onnxruntime is not installed or cannot run the graph."""
    # onnxruntime 1.29+ starts Microsoft's telemetry on import (a device id written under
    # ~/.cache/Microsoft, events uploaded): nothing a flight computer should do, and its chown
    # is outside the systemd unit's SystemCallFilter. Off unless the environment says otherwise
    os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")
    try:
        import onnxruntime as ort
    except ImportError:
        return None, "numpy (onnxruntime is not installed)"
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1  # one core: the service's budget, and the bench's rule
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    # no memory arena (in a bare process 5 MB a session instead of 14, one session a model); a
    # pull's chunk runs as fast, a replay's long chunk about 7 % slower
    opts.enable_cpu_mem_arena = False
    opts.enable_mem_pattern = False
    opts.log_severity_level = 3  # errors only: its warnings would go to stderr, not our log
    try:
        session = ort.InferenceSession(model_bytes(weights), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # whatever the runtime cannot do, numpy still can: say why
        return None, f"numpy (onnxruntime {ort.__version__} could not load the network: {exc})"
    runtime = f"onnxruntime {ort.__version__} for chunks of {MIN_STEPS}+ steps"
    return OrtNetwork(session, len(weights.layers)), runtime
