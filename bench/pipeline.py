"""What the detection path costs per TID sample, stage by stage, and the network beside torch.

    .venv/bin/python bench/pipeline.py [--seconds 60] [--repeats 5] [--model models/sdp] [--profile]

Single-threaded: OMP/OpenBLAS/MKL threads (set before numpy is imported) and torch's set to 1.
A simulated SDP flight (f550-hexa, three pulls) is written as a tlog in a temporary folder;
simulation and model loading are not timed. Every figure is the median over ``--repeats``
runs, after one warm-up run that is not counted, divided by the flight's TID samples (1 kHz).

Table 1, the stages, run the way ``companion replay`` runs them (records pushed, a pull every
:data:`companion.replay.CHUNK` records): tlog read + parse (bytes → Received), the aligner
(push, pull), hover latch, features, TID, the detector (block means, normalisation + LSTM,
decision) and the glue between them. The stages are timed per call (a chunk of pushes, a pull,
a batch, a segment), so the timers cost nothing that shows. Then the whole
:func:`companion.replay.replay` from the file, untimed inside (the reference for the shares;
"replay loop" is what it spends beyond the stages), and ``companion replay`` end to end
in-process (its ``main``: loading the profiles and the model, one JSON line per event), as ×
real time.

Table 2, ways of running the same network (the model's weights) on the same normalised
inputs: ours (one step per 10 TID samples, in the chunks the pulls give: onnxruntime for chunks
of 3+ steps, numpy below, as the product runs it), numpy alone on the same chunks, numpy one
step per call, torch eager ``nn.LSTM`` one step per call with the state carried (fed our
block means; and at 1 kHz, one step per TID sample: the naive way to run the paper's network),
torch fed our chunks. Per TID sample is the time for the flight's steps over its TID samples
(one step per TID sample at 1 kHz); the ratios are theirs over our detector's (table 1) per
TID sample, and theirs over our LSTM's per step. numpy and torch are compared on the same
inputs (max |ΔP|).

Last, ``companion replay`` as a separate process, single-threaded and with the thread
settings of the environment the bench was started in (× real time as its summary reports it).

``--profile`` adds cProfile's top 10 functions (by own time) of one ``replay``.
"""

from __future__ import annotations

import os

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
for _var in THREAD_VARS:
    os.environ[_var] = "1"  # before numpy (and torch) are imported

import argparse  # noqa: E402
import contextlib  # noqa: E402
import cProfile  # noqa: E402
import functools  # noqa: E402
import gc  # noqa: E402
import io  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import pstats  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from companion import cli, features  # noqa: E402
from companion.detector import Segment, Steps  # noqa: E402
from companion.interaction import DetectionPath  # noqa: E402
from companion.lstm import NetworkWeights, Runtime, StreamingLstm  # noqa: E402
from companion.model import Model, load_model  # noqa: E402
from companion.pipeline import FeatureBatch, FeaturePipeline, to_tid  # noqa: E402
from companion.profile import Profile, load_profile  # noqa: E402
from companion.replay import CHUNK, replay  # noqa: E402
from companion.resample import AlignedBatch  # noqa: E402
from companion.sim.scenarios import simulate  # noqa: E402
from companion.sim.tlogfile import write_tlog  # noqa: E402
from companion.tlog import TlogRecord, read_tlog  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
AIRFRAME = ROOT / "airframes" / "f550-hexa.yaml"
BASE = ROOT / "airframes" / "qdrone-base.yaml"
SEED = 7

Array = NDArray[np.float64]
Chunks = list[tuple[Array, bool]]  # (normalised inputs (n × features), reset the state first)
Way = Callable[[Any, Chunks], tuple[Array, float, int]]  # → (P, seconds, steps)


# --------------------------------------------------------------------------- table 1: the stages


class Clock:
    """Seconds and calls accumulated per key."""

    def __init__(self) -> None:
        self.s: dict[str, float] = defaultdict(float)
        self.n: dict[str, int] = defaultdict(int)

    def wrap(self, key: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.s[key] += time.perf_counter() - t0
                self.n[key] += 1
        return timed

    @contextlib.contextmanager
    def part(self, key: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.s[key] += time.perf_counter() - t0


class TimedPipeline(FeaturePipeline):
    """The feature pipeline with its features and its TID timed apart (``_process`` as it is)."""

    clock: Clock

    def _process(self, batch: AlignedBatch, refs: features.References) -> FeatureBatch:
        with self.clock.part("features"):
            phys = features.compute(batch, refs, self.airframe.motors, self._physical)
        with self.clock.part("tid"):
            tid = to_tid(self.transform, phys, refs, self._armed, self._tid_names)
        return FeatureBatch(batch.time_us, phys, tid, batch.segment_start)


def timed_path(air: Profile, base: Profile, models: list[Model], clock: Clock) -> DetectionPath:
    """A DetectionPath whose stages add their time to ``clock``."""
    path = DetectionPath(air, base, models)
    old = path.pipeline
    pipe = TimedPipeline(air, base, old.rate_hz, dict(old.variants), tid_features=path.features)
    pipe.clock = clock
    pipe.aligner.pull = clock.wrap("aligner pull", pipe.aligner.pull)  # type: ignore[method-assign]
    pipe.hover.update = clock.wrap("hover latch", pipe.hover.update)  # type: ignore[method-assign]
    pipe.pull = clock.wrap("pipeline pull", pipe.pull)  # type: ignore[method-assign]
    path.pipeline = pipe
    for tracked in path._tracked:  # a bench may look inside
        det = tracked.detector
        det.push = clock.wrap("detector", det.push)  # type: ignore[method-assign]
        det.steps.push = clock.wrap("steps", det.steps.push)  # type: ignore[method-assign]
        det.decision.run = clock.wrap("decision", det.decision.run)  # type: ignore[method-assign]

        def counted(seg: Segment, _p: Callable[[Segment], Array] = det.probabilities) -> Array:
            clock.n["lstm steps"] += seg.x.shape[0]
            return _p(seg)

        det.probabilities = clock.wrap("lstm", counted)  # type: ignore[method-assign]
    path.pull = clock.wrap("path pull", path.pull)  # type: ignore[method-assign]
    return path


def staged_run(air: Profile, base: Profile, models: list[Model], log: Path) -> tuple[Clock, int]:
    """The replay's loop (read the log, push every record, a pull every CHUNK and at the end),
    timed by stage."""
    clock = Clock()
    path = timed_path(air, base, models, clock)
    with clock.part("parse"):
        records = iter(read_tlog(log))
    while True:
        with clock.part("parse"):
            chunk = list(itertools.islice(records, CHUNK))
        with clock.part("aligner push"):
            for rec in chunk:
                path.push(rec.received)
        if len(chunk) < CHUNK:
            break
        path.pull()
    path.pull()
    return clock, path.samples


STAGES: dict[str, Callable[[Clock], float]] = {
    "tlog read + parse (bytes → Received)": lambda c: c.s["parse"],
    "aligner: push (binding, buffers)": lambda c: c.s["aligner push"],
    "aligner: pull (interpolation)": lambda c: c.s["aligner pull"],
    "hover latch": lambda c: c.s["hover latch"],
    "features": lambda c: c.s["features"],
    "TID": lambda c: c.s["tid"],
    "pipeline glue (batch splits)": lambda c: (c.s["pipeline pull"] - c.s["aligner pull"] - c.s["hover latch"]
                                               - c.s["features"] - c.s["tid"]),
    "detector: steps (block means)": lambda c: c.s["steps"],
    "detector: normalise + LSTM": lambda c: c.s["lstm"],
    "detector: decision": lambda c: c.s["decision"],
    "detector: glue (detections)": lambda c: c.s["detector"] - c.s["steps"] - c.s["lstm"] - c.s["decision"],
    "DetectionPath glue (onsets, trace)": lambda c: c.s["path pull"] - c.s["pipeline pull"] - c.s["detector"],
}


# --------------------------------------------------------------------------- table 2: the network


def torch_net(weights: NetworkWeights) -> Any:
    """nn.LSTM layers, the dense ReLU layer and the output layer, holding ``weights`` (the
    runtime's single bias goes in ``bias_ih``, ``bias_hh`` is zero)."""
    import torch
    from torch import nn

    def t(a: NDArray[Any]) -> Any:
        return torch.from_numpy(np.asarray(a, np.float32))

    lstms = nn.ModuleList()
    with torch.no_grad():
        for lw in weights.layers:
            m: Any = nn.LSTM(lw.weight_ih.shape[1], lw.hidden, batch_first=True)
            m.weight_ih_l0.copy_(t(lw.weight_ih))
            m.weight_hh_l0.copy_(t(lw.weight_hh))
            m.bias_ih_l0.copy_(t(lw.bias))
            m.bias_hh_l0.zero_()
            lstms.append(m)
        dense = nn.Linear(weights.dense_weight.shape[1], weights.dense_weight.shape[0])
        dense.weight.copy_(t(weights.dense_weight))
        dense.bias.copy_(t(weights.dense_bias))
        out = nn.Linear(weights.out_weight.shape[1], 1)
        out.weight.copy_(t(weights.out_weight))
        out.bias.copy_(t(weights.out_bias))
    return nn.ModuleDict({"lstms": lstms, "dense": dense, "out": out}).eval()


def torch_steps(net: Any, chunks: Chunks) -> tuple[Array, float, int]:
    """Torch eager, one step per call, the state carried (reset where a chunk says so)."""
    import torch

    xs = [torch.from_numpy(np.ascontiguousarray(x, np.float32)) for x, _ in chunks]
    lstms, dense, out = net["lstms"], net["dense"], net["out"]
    probs: list[float] = []
    with torch.inference_mode():
        state: list[Any] = [None] * len(lstms)
        t0 = time.perf_counter()
        for x, (_, start) in zip(xs, chunks, strict=True):
            if start:
                state = [None] * len(lstms)
            for k in range(x.shape[0]):
                h = x[k].view(1, 1, -1)
                for i, lstm in enumerate(lstms):
                    h, state[i] = lstm(h, state[i])
                probs.append(torch.sigmoid(out(torch.relu(dense(h)))).item())
        seconds = time.perf_counter() - t0
    return np.asarray(probs), seconds, len(probs)


def torch_chunks(net: Any, chunks: Chunks) -> tuple[Array, float, int]:
    """Torch eager, each chunk in one call per layer, the state carried."""
    import torch

    xs = [torch.from_numpy(np.ascontiguousarray(x, np.float32)) for x, _ in chunks]
    lstms, dense, out = net["lstms"], net["dense"], net["out"]
    probs: list[Array] = []
    with torch.inference_mode():
        state: list[Any] = [None] * len(lstms)
        t0 = time.perf_counter()
        for x, (_, start) in zip(xs, chunks, strict=True):
            if start:
                state = [None] * len(lstms)
            h = x[None]
            for i, lstm in enumerate(lstms):
                h, state[i] = lstm(h, state[i])
            probs.append(torch.sigmoid(out(torch.relu(dense(h))))[0, :, 0].numpy())
        seconds = time.perf_counter() - t0
    p = np.concatenate(probs)
    return p, seconds, len(p)


def numpy_chunks(weights: NetworkWeights, chunks: Chunks,
                 runtime: Runtime = "auto") -> tuple[Array, float, int]:
    """Ours: :meth:`StreamingLstm.run` on each chunk (``runtime="numpy"``: numpy only)."""
    lstm = StreamingLstm(weights, runtime=runtime)
    probs: list[NDArray[Any]] = []
    t0 = time.perf_counter()
    for x, start in chunks:
        if start:
            lstm.reset()
        probs.append(lstm.run(x))
    seconds = time.perf_counter() - t0
    p: Array = np.concatenate(probs).astype(np.float64)
    return p, seconds, len(p)


def numpy_steps(weights: NetworkWeights, chunks: Chunks) -> tuple[Array, float, int]:
    """:meth:`StreamingLstm.step`, one call per step."""
    lstm = StreamingLstm(weights)
    probs: list[float] = []
    t0 = time.perf_counter()
    for x, start in chunks:
        if start:
            lstm.reset()
        for row in x:
            probs.append(lstm.step(row))
    seconds = time.perf_counter() - t0
    return np.asarray(probs), seconds, len(probs)


def pulled_batches(air: Profile, base: Profile, models: list[Model],
                   records: list[TlogRecord]) -> list[list[FeatureBatch]]:
    """The FeatureBatches of each pull, as the replay makes them."""
    path = DetectionPath(air, base, models)
    out: list[list[FeatureBatch]] = []
    for i, rec in enumerate(records):
        path.push(rec.received)
        if (i + 1) % CHUNK == 0:
            path.pull()
            out.append(path.last_batches)
    path.pull()
    out.append(path.last_batches)
    return out


def network_inputs(model: Model, pulls: list[list[FeatureBatch]], dense_max: int) -> tuple[Chunks, Chunks]:
    """The network's normalised inputs over the flight: block means in the chunks the pulls
    give (from :class:`Steps`, as the detector makes them), and the same TID features at 1 kHz
    (runs of complete samples, the first ``dense_max`` of them)."""
    c = model.card
    mean, inv_std = np.asarray(c.mean), 1.0 / np.asarray(c.std)
    steps = Steps(c.features, c.decimation)
    blocks: Chunks = []
    dense: Chunks = []
    left = dense_max
    for batch in (b for pulled in pulls for b in pulled):
        blocks.extend(((seg.x - mean) * inv_std, seg.start) for seg in steps.push(batch))
        if not len(batch) or left <= 0:
            continue
        x = np.column_stack([batch.tid[f] for f in c.features])
        ok = np.all(np.isfinite(x), axis=1)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
        for a, e in zip(edges[::2], edges[1::2], strict=True):
            run = x[a:min(e, a + left)]
            dense.append(((run - mean) * inv_std, a > 0 or batch.segment_start or not dense))
            left -= run.shape[0]
            if left <= 0:
                break
    return blocks, dense


# --------------------------------------------------------------------------- the report


def machine() -> str:
    import torch

    cpu = "unknown CPU"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return (f"{cpu}, {os.cpu_count()} logical CPUs; Python {platform.python_version()}, "
            f"numpy {np.__version__}, torch {torch.__version__} (torch threads {torch.get_num_threads()})")


def loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


def median(xs: list[float]) -> float:
    return statistics.median(xs)


def table1(air: Profile, base: Profile, models: list[Model], log: Path, repeats: int) -> dict[str, Any]:
    """Times the stages, the whole replay and ``companion replay``; prints table 1."""
    whole_s: list[float] = []
    main_s: list[float] = []
    clocks: list[Clock] = []
    samples, flight_s, found, messages = 0, 0.0, {}, 0
    for r in range(repeats + 1):
        gc.collect()
        clock, samples = staged_run(air, base, models, log)
        path, reader = DetectionPath(air, base, models), read_tlog(log)
        gc.collect()
        t0 = time.perf_counter()
        result = replay(path, reader)
        whole = time.perf_counter() - t0
        del path, reader
        gc.collect()
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            rc = cli.main(["replay", str(log), "--airframe", str(AIRFRAME), "--base", str(BASE),
                           *(a for m in models for a in ("--model", m.path))])
        whole_main = time.perf_counter() - t0
        if rc != 0:
            raise SystemExit(f"companion replay exited with {rc}")
        flight_s, found = result.summary["duration_s"], result.summary["detections"]
        messages = result.summary["messages"]
        if r == 0:
            continue  # the warm-up
        whole_s.append(whole)
        main_s.append(whole_main)
        clocks.append(clock)

    stage = {k: median([f(c) for c in clocks]) for k, f in STAGES.items()}
    whole = median(whole_s)
    stage["replay loop (beyond the stages)"] = whole - sum(stage.values())
    detector = median([c.s["detector"] for c in clocks])
    whole_main = median(main_s)
    us = 1e6 / samples
    print(f"flight: {flight_s:g} s ({air.name}, sdp × 3, seed {SEED}), {log.stat().st_size} bytes, "
          f"{messages} messages, {samples} TID samples, {clocks[0].n['lstm steps']} detector steps, "
          f"detections {found}")
    print()
    print(f"Table 1. Cost per TID sample, by stage (median of {repeats} runs; share of the whole replay)")
    print(f"| {'stage':42s} | {'µs per TID sample':>17s} | {'share':>6s} |")
    print(f"|{'-' * 44}|{'-' * 18}:|{'-' * 7}:|")
    for k, v in stage.items():
        print(f"| {k:42s} | {v * us:17.2f} | {v / whole:6.1%} |")
    for label, v in (("**detector: steps + LSTM + decision**", detector),
                     ("**whole replay() from the file**", whole),
                     ("`companion replay` in-process (main)", whole_main)):
        print(f"| {label:42s} | {v * us:17.2f} | {v / whole:6.1%} |")
    print(f"whole replay(): {whole:.3f} s for {flight_s:g} s of flight = {flight_s / whole:.1f}× real time; "
          f"`companion replay` (main: loading the profiles and the model, JSON out): {whole_main:.3f} s "
          f"= {flight_s / whole_main:.1f}× real time")
    print(f"runs (s): replay() {', '.join(f'{x:.3f}' for x in whole_s)}; "
          f"main {', '.join(f'{x:.3f}' for x in main_s)}")
    return {"samples": samples, "detector_us": detector * us,
            "steps": clocks[0].n["lstm steps"]}


def table2(air: Profile, base: Profile, model: Model, log: Path, t1: dict[str, Any], repeats: int,
           dense_max: int) -> None:
    """Times the ways of running the network; prints table 2 and the differences in P."""
    blocks, dense = network_inputs(model, pulled_batches(air, base, [model], list(read_tlog(log))), dense_max)
    net, w = torch_net(model.weights), model.weights
    ways: dict[str, tuple[str, Way, Any, Chunks, bool]] = {
        "ours": ("ours: 1 step / 10 TID samples, chunks of a pull", numpy_chunks, w, blocks, True),
        "npc": ("numpy only, chunks of a pull", functools.partial(numpy_chunks, runtime="numpy"), w, blocks,
                True),
        "np1": ("numpy, 1 step per call, block means", numpy_steps, w, blocks, True),
        "t1": ("torch eager nn.LSTM, 1 step per call, block means", torch_steps, net, blocks, True),
        "tc": ("torch eager nn.LSTM, chunks of a pull, block means", torch_chunks, net, blocks, True),
        "np1k": ("ours at 1 kHz, 1 step per TID sample", numpy_chunks, w, dense, False),
        "t1k": ("torch eager nn.LSTM, 1 step per call at 1 kHz (naive)", torch_steps, net, dense, False),
    }
    seconds: dict[str, list[float]] = defaultdict(list)
    probs: dict[str, Array] = {}
    steps: dict[str, int] = {}
    for r in range(repeats + 1):
        for key, (_, fn, arg, chunks, _) in ways.items():
            p, s, n = fn(arg, chunks)
            probs[key], steps[key] = p, n
            if r:  # not the warm-up
                seconds[key].append(s / n)
    per_step = {k: median(v) for k, v in seconds.items()}
    samples, det_us, ours_step = t1["samples"], t1["detector_us"], per_step["ours"] * 1e6
    print()
    print(f"Table 2. The network: {steps['ours']} steps of block means in {len(blocks)} chunks; at 1 kHz "
          f"the first {steps['t1k']} complete TID samples; median of {repeats}. Ratio: theirs / our "
          f"detector's per TID sample ({det_us:.2f} µs, table 1), theirs / our LSTM's per step "
          f"({ours_step:.1f} µs)")
    print(f"| {'way of running the network':58s} | {'µs per TID sample':>17s} | {'µs per step':>11s} | "
          f"{'ratio per TID sample':>20s} | {'ratio per step':>14s} |")
    print(f"|{'-' * 60}|{'-' * 18}:|{'-' * 12}:|{'-' * 21}:|{'-' * 15}:|")
    det_step = det_us * samples / t1["steps"]
    print(f"| {'ours: the whole detector (steps + LSTM + decision)':58s} | {det_us:17.2f} | "
          f"{det_step:11.1f} | {1.0:19.1f}× | {det_step / ours_step:13.1f}× |")
    for key, (label, _, _, _, decimated) in ways.items():
        step_us = per_step[key] * 1e6
        tid_us = step_us * steps[key] / samples if decimated else step_us
        print(f"| {label:58s} | {tid_us:17.2f} | {step_us:11.1f} | {tid_us / det_us:19.1f}× | "
              f"{step_us / ours_step:13.1f}× |")
    print(f"ours: the network runs in {StreamingLstm(w).runtime}")
    for a, b in (("ours", "t1"), ("npc", "t1"), ("np1", "t1"), ("ours", "tc"), ("np1k", "t1k")):
        print(f"max |ΔP| {ways[a][0]} vs {ways[b][0]}: {np.max(np.abs(probs[a] - probs[b])):.1e}")


def as_a_user(log: Path, models: list[Model], repeats: int) -> None:
    """``companion replay`` as a separate process, with this process's thread settings and with
    the environment's own (numpy's OpenBLAS then starts a thread per core)."""
    exe = Path(sys.executable).with_name("companion")
    cmd = [str(exe), "replay", str(log), "--airframe", str(AIRFRAME), "--base", str(BASE),
           *(a for m in models for a in ("--model", m.path))]
    plain = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
    print()
    for label, env in (("threads 1", dict(os.environ)), ("threads as the environment sets them", plain)):
        walls, loops, speed = [], [], []
        for r in range(repeats + 1):
            t0 = time.perf_counter()
            done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            wall = time.perf_counter() - t0
            summary = json.loads(done.stdout.strip().splitlines()[-1])
            if r:
                walls.append(wall)
                loops.append(summary["seconds"])
                speed.append(summary["speed"])
        print(f"`companion replay` as a process, {label}: {median(walls):.3f} s wall (Python start, imports "
              f"and loading included); its own replay time {median(loops):.3f} s = {median(speed):.1f}× "
              f"real time (runs: {', '.join(f'{x:.2f}' for x in loops)} s)")


def profile_replay(air: Profile, base: Profile, models: list[Model], log: Path) -> None:
    path, reader = DetectionPath(air, base, models), read_tlog(log)
    prof = cProfile.Profile()
    prof.enable()
    replay(path, reader)
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(10)
    lines = [ln.replace(str(ROOT) + "/", "") for ln in buf.getvalue().strip().splitlines()
             if ln.strip() and not ln.lstrip().startswith(("Ordered by", "List reduced"))]
    print()
    print("cProfile of one replay() (top 10 by own time, tottime; cumtime includes callees; "
          "profiling slows it):")
    print("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="flight length, s (default 60)")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per figure (median; default 5)")
    ap.add_argument("--model", default=str(ROOT / "models" / "sdp"))
    ap.add_argument("--torch-1khz-steps", type=int, default=5000,
                    help="TID samples run at 1 kHz per repeat (the cost per step does not depend on it)")
    ap.add_argument("--profile", action="store_true", help="cProfile one replay; print the top 10")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    air, base = load_profile(AIRFRAME), load_profile(BASE)
    model = load_model(args.model)
    arch = model.card.architecture
    print(f"machine: {machine()}")
    print(f"load average (1, 5, 15 min) at the start: {loadavg()}")
    print(f"model: {args.model} ({model.card.isp}; {len(model.card.features)} → LSTM "
          f"{' → LSTM '.join(map(str, arch.lstm))} → dense {arch.dense} → 1; one step per "
          f"{model.card.decimation} TID samples at {model.card.tid_rate_hz:g} Hz)")
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "flight.tlog"
        write_tlog(simulate(air, "sdp", SEED, duration_s=args.seconds, count=3), log)
        t1 = table1(air, base, [model], log, args.repeats)
        print(f"load average after table 1: {loadavg()}")
        table2(air, base, model, log, t1, args.repeats, args.torch_1khz_steps)
        print(f"load average after table 2: {loadavg()}")
        as_a_user(log, [model], args.repeats)
        if args.profile:
            profile_replay(air, base, [model], log)
    print(f"load average at the end: {loadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
