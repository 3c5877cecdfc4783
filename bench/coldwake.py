"""What a pause costs on this machine: the same work timed back to back, and right after the
process slept (or busy-waited) 5 ms and 45 ms, as the live service's wake-ups run it.

    .venv/bin/python bench/coldwake.py [--calls 200] [--model models/sdp]

The live service sleeps between wake-ups (a paced read every ~50 ms, a few short ones between),
so each wake-up's work starts with whatever the pause left in the caches. Offline benchmarks
(bench/pipeline.py) run the same work back to back. This script measures the gap directly,
single-threaded, for:

* a pure-Python loop (3,000 additions: the interpreter alone, almost no data);
* 100 numpy reductions of a 1,000-float array (numpy's per-call overhead);
* parsing one telemetry datagram (``Parser.feed``, one frame);
* the detector network on a chunk of 5 steps, as a hover pull runs it (onnxruntime where
  installed) and on 1 step (numpy), as a pull above the threshold runs it;
* one whole :class:`~companion.interaction.DetectionPath` pull of 5 detector steps (50 TID
  ticks of a simulated f550-hexa hover at 250/50/250 Hz, a fresh one per call).

Each figure is the median wall time of ``--calls`` calls (CPU time is the same here: nothing
waits), the pauses taken in turn, call after call. "sleep" pauses with ``time.sleep``;
"busy-wait" spins on the clock for the same time without leaving the CPU. Where the ratio to
back to back is well above 1, a live wake-up does the same work slower than any offline figure
says; where busy-waiting is as slow as sleeping, it is not the idle state but what else ran on
the core (a virtual machine's neighbours) that took the caches, and no waiting strategy of ours
gets it back.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported

import argparse  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from companion.cli import _default_base  # noqa: E402
from companion.interaction import DetectionPath  # noqa: E402
from companion.link import Parser, encode  # noqa: E402
from companion.lstm import StreamingLstm  # noqa: E402
from companion.messages import Attitude, Received  # noqa: E402
from companion.model import load_model  # noqa: E402
from companion.profile import load_profile  # noqa: E402
from companion.sim import simulate  # noqa: E402

PAUSES = (("back to back", 0.0, False), ("sleep 5 ms", 0.005, False), ("sleep 45 ms", 0.045, False),
          ("busy-wait 45 ms", 0.045, True))


def timed(work: Callable[[], object], calls: int,
          before: Callable[[], object] | None = None) -> list[float]:
    """Median µs of ``work`` after each of :data:`PAUSES`, the pauses taken in turn call after
    call (a slow spell of the machine then weighs on every column alike); ``before``, untimed,
    runs ahead of each pause."""
    got: list[list[int]] = [[] for _ in PAUSES]
    for _ in range(calls):
        for k, (_, pause_s, busy) in enumerate(PAUSES):
            if before is not None:
                before()
            if busy:
                end = time.perf_counter() + pause_s
                while time.perf_counter() < end:
                    pass
            elif pause_s:
                time.sleep(pause_s)
            t = time.perf_counter_ns()
            work()
            got[k].append(time.perf_counter_ns() - t)
    return [statistics.median(g) / 1e3 for g in got]


def _python_loop() -> int:
    s = 0
    for i in range(3000):
        s += i
    return s


def _pulls(model_dir: str, calls: int) -> tuple[Callable[[], object], Callable[[], object]]:
    """(one pull of 5 steps, what readies the next one), from a simulated hover."""
    air = load_profile(ROOT / "airframes" / "f550-hexa.yaml")
    base = load_profile(ROOT / _default_base())
    model = load_model(model_dir)
    # the hover's pulls come every 50 ms: enough flight for a warm-up of 5 s and then `calls`
    seconds = 6.0 + 0.05 * calls * len(PAUSES) + 2.0
    msgs = iter([Received(1, 1, m) for _, m in simulate(air, "hover", 1, duration_s=seconds).messages])
    path = DetectionPath(air, base, [model])
    t_warm = None

    def ready() -> None:
        nonlocal t_warm
        for rx in msgs:
            path.push(rx)
            if path.pull_due():
                if t_warm is not None:
                    return
                path.pull()  # the first 5 s: hover declared, the detector running
                if path.hovering and path.declared_at_us is not None:
                    t_warm = path.declared_at_us
        raise SystemExit("the simulated hover is too short for --calls")

    return path.pull, ready


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--model", default=str(ROOT / "models" / "sdp"))
    args = ap.parse_args()

    model = load_model(args.model)
    net = StreamingLstm(model.weights, np.float32)
    five = np.random.default_rng(0).normal(size=(5, net.n_inputs)).astype(np.float32)
    one = five[:1]
    numpy_net = StreamingLstm(model.weights, np.float32, runtime="numpy")
    small = np.random.default_rng(1).random(1000)
    frame = encode(Attitude(1000, 0.01, -0.02, 1.5, 0.001, 0.002, 0.003), system_id=1, component_id=1, seq=0)
    parser = Parser()
    pull, ready = _pulls(args.model, args.calls)
    rows: list[tuple[str, Callable[[], object], Callable[[], object] | None]] = [
        ("pure-Python loop (3,000 additions)", _python_loop, None),
        ("100 numpy reductions (1,000 floats)", lambda: [small.sum() for _ in range(100)], None),
        ("parse one datagram (Parser.feed)", lambda: parser.feed(frame), None),
        (f"network, 5 steps ({net.runtime.split(' for ')[0]})", lambda: net.run(five), None),
        ("network, 1 step (numpy)", lambda: numpy_net.run(one), None),
        ("DetectionPath.pull, 5 steps (50 ticks)", pull, ready),
    ]
    print(f"{platform.node()}: {platform.processor() or platform.machine()}, Python "
          f"{platform.python_version()}, numpy {np.__version__}; median of {args.calls} calls, µs")
    head = "".join(f"{name:>17s}" for name, _, _ in PAUSES)
    print(f"{'work':42s}{head}{'45 ms sleep / b2b':>19s}")
    for label, work, before in rows:
        cells = timed(work, args.calls, before)
        print(f"{label:42s}" + "".join(f"{c:17.1f}" for c in cells) + f"{cells[2] / cells[0]:18.2f}×",
              flush=True)


if __name__ == "__main__":
    main()
