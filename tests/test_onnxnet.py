"""The network in onnxruntime: the graph is valid ONNX, the same P as torch, the state shared with
numpy, and numpy alone where onnxruntime is missing or fails."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion import onnxnet
from companion.lstm import StreamingLstm
from companion.model import Architecture, load_model

ort = pytest.importorskip("onnxruntime")
torch = pytest.importorskip("torch")

from nets import saturating_net as _net  # noqa: E402
from nets import torch_p as _torch_p  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _chunks(n: int, seed: int) -> list[tuple[int, int]]:
    """Cuts of 0..n in chunks of 1 to 12 steps: both sides of MIN_STEPS, in random order."""
    rng, cuts, a = np.random.default_rng(seed), [], 0
    while a < n:
        b = min(n, a + int(rng.integers(1, 13)))
        cuts.append((a, b))
        a = b
    return cuts


def test_the_graph_is_valid_onnx_holding_the_weights_in_onnx_gate_order() -> None:
    onnx = pytest.importorskip("onnx")
    from onnx import numpy_helper

    weights = load_model(ROOT / "models" / "sdp").weights
    model = onnx.load_from_string(onnxnet.model_bytes(weights))
    onnx.checker.check_model(model, full_check=True)  # shapes inferred through every node
    inits = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    lw, hid = weights.layers[0], weights.layers[0].hidden
    gate = {name: lw.weight_hh[k * hid:(k + 1) * hid] for k, name in enumerate("ifgo")}
    r0 = inits["R0"][0]  # ONNX's order: i, o, f, c (c: torch's g)
    for k, name in enumerate("iofg"):
        assert np.array_equal(r0[k * hid:(k + 1) * hid], gate[name].astype(np.float32))
    # Rb is zero: torch's one bias is Wb
    assert np.array_equal(inits["B0"][0, 4 * hid:], np.zeros(4 * hid, np.float32))
    assert [n.op_type for n in model.graph.node].count("LSTM") == len(weights.layers)


def test_onnxruntime_gives_torch_s_probabilities_in_chunks_of_any_size_sharing_numpy_s_state() -> None:
    net = _net(3, Architecture((200, 100), 50, 0.2))  # the paper's network
    x = np.random.default_rng(1).normal(0.0, 1.5, (700, 3))
    want = _torch_p(net, x)
    lstm = StreamingLstm(net.export())
    assert lstm.runtime.startswith("onnxruntime")
    cuts = _chunks(len(x), seed=2)
    assert {b - a >= onnxnet.MIN_STEPS for a, b in cuts} == {True, False}  # both runtimes ran
    got = np.concatenate([lstm.run(x[a:b]) for a, b in cuts])
    assert np.max(np.abs(got - want)) < 1e-5
    assert want.std() > 0.01  # the output moves: the comparison is not between constants
    numpy_only = StreamingLstm(net.export(), runtime="numpy")
    assert numpy_only.runtime == "numpy"
    ref = numpy_only.run(x)
    for a, b in zip(lstm.h + lstm.c, numpy_only.h + numpy_only.c, strict=True):
        assert np.allclose(a, b, atol=1e-4)  # the state after the last chunk, as numpy's
    assert np.max(np.abs(got - ref)) < 1e-5


@pytest.mark.parametrize("sizes", [(16,), (12, 8, 6)])
def test_any_number_of_layers_runs_in_onnxruntime_as_in_torch(sizes: tuple[int, ...]) -> None:
    net = _net(4, Architecture(sizes, 5, 0.0), seed=7)
    x = np.random.default_rng(8).normal(0.0, 2.0, (90, 4))
    lstm = StreamingLstm(net.export())
    assert lstm.runtime.startswith("onnxruntime")
    got = np.concatenate([lstm.run(x[a:b]) for a, b in _chunks(len(x), seed=9)])
    assert np.max(np.abs(got - _torch_p(net, x))) < 1e-5


def test_a_reset_zeroes_the_state_onnxruntime_reads() -> None:
    lstm = StreamingLstm(_net(3, Architecture((200, 100), 50, 0.2), seed=3).export())
    x = np.random.default_rng(4).normal(0.0, 1.5, (40, 3)).astype(np.float32)
    first = lstm.run(x)
    assert first.std() > 1e-3  # P moves: a reset that failed would show
    assert not np.allclose(lstm.run(x), first)  # the state carried over
    lstm.reset()
    assert np.allclose(lstm.run(x), first, atol=1e-6)


def test_a_graph_onnxruntime_cannot_load_leaves_numpy_to_run_it_and_says_why(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(onnxnet, "model_bytes", lambda w: b"\x08\x07garbage")
    net = _net(3, Architecture((8,), 4, 0.0))
    lstm = StreamingLstm(net.export())
    assert lstm.runtime.startswith("numpy (onnxruntime") and "could not load" in lstm.runtime
    x = np.random.default_rng(6).normal(size=(30, 3))
    assert np.max(np.abs(lstm.run(x) - _torch_p(net, x))) < 1e-5


def test_replay_gives_the_same_detections_whatever_runs_the_network_and_leaves_home_alone(
        tmp_path: Path) -> None:
    # numpy where onnxruntime cannot be imported (a board without its wheel: 32-bit ARM) or where
    # --network numpy asks for it; onnxruntime otherwise, with its telemetry off (no device id
    # written under the home folder)
    from companion.profile import load_profile
    from companion.sim.scenarios import simulate
    from companion.sim.tlogfile import write_tlog

    log = tmp_path / "pull.tlog"
    write_tlog(simulate(load_profile(ROOT / "airframes" / "f550-hexa.yaml"), "sdp", 3, duration_s=12), log)
    code = ("import sys\n"
            "if sys.argv[1] == 'blocked':\n"
            "    class NotInstalled:\n"
            "        @staticmethod\n"
            "        def find_spec(name, path=None, target=None):\n"
            "            if name.split('.')[0] == 'onnxruntime':\n"
            "                raise ModuleNotFoundError(f'No module named {name!r}')\n"
            "    sys.meta_path.insert(0, NotInstalled)\n"
            "from companion.cli import main\n"
            "sys.exit(main(sys.argv[2:]))\n")
    args = ["replay", str(log), "--airframe", str(ROOT / "airframes" / "f550-hexa.yaml"),
            "--model", str(ROOT / "models" / "sdp")]
    runs = {"blocked": ("blocked", *args), "auto": ("installed", *args),
            "numpy": ("installed", *args, "--network", "numpy")}
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ORT_")} | {"HOME": str(home)}
    out: dict[str, list[dict[str, object]]] = {}
    for name, argv in runs.items():
        r = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True,
                           timeout=120, check=False, env=env)
        assert r.returncode == 0, r.stderr
        out[name] = [json.loads(ln) for ln in r.stdout.splitlines() if ln.startswith("{")]
    network = {name: events[-1]["network"] for name, events in out.items()}
    assert network["blocked"] == {"sdp": "numpy (onnxruntime is not installed)"}
    assert network["numpy"] == {"sdp": "numpy"}
    assert str(network["auto"]["sdp"]).startswith("onnxruntime")  # type: ignore[index]
    times = {name: [e["time_boot_ms"] for e in events if e["event"] == "detection"]
             for name, events in out.items()}
    assert len(times["auto"]) >= 1 and times["blocked"] == times["auto"] == times["numpy"]
    assert [str(p.relative_to(home)) for p in home.rglob("*")] == []
