"""``companion replay``: the detection path over a recorded log, as fast as it will go.

::

    companion replay flight.tlog --airframe airframes/f550-hexa.yaml --model models/sdp
    companion replay flight.tlog --airframe A --model models/sdp --model models/syt --plot out.png

The log's messages go through :class:`~companion.interaction.DetectionPath`, the object the live
service runs, a few hundred at a time. Nothing acts on a detection, so every interaction of a
flight is reported and the log can be scored. One JSON object per line on stdout, in log order
(times are the autopilot's ``time_boot_ms``)::

    {"event": "hover", "time_boot_ms": 55921}
    {"event": "detection", "isp": "sdp", "time_boot_ms": 57501, "p": 0.9817, "onset_ms": 57341}
    {"event": "gap", "stream": "imu", "time_boot_ms": 61000, "detail": "no imu sample for ..."}
    {"event": "reboot", "stream": "attitude", "time_boot_ms": 12, "detail": "..."}
    {"event": "summary", "records": 12330, "tid_samples": 29979, "detections": {"sdp": 2}, ...}

Notes for a person (hover never declared, a stream missing, corrupt records) go to stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np
from numpy.typing import NDArray

from companion.errors import ConfigError, ModelError
from companion.lstm import RUNTIMES

if TYPE_CHECKING:
    from companion.interaction import DetectionPath, Finding
    from companion.model import Model
    from companion.tlog import TlogReader

Array = NDArray[np.float64]

__all__ = ["CHUNK", "Replay", "Trace", "register", "replay"]

CHUNK = 256
"""Records pushed between two pulls: what :meth:`FeaturePipeline.run` uses offline, well inside
the aligner's bounded buffers. The findings do not depend on it (a link delivers a few messages
at a time; tests/test_replay.py checks that both find the same); larger chunks are faster."""

_PLOT_SUFFIXES = (".png", ".svg", ".pdf")
_PLOTTED = ("e_z", "acc_norm", "tilt", "yaw")  # physical and TID features kept for --plot


@dataclass
class Trace:
    """What ``--plot`` draws: the features and every model's P over time (autopilot µs)."""

    time_us: list[Array] = field(default_factory=list)
    physical: dict[str, list[Array]] = field(default_factory=lambda: {n: [] for n in _PLOTTED})
    tid: dict[str, list[Array]] = field(default_factory=lambda: {n: [] for n in _PLOTTED})
    steps: dict[str, list[tuple[Array, Array]]] = field(default_factory=dict)

    def add(self, path: DetectionPath) -> None:
        for b in path.last_batches:
            if not len(b):
                continue
            self.time_us.append(b.time_us)
            for n in _PLOTTED:
                self.physical[n].append(b.physical[n])
                self.tid[n].append(b.tid[n])
        for isp, (t, p) in path.last_steps.items():
            if len(t):
                self.steps.setdefault(isp, []).append((t, p))


@dataclass
class Replay:
    """The outcome of :func:`replay`: the events printed, and the counts of the summary."""

    events: list[dict[str, Any]]
    summary: dict[str, Any]
    notes: list[str]
    trace: Trace | None


def with_threshold(model: Model, threshold: float | None) -> Model:
    """``model`` with its decision threshold replaced (``None``: as it is)."""
    if threshold is None:
        return model
    return dataclasses.replace(model, card=dataclasses.replace(model.card, threshold=threshold))


def replay(path: DetectionPath, reader: TlogReader, *, out: TextIO | None = None,
           keep_trace: bool = False) -> Replay:
    """Push every record of ``reader`` through ``path``, pulling every :data:`CHUNK` records.

    Each event is written to ``out`` as one JSON line as soon as it is known (and returned).
    """
    if keep_trace and (missing := [n for n in _PLOTTED if n not in path.features]):
        raise ValueError(f"keep_trace needs the features {missing}, which this path does not compute: "
                         f"build it with DetectionPath(..., extra_features={_PLOTTED})")
    events: list[dict[str, Any]] = []
    trace = Trace() if keep_trace else None
    counts = {m.card.isp: 0 for m in path.models}
    seen_events = 0
    clock_notes: list[str] = []
    hover_at: int | None = None
    first_t = last_t = None
    records = 0

    def emit(batch: list[dict[str, Any]]) -> None:
        batch.sort(key=lambda e: e["time_boot_ms"])  # stable: aligner events before the others
        events.extend(batch)
        if out is not None:
            for e in batch:
                out.write(json.dumps(e) + "\n")

    def pull() -> None:
        nonlocal seen_events, hover_at
        found = path.pull()
        new: list[dict[str, Any]] = []
        al = path.pipeline.aligner
        total = al.stats.gaps + al.stats.reboots + al.stats.clock_mismatch
        fresh = list(al.events)[len(al.events) - min(total - seen_events, len(al.events)):]
        seen_events = total
        for e in fresh:
            if e.kind in ("gap", "reboot"):
                new.append({"event": e.kind, "stream": e.stream, "time_boot_ms": int(e.time_us // 1000),
                            "detail": e.detail})
            else:
                clock_notes.append(f"{reader.path}: {e.detail}")
        declared = path.declared_at_us
        if declared is not None and declared != hover_at:
            new.append({"event": "hover", "time_boot_ms": declared // 1000})
        hover_at = declared
        new.extend(_detection(f) for f in found)
        for f in found:
            counts[f.isp] += 1
        if trace is not None:
            trace.add(path)
        if new:
            emit(new)

    started = time.perf_counter()
    for rec in reader:
        if first_t is None:
            first_t = rec.t_us
        last_t = rec.t_us
        path.push(rec.received)
        records += 1
        if records % CHUNK == 0:
            pull()
    pull()
    seconds = time.perf_counter() - started

    st, rs = path.pipeline.aligner.stats, reader.stats
    duration = 0.0 if first_t is None or last_t is None else (last_t - first_t) / 1e6
    summary: dict[str, Any] = {
        "event": "summary", "records": rs.records, "messages": records, "tid_samples": path.samples,
        "detections": counts, "duration_s": round(duration, 3), "seconds": round(seconds, 3),
        "speed": round(duration / seconds, 1) if seconds > 0 else None,
        "hover": path.declared_at_us is not None,
        "network": path.runtimes,
        "aligner": {"duplicate": st.duplicate, "reordered": st.reordered, "late": st.late,
                    "gaps": st.gaps, "reboots": st.reboots},
        "other_senders": path.pipeline.binding.ignored,
        "corrupt": rs.corrupt, "truncated": rs.truncated,
    }
    if out is not None:
        out.write(json.dumps(summary) + "\n")
    return Replay(events, summary, clock_notes + _notes(path, reader), trace)


def _detection(f: Finding) -> dict[str, Any]:
    return {"event": "detection", "isp": f.isp, "time_boot_ms": f.time_boot_ms, "p": round(f.p, 4),
            "onset_ms": int(f.onset_us // 1000)}


def _notes(path: DetectionPath, reader: TlogReader) -> list[str]:
    """What a person should know about this replay (each a line for stderr)."""
    notes: list[str] = []
    log, st, rs = reader.path, path.pipeline.aligner.stats, reader.stats
    if rs.corrupt or rs.truncated:
        notes.append(f"{log}: {rs.corrupt} corrupt stretch(es) ({rs.skipped_bytes} bytes) skipped"
                     + (", the last record is truncated" if rs.truncated else ""))
    if path.samples == 0:
        missing = [name for stream, name in (("attitude", "ATTITUDE"), ("position", "LOCAL_POSITION_NED"),
                                             ("imu", "HIGHRES_IMU")) if st.accepted[stream] == 0]
        why = (f"the log has no {', '.join(missing)} from the autopilot" if missing
               else "the streams never overlapped on the autopilot's clock")
        notes.append(f"{log}: no TID sample, so nothing to detect: {why}; expected ATTITUDE, "
                     "LOCAL_POSITION_NED and HIGHRES_IMU")
    elif path.declared_at_us is None:
        air = path.airframe
        notes.append(f"{log}: hover was never declared (speed below {air.safety.max_speed_m_s:g} m/s and "
                     f"tilt below {air.safety.max_tilt_deg:g}° for {air.safety.hover_settle_s:g} s, "
                     f"from {air.name}'s profile): the detectors' features stay incomplete")
    if st.accepted["target"] == 0 and path.samples:
        notes.append(f"{log}: no POSITION_TARGET_LOCAL_NED: e_z is measured from the hover altitude")
    return notes


# --------------------------------------------------------------------------- the plot


def plot(trace: Trace, path: DetectionPath, events: Sequence[dict[str, Any]], out: Path,
         labels_ms: Sequence[tuple[float, float]] = ()) -> None:
    """Stacked panels over time: e_z, acc_norm, tilt, yaw (measured and TID), then each
    model's P with its threshold; detections as vertical lines, labelled interactions shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not trace.time_us:
        t_us = np.zeros(0)
        phys = tid = {n: np.zeros(0) for n in _PLOTTED}
    else:
        t_us = np.concatenate(trace.time_us)
        phys = {n: np.concatenate(v) for n, v in trace.physical.items()}
        tid = {n: np.concatenate(v) for n, v in trace.tid.items()}
    t0 = float(t_us[0]) if len(t_us) else 0.0
    # block means (the detectors see 100 Hz means too), at most about 20 000 points a line
    k = max(10, len(t_us) // 20_000)
    t = (_blocks(t_us, k) - t0) / 1e6

    isps = [m.card.isp for m in path.models]
    rows = [("e_z", "e_z (m)"), ("acc_norm", "‖a‖ (m/s²)"), ("tilt", "tilt (rad)")]
    if "syt" in isps:
        rows.append(("yaw", "yaw − hover yaw (rad)"))
    n = len(rows) + len(isps)
    fig, axes = plt.subplots(n, 1, figsize=(12, 1.9 * n + 0.8), sharex=True, squeeze=False)
    ax_list = list(axes[:, 0])
    for ax, (name, ylabel) in zip(ax_list, rows, strict=False):
        ax.plot(t, _blocks(phys[name], k), color="C0", lw=0.8, label="measured")
        ax.plot(t, _blocks(tid[name], k), color="C1", lw=0.8, label=f"TID ({path.base.name})")
        ax.set_ylabel(ylabel)
        ax.legend(loc="upper right", fontsize=8)
    colours = dict(zip(isps, ("magenta", "blueviolet", "teal"), strict=False))
    for ax, m in zip(ax_list[len(rows):], path.models, strict=True):
        isp = m.card.isp
        parts = trace.steps.get(isp, [])
        ts = np.concatenate([a for a, _ in parts]) if parts else np.zeros(0)
        ps = np.concatenate([b for _, b in parts]) if parts else np.zeros(0)
        ax.plot((ts - t0) / 1e6, ps, color="k", lw=0.8, label=f"P({isp})")
        ax.axhline(m.card.threshold, color="r", lw=0.8, ls=":", label=f"threshold {m.card.threshold:g}")
        ax.set_ylim(-0.05, 1.05)
        ax.set_ylabel(f"P {isp}")
        ax.legend(loc="upper right", fontsize=8)
    for ax in ax_list:
        for a, b in labels_ms:
            ax.axvspan((a * 1000 - t0) / 1e6, (b * 1000 - t0) / 1e6, color="0.85", zorder=0)
        for e in events:
            if e["event"] == "detection":
                ax.axvline((e["time_boot_ms"] * 1000 - t0) / 1e6, color=colours[e["isp"]], lw=1.2)
            elif e["event"] == "hover":
                ax.axvline((e["time_boot_ms"] * 1000 - t0) / 1e6, color="g", lw=0.8, ls="--")
        ax.grid(True, alpha=0.3)
    dets = ", ".join(f"{isp} {colours[isp]}" for isp in isps)
    ax_list[0].set_title(f"replay of {path.airframe.name}: detections as vertical lines ({dets}), "
                         "hover declared dashed green"
                         + (", labelled interactions shaded" if labels_ms else ""), fontsize=9)
    ax_list[-1].set_xlabel("time from the first TID sample (s)")
    fig.tight_layout()
    try:
        fig.savefig(out, dpi=100)
    except OSError as exc:
        raise ConfigError(f"{out}: cannot write the plot: {exc.strerror or exc}") from exc
    finally:
        plt.close(fig)


def _blocks(x: Array, k: int) -> Array:
    """Means of ``k`` consecutive samples (NaN where a block has no finite sample)."""
    m = len(x) // k * k
    if m == 0:
        return np.zeros(0)
    blocks = x[:m].reshape(-1, k)
    ok = np.isfinite(blocks)
    count = ok.sum(axis=1)
    total = np.where(ok, blocks, 0.0).sum(axis=1)
    out: Array = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return out


def read_labels(log: Path) -> list[tuple[float, float]]:
    """The labelled interactions (time_boot_ms) of the simulator's side file beside ``log``,
    if there is one (``[]`` otherwise, or for a side file without ``labels_ms``)."""
    side = log.with_name(log.name + ".json")
    if not side.is_file():
        return []
    try:
        data = json.loads(side.read_text(encoding="utf-8"))
        return [(float(a), float(b)) for a, b in data.get("labels_ms", [])]
    except (OSError, ValueError, TypeError, AttributeError) as exc:
        print(f"note: {side}: not a readable side file ({exc}); no labels shaded", file=sys.stderr)
        return []


# --------------------------------------------------------------------------- the command


def _threshold(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability, got {text!r}") from None
    if not (math.isfinite(v) and 0.0 < v < 1.0):
        raise argparse.ArgumentTypeError(f"expected a probability between 0 and 1, got {text}")
    return v


def register(subparsers: argparse._SubParsersAction[Any]) -> None:
    """Add the ``replay`` command."""
    from companion.cli import _default_base

    p = subparsers.add_parser(
        "replay", help="run the detection path over a recorded .tlog; one JSON line per event",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", metavar="LOG.tlog")
    p.add_argument("--airframe", required=True, metavar="PROFILE", help="the airframe that flew the log")
    p.add_argument("--base", default=_default_base(), metavar="PROFILE",
                   help="the base profile the models were trained in (default: %(default)s)")
    p.add_argument("--model", action="append", required=True, metavar="FOLDER",
                   help="a detector model folder; repeat for several ISPs (one model per ISP)")
    p.add_argument("--threshold", type=_threshold, metavar="P",
                   help="override every model's decision threshold")
    p.add_argument("--plot", metavar="OUT.png", help="draw the features and the decision over time")
    p.add_argument("--network", choices=RUNTIMES, default="auto",
                   help="what runs the detector networks: auto (onnxruntime for long chunks where it "
                        "is installed; default) or numpy")
    p.set_defaults(func=_cmd_replay)


def _cmd_replay(args: argparse.Namespace) -> int:
    from companion.interaction import DetectionPath
    from companion.model import load_model
    from companion.profile import load_profile
    from companion.tlog import read_tlog

    plot_to = Path(args.plot) if args.plot else None
    if plot_to is not None:
        if plot_to.suffix.lower() not in _PLOT_SUFFIXES:
            raise ConfigError(f"--plot {plot_to}: expected a .png, .svg or .pdf file")
        if not plot_to.parent.is_dir():
            raise ConfigError(f"--plot {plot_to}: the folder {str(plot_to.parent)!r} does not exist")
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise ConfigError("--plot needs matplotlib: pip install 'handover-companion[plot]'") from None
    air, base = load_profile(args.airframe), load_profile(args.base)
    models = [with_threshold(load_model(m), args.threshold) for m in args.model]
    try:
        path = DetectionPath(air, base, models, extra_features=_PLOTTED if plot_to is not None else (),
                             network=args.network)
    except ValueError as exc:  # pragma: no cover - argparse requires at least one --model
        raise ModelError(args.model[0], str(exc)) from exc
    reader = read_tlog(args.log)
    result = replay(path, reader, out=sys.stdout, keep_trace=plot_to is not None)
    sys.stdout.flush()
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    if plot_to is not None and result.trace is not None:
        plot(result.trace, path, result.events, plot_to, read_labels(Path(args.log)))
        print(f"plot written to {plot_to}", file=sys.stderr)
    return 0
