"""People on a real ArduCopter SITL: pulls, knocks, pushes, brushes and gusts flown with SITL's
own physics, recorded by ``companion record``, then scored (run by hand; prints tables).

The interactions are written here, independently of the project's simulator of people: a third
physics (ArduPilot's multicopter model, its EKF and controllers) and a separate idea of what a
person does. A person pulling the payload down is ``SIM_SHOVE_Z`` (body z, down, m/s²: force /
mass), reshaped every 50 ms by the harness (``tests/sitl/ardupilot.py``).

``record`` boots the frame as ``tests/sitl/identify_proof.py`` does (its :data:`FRAMES`), hovers
at its height, calibrates (one test pull per shape and duration: cm of dip per m/s², the
altitude loop being linear there) and flies a seeded schedule, each interaction its own
``NAME.tlog`` (``companion record`` on the companion's port, ~1 s for the streams, 4 s of hover,
the interaction, hover to ~12 s) with ``NAME.json`` beside it::

    {"kind": "sdp"|"cddp"|"knock"|"push"|"brush"|"hover"|"wind", "positive": bool,
     "start_ms", "end_ms" (time_boot_ms of the contact; null for hover),
     "pulls_ms": [[a, b], ...], "shove": [[time_boot_ms, value], ...] (the harness's truth),
     "params": {...}}

``score`` replays each tlog through :class:`~companion.interaction.DetectionPath` with
:func:`companion.replay.replay` (what ``companion replay`` runs) and, on the same TID stream,
a plain threshold on e_z (3 cm and the model card's baseline, held for the model's
persistence) and the paper's own network (1 kHz, its warm-up ignored:
``companion.train.papernet.WARM_S``); scored with
:func:`companion.train.scoring.score_recording` (found: a detection in [start, end + 0.5 s]).

    .venv/bin/python bench/sitl_people.py record --out /tmp/sitl-people [--frame quad] [--seed 0]
    .venv/bin/python bench/sitl_people.py score /tmp/sitl-people --model models/sdp [--plot DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import random
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests" / "sitl"))

import identify_proof as proof  # noqa: E402
from conftest import MAX_INSTANCES, find_launcher  # noqa: E402

from companion.detector import Steps  # noqa: E402
from companion.errors import ModelError  # noqa: E402
from companion.interaction import DetectionPath, Finding  # noqa: E402
from companion.model import Model, load_model  # noqa: E402
from companion.observer import ForceObserver, SustainedForce  # noqa: E402
from companion.pipeline import FeatureBatch  # noqa: E402
from companion.profile import Profile, load_profile  # noqa: E402
from companion.replay import replay  # noqa: E402
from companion.sim.ardupilot import ArduCopterSitl, SitlError  # noqa: E402
from companion.tlog import read_tlog  # noqa: E402
from companion.train.data import Interaction  # noqa: E402
from companion.train.fit import threshold_fired  # noqa: E402
from companion.train.scoring import DEFAULT_GRACE_S, LENGTHS, Score, score_recording  # noqa: E402

#: the observed force's rules scored beside the model (companion.observer): (N, s held, the calm's multiple)
OBSERVER_RULES = {"force >= 1.5 N for 0.3 s": (1.5, 0.3, 0.0), "force >= 1 N for 0.6 s": (1.0, 0.6, 0.0),
                  "force >= 1.5 N for 0.3 s, 4× the calm": (1.5, 0.3, 4.0)}

Accel = Callable[[float], float]  # seconds from the contact → m/s² (SIM_SHOVE_<axis>)

STREAMS_S = 1.0  # after `companion record` says it records: its stream requests take effect
BEFORE_S = 4.0  # hover before the contact
TOTAL_S = 12.0  # from the hover before to the end of the recording
MIN_AFTER_S = 3.5  # hover after the contact, at least
SETTLE_S = 4.0  # after a calibration pull
CAL_TEST = {0.5: 4.5, 1.0: 3.0}  # test amplitude (m/s²) by duration; 2.5 for longer pulls
REF_PULL = ("cosine", 1.0, 10.0)  # the reference pull (shape, s, cm) that knocks and pushes scale
DURATIONS = (0.5, 1.0, 2.0, 3.0, 4.0)
PAPER_INPUTS = ("e_z", "xacc", "yacc", "zacc", "roll", "pitch", "yaw")
THRESHOLD_M = 0.03


# --------------------------------------------------------------------------------------------
# The people: acceleration profiles (pure)


def cosine(peak: float, duration_s: float) -> Accel:
    """0 → peak → 0, a raised cosine (identify_proof's pull)."""
    return proof.raised_cosine(peak, duration_s)


def ramp_hold(peak: float, duration_s: float, ramp: float) -> Accel:
    """A linear ramp over ``ramp`` of the duration, a hold, the same ramp back to 0."""
    r = ramp * duration_s

    def f(t: float) -> float:
        if t <= 0.0 or t >= duration_s:
            return 0.0
        return peak * min(1.0, t / r, (duration_s - t) / r)
    return f


def tug(peak: float, duration_s: float, rise: float, letup_power: float) -> Accel:
    """A quick tug (a half cosine over ``rise`` of the duration), then a slow let-up,
    (1 − u)^``letup_power`` over the rest."""
    r = rise * duration_s

    def f(t: float) -> float:
        if t <= 0.0 or t >= duration_s:
            return 0.0
        if t < r:
            return peak * 0.5 * (1.0 - math.cos(math.pi * t / r))
        return peak * (1.0 - (t - r) / (duration_s - r)) ** letup_power
    return f


def double_pull(p1: float, d1: float, gap: float, residual: float, p2: float, d2: float) -> Accel:
    """Two raised-cosine pulls ``gap`` apart; between their peaks the hand holds at least
    ``residual`` × the smaller peak (it lets up, it does not let go)."""
    a, b = cosine(p1, d1), cosine(p2, d2)
    hold = residual * min(p1, p2)
    t2 = d1 + gap

    def f(t: float) -> float:
        v = max(a(t), b(t - t2))
        if d1 / 2 <= t <= t2 + d2 / 2:
            v = max(v, hold)
        return v
    return f


def constant(value: float) -> Accel:
    return lambda t: value


def gust(peak: float, duration_s: float, ramp_s: float = 0.5) -> Accel:
    """Wind speed (m/s): raised-cosine ramps of ``ramp_s`` up and down, held between."""
    def f(t: float) -> float:
        if t <= 0.0 or t >= duration_s:
            return 0.0
        u = min(1.0, t / ramp_s, (duration_s - t) / ramp_s)
        return peak * 0.5 * (1.0 - math.cos(math.pi * u))
    return f


def shaped(shape: str, peak: float, duration_s: float, p: dict[str, Any]) -> Accel:
    """The single pull ``shape`` with its drawn parameters ``p``."""
    if shape == "cosine":
        return cosine(peak, duration_s)
    if shape == "ramp":
        return ramp_hold(peak, duration_s, p["ramp"])
    if shape == "tug":
        return tug(peak, duration_s, p["rise"], p["letup_power"])
    raise ValueError(f"unknown pull shape {shape!r}")


# --------------------------------------------------------------------------------------------
# The schedule


@dataclass
class Item:
    """One recording of the schedule: what is flown; amplitudes are filled in after calibrating."""

    name: str
    kind: str
    positive: bool
    params: dict[str, Any] = field(default_factory=dict)


def plan(seed: int) -> list[Item]:
    """The seeded schedule: 10 single pulls (two shapes at each duration), 2 double pulls,
    3 knocks, 3 pushes, 2 brushes, 2 gusts, 2 hovers, in a seeded order."""
    rng = random.Random(seed)
    items: list[Item] = []
    shapes = ["cosine", "ramp", "tug"]
    rng.shuffle(shapes)
    omitted = [shapes[k % 3] for k in range(len(DURATIONS))]  # each shape at 3 or 4 durations
    rng.shuffle(omitted)
    for d, left_out in zip(DURATIONS, omitted, strict=True):
        for shape in rng.sample([x for x in shapes if x != left_out], 2):
            p: dict[str, Any] = {"shape": shape, "duration_s": d, "depth_cm": round(rng.uniform(5, 20), 1)}
            if shape == "ramp":
                p["ramp"] = round(rng.uniform(0.15, 0.3), 3)
            elif shape == "tug":
                p["rise"] = round(max(rng.uniform(0.08, 0.15), 0.06 / d), 3)
                p["letup_power"] = round(rng.uniform(1.0, 2.0), 2)
            items.append(Item("", "sdp", True, p))
    for _ in range(2):
        d1, d2 = rng.choice([0.5, 1.0]), rng.choice([0.5, 1.0])
        items.append(Item("", "cddp", True, {
            "shape": "cosine", "durations_s": [d1, d2], "gap_s": round(rng.uniform(0.3, 1.0), 2),
            "residual": round(rng.uniform(0.0, 0.3), 2),
            "depths_cm": [round(rng.uniform(5, 12), 1), round(rng.uniform(5, 12), 1)]}))
    for _ in range(3):
        items.append(Item("", "knock", False, {"duration_s": round(rng.uniform(0.03, 0.15), 3),
                                                "times_ref": round(rng.uniform(3.0, 5.0), 2)}))
    for k in range(3):
        items.append(Item("", "push", False, {
            "duration_s": round(rng.uniform(0.2, 1.0), 2), "times_ref": round(rng.uniform(1.0, 2.0), 2),
            "main": "up" if k % 2 == 0 else "side", "side_axis": rng.choice("XY"),
            "side_sign": rng.choice((-1, 1)), "secondary": round(rng.uniform(0.3, 0.6), 2)}))
    for _ in range(2):
        items.append(Item("", "brush", False, {
            "duration_s": round(rng.uniform(0.5, 2.0), 2), "times_ref": round(rng.uniform(0.3, 0.6), 2),
            "axis": rng.choice("XY"), "sign": rng.choice((-1, 1))}))
    for _ in range(2):
        items.append(Item("", "wind", False, {
            "speed_m_s": round(rng.uniform(5.0, 8.0), 2), "turbulence_m_s": round(rng.uniform(1.0, 2.0), 2),
            "direction_deg": round(rng.uniform(0, 360)), "duration_s": round(rng.uniform(2.0, 4.0), 2)}))
    items += [Item("", "hover", False, {}) for _ in range(2)]
    rng.shuffle(items)
    for i, it in enumerate(items):
        d = it.params.get("duration_s")
        tag = it.params.get("shape", "") if it.kind == "sdp" else ""
        it.name = f"{i:02d}-{it.kind}" + (f"-{tag}" if tag else "") + (f"-{d:g}s" if d else "")
    return items


def calibration_set(items: Iterable[Item]) -> list[tuple[str, float, dict[str, Any]]]:
    """The pulls the schedule needs calibrated, (shape, duration, its parameters), the
    reference pull first: each single pull is the only one of its shape and duration."""
    need: dict[str, tuple[str, float, dict[str, Any]]] = {}
    need[f"{REF_PULL[0]}/{REF_PULL[1]:g}"] = (REF_PULL[0], REF_PULL[1], {})
    for it in items:
        if it.kind == "sdp":
            shape, d = it.params["shape"], it.params["duration_s"]
            need[f"{shape}/{d:g}"] = (shape, d, it.params)
        elif it.kind == "cddp":
            for d in it.params["durations_s"]:
                need.setdefault(f"cosine/{d:g}", ("cosine", d, {}))
    return list(need.values())


# --------------------------------------------------------------------------------------------
# Flying


def dip_cm(tlog: Path, t0_ms: int, t1_ms: int, after_s: float = 1.5,
           ref_ms: int | None = None) -> tuple[float, float]:
    """(greatest dip below the hover of the second before ``ref_ms`` (default t0), cm; its time
    after t0, s) from the autopilot's LOCAL_POSITION_NED between t0 and t1 + ``after_s``."""
    t, z = proof._altitude(tlog)
    t0, t1 = t0_ms / 1e3, t1_ms / 1e3
    r = t0 if ref_ms is None else ref_ms / 1e3
    ref = float(np.mean(z[(t > r - 1.0) & (t < r)]))
    inside = (t >= t0) & (t <= t1 + after_s)
    d = ref - z[inside]
    i = int(np.argmax(d))
    return 100.0 * float(d[i]), float(t[inside][i] - t0)


def calibrate(sitl: ArduCopterSitl, pulls: Sequence[tuple[str, float, dict[str, Any]]], mass_kg: float,
              folder: Path, log: Callable[[str], None]) -> dict[str, dict[str, float]]:
    """One test pull per (shape, duration) at a known amplitude; cm of dip per m/s² of each
    (the loop is linear at these depths: the recordings check the depths reached)."""
    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, dict[str, float]] = {}
    for shape, d, p in pulls:
        amp = CAL_TEST.get(d, 2.5)
        path = folder / f"{shape}-{d:g}s.tlog"
        sitl.start_recording(path)
        sitl.sleep_sim(1.2)
        truth = sitl.shove(shaped(shape, amp, d, p), d)
        sitl.sleep_sim(SETTLE_S)
        sitl.stop_recording()
        cm, at = dip_cm(path, truth[0][0], truth[-1][0])
        key = f"{shape}/{d:g}"
        out[key] = {"test_m_s2": amp, "test_n": round(amp * mass_kg, 2), "dip_cm": round(cm, 2),
                    "peak_at_s": round(at, 3), "cm_per_m_s2": round(cm / amp, 4),
                    "n_per_cm": round(amp * mass_kg / cm, 4)}
        log(f"calibration {key}: {amp:g} m/s² ({amp * mass_kg:.1f} N) dips {cm:.1f} cm at {at:.2f} s: "
            f"{amp * mass_kg / cm:.2f} N/cm")
    return out


class Recorder:
    """``companion record`` on the companion's port, as a user runs it; stopped with SIGTERM."""

    def __init__(self, connection: str, out: Path, airframe: Path, timeout_s: float = 20.0) -> None:
        self.out = out
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "companion.cli", "record", "--connection", connection, "--out", str(out),
             "--airframe", str(airframe)],
            cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert self.proc.stderr is not None
        deadline = time.monotonic() + timeout_s
        seen = ""
        while "recording" not in seen:
            left = deadline - time.monotonic()
            if left <= 0 or self.proc.poll() is not None:
                self.proc.kill()
                out_text, err = self.proc.communicate()
                raise SitlError(f"companion record did not start ({seen + err}{out_text})")
            ready, _, _ = select.select([self.proc.stderr], [], [], min(left, 0.5))
            if ready:
                seen += self.proc.stderr.readline()

    def stop(self, timeout_s: float = 20.0) -> int:
        """SIGTERM (as ``kill`` and systemd stop it), then the frames it says it wrote."""
        self.proc.send_signal(signal.SIGTERM)
        try:
            out, err = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise SitlError(f"companion record did not stop within {timeout_s:g} s") from None
        for line in out.splitlines():
            if line.startswith("{") and json.loads(line).get("event") == "recorded":
                return int(json.loads(line)["frames"])
        raise SitlError(f"companion record exited {self.proc.returncode} without a summary: {err[-2000:]}")


def fly(sitl: ArduCopterSitl, it: Item, ref_amp: float, cal: dict[str, dict[str, float]],
        mass_kg: float) -> dict[str, Any]:
    """Fly one interaction from now; its truth record (less the recording's name)."""
    p = dict(it.params)
    truth: list[tuple[int, float]] = []
    pulls: list[list[int]] = []
    extra: dict[str, Any] = {}
    if it.kind == "sdp":
        d = p["duration_s"]
        gain = cal[f"{p['shape']}/{d:g}"]["cm_per_m_s2"]
        amp = p["depth_cm"] / gain
        p.update(peak_m_s2=round(amp, 4), peak_n=round(amp * mass_kg, 3), cm_per_m_s2=gain)
        truth = sitl.shove(shaped(p["shape"], amp, d, p), d)
        pulls = [[truth[0][0], truth[-1][0]]]
    elif it.kind == "cddp":
        (d1, d2), gap = p["durations_s"], p["gap_s"]
        amps = [c / cal[f"cosine/{d:g}"]["cm_per_m_s2"]
                for c, d in zip(p["depths_cm"], (d1, d2), strict=True)]
        p.update(peaks_m_s2=[round(a, 4) for a in amps], peaks_n=[round(a * mass_kg, 3) for a in amps])
        total = d1 + gap + d2
        truth = sitl.shove(double_pull(amps[0], d1, gap, p["residual"], amps[1], d2), total)
        t0 = truth[0][0]
        pulls = [[t0, t0 + round(d1 * 1000)], [t0 + round((d1 + gap) * 1000), truth[-1][0]]]
    elif it.kind == "knock":
        amp = p["times_ref"] * ref_amp
        p.update(peak_m_s2=round(amp, 4), peak_n=round(amp * mass_kg, 3))
        truth = sitl.shove(constant(amp), p["duration_s"])
    elif it.kind in ("push", "brush"):
        amp = p["times_ref"] * ref_amp
        d = p["duration_s"]
        if it.kind == "brush":
            axis, prof = p["axis"], cosine(p["sign"] * amp, d)
            second: tuple[str, float] | None = None
        elif p["main"] == "up":  # shaped up, a constant sideways part while in contact
            axis, prof = "Z", cosine(-amp, d)
            second = (p["side_axis"], p["side_sign"] * p["secondary"] * amp)
        else:  # shaped sideways, a constant lift while in contact
            axis, prof = p["side_axis"], cosine(p["side_sign"] * amp, d)
            second = ("Z", -p["secondary"] * amp)
        p.update(peak_m_s2=round(amp, 4), peak_n=round(amp * mass_kg, 3), axis=axis)
        if second is not None:
            sitl.set_param(f"SIM_SHOVE_{second[0]}", second[1])
            p["constant"] = {"axis": second[0], "m_s2": round(second[1], 4)}
        try:
            truth = sitl.shove(prof, d, axis)
        finally:
            if second is not None:
                sitl.set_param(f"SIM_SHOVE_{second[0]}", 0.0)
    elif it.kind == "wind":
        wind: list[tuple[int, float]] = []
        speed = gust(p["speed_m_s"], p["duration_s"])
        sitl.set_param("SIM_WIND_DIR", p["direction_deg"])
        sitl.set_param("SIM_WIND_TURB", p["turbulence_m_s"])
        t0 = sitl.time_boot_ms
        try:
            while (now := sitl.time_boot_ms) < t0 + p["duration_s"] * 1000:
                v = speed((now - t0) / 1000.0)
                sitl.set_param("SIM_WIND_SPD", v)
                wind.append((sitl.time_boot_ms, round(v, 3)))
                sitl.sleep_sim(0.1)
        finally:
            sitl.set_param("SIM_WIND_SPD", 0.0)
            sitl.set_param("SIM_WIND_TURB", 0.0)
        wind.append((sitl.time_boot_ms, 0.0))
        extra["wind"] = wind
    start = truth[0][0] if truth else (extra["wind"][0][0] if "wind" in extra else None)
    end = truth[-1][0] if truth else (extra["wind"][-1][0] if "wind" in extra else None)
    return {"kind": it.kind, "positive": it.positive, "start_ms": start, "end_ms": end, "pulls_ms": pulls,
            "shove": [list(x) for x in truth], "params": p, **extra}


def record(args: argparse.Namespace) -> int:
    launcher, reason = find_launcher()
    if launcher is None:
        print(reason, file=sys.stderr)
        return 2
    spec = proof.FRAMES[args.frame]
    airframe = ROOT / "airframes" / f"arducopter-sitl-{spec.key}.yaml"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    items = plan(args.seed)[: args.limit]
    t_start = time.monotonic()

    def log(text: str) -> None:
        print(f"[{time.monotonic() - t_start:6.1f} s] {text}", file=sys.stderr, flush=True)

    instance = args.instance
    if instance is None:
        instance = next((n for n in range(MAX_INSTANCES) if ArduCopterSitl.ports_free(n)), None)
        if instance is None:
            print(f"no free SITL instance among 0..{MAX_INSTANCES - 1}", file=sys.stderr)
            return 2
    with ArduCopterSitl(launcher, out / "sitl", frame=spec.frame, instance=instance,
                        defaults=spec.defaults) as sitl:
        log(f"boot to a {spec.height_m:g} m hover: {sitl.hover(spec.height_m):.1f} s")
        # after NAV_TAKEOFF, GUIDED's take-off submode streams POSITION_TARGET_LOCAL_NED with a
        # position of (0, 0, 0) (valid by its type_mask): the product takes it for the reference
        # and e_z reads minus the height. A position target at the hover point, as a mission or a
        # GCS holding the vehicle sends, makes the streamed target the real one.
        sitl.goto_z(spec.height_m)
        sitl.set_param("SIM_WIND_T", 1)  # the wind as set at any height (default: √(h / 60 m) of it)
        sitl.sleep_sim(5.0)  # let the hover throttle settle (identify_proof)
        cal = calibrate(sitl, calibration_set(items), spec.mass_kg, out / "calibration", log)
        shape, d, cm = REF_PULL
        ref_amp = cm / cal[f"{shape}/{d:g}"]["cm_per_m_s2"]
        (out / "calibration.json").write_text(json.dumps(
            {"frame": spec.key, "mass_kg": spec.mass_kg, "pulls": cal,
             "reference": {"pull": f"{shape}/{d:g}", "depth_cm": cm, "m_s2": round(ref_amp, 4)}},
            indent=1) + "\n", encoding="utf-8")
        for it in items:
            tlog = out / f"{it.name}.tlog"
            rec = Recorder(sitl.companion_connection, tlog, airframe)
            try:
                sitl.sleep_sim(STREAMS_S + BEFORE_S)
                t_before = sitl.time_boot_ms - round(BEFORE_S * 1000)
                truth = fly(sitl, it, ref_amp, cal, spec.mass_kg)
                spent = (sitl.time_boot_ms - t_before) / 1000.0
                sitl.sleep_sim(max(TOTAL_S - spent, MIN_AFTER_S))
            finally:
                frames = rec.stop()
            truth["tlog_frames"] = frames
            truth["seed"] = args.seed
            truth["frame"] = spec.key
            if truth["start_ms"] is not None:
                truth["dip_cm"] = round(dip_cm(tlog, truth["start_ms"], truth["end_ms"])[0], 2)
            if it.kind == "cddp":  # each pull's, below the hover before the first
                truth["pull_dips_cm"] = [round(dip_cm(tlog, a, b, 0.3, truth["start_ms"])[0], 2)
                                         for a, b in truth["pulls_ms"]]
            (out / f"{it.name}.json").write_text(json.dumps(truth, indent=1) + "\n", encoding="utf-8")
            asked = it.params.get("depth_cm", it.params.get("depths_cm"))
            dips = truth.get("pull_dips_cm", truth.get("dip_cm"))
            dip = f", dip {dips} cm" + (f" (asked {asked})" if asked else "") if dips is not None else ""
            log(f"{it.name}: {frames} frames{dip}")
    log(f"done: {len(items)} recordings in {out}")
    return 0


# --------------------------------------------------------------------------------------------
# Scoring


class _TeePath(DetectionPath):
    """The product's detection path, handing every feature batch it processed to ``sink``."""

    def __init__(self, airframe: Profile, base: Profile, models: Sequence[Model],
                 sink: Callable[[FeatureBatch], None], extra_features: Iterable[str]) -> None:
        super().__init__(airframe, base, models, extra_features=extra_features)
        self.sink = sink
        self.found: list[Finding] = []

    def pull(self) -> list[Finding]:
        found = super().pull()
        self.found.extend(found)
        for b in self.last_batches:
            self.sink(b)
        return found


@dataclass
class Detected:
    """One recording's truth and each detector's detection times (µs)."""

    name: str
    truth: dict[str, Any]
    fired: dict[str, list[float]]
    peak_tid_e_z: float
    peak_e_z: float
    hover: bool
    trace: tuple[np.ndarray, np.ndarray, np.ndarray]  # (µs, physical e_z, TID e_z) at 100 Hz


def detect(tlog: Path, truth: dict[str, Any], air: Profile, base: Profile, model: Model,
           thresholds: dict[str, float], paper_weights: Any) -> Detected:
    """Replay ``tlog`` through the detection path; the thresholds and the paper's network beside
    it on the same TID stream (companion.train.evaluate.run_job's pattern)."""
    steps = Steps(("e_z",), model.card.decimation)
    runs: list[tuple[list[np.ndarray], list[np.ndarray]]] = []
    paper = None
    paper_fired: list[float] = []
    if paper_weights is not None:
        from companion.train.papernet import WARM_S, PaperDetector

        paper = PaperDetector(paper_weights, warm_s=WARM_S)
    kept: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def sink(batch: FeatureBatch) -> None:
        if not len(batch):
            return
        v = batch.tid
        kept.append((batch.time_us, batch.physical["e_z"], v["e_z"]))
        if paper is not None:
            got, _ = paper.push(batch.time_us, *(v[k] for k in PAPER_INPUTS))
            paper_fired.extend(float(t) for t in got)
        for seg in steps.push(batch):
            if seg.start or not runs:  # the threshold's rule restarts with the detector's
                runs.append(([], []))
            runs[-1][0].append(seg.time_us)
            runs[-1][1].append(seg.x[:, 0])

    path = _TeePath(air, base, [model], sink, PAPER_INPUTS if paper is not None else ())
    result = replay(path, read_tlog(tlog))
    fired: dict[str, list[float]] = {"model": [f.time_us for f in path.found]}
    n_events = sum(1 for e in result.events if e["event"] == "detection")
    assert n_events == len(path.found), (tlog, n_events, len(path.found))
    for label, thr in thresholds.items():
        fired[label] = []
        for ts, xs in runs:
            t, x = np.concatenate(ts), np.concatenate(xs)
            fired[label].extend(t[threshold_fired(x, thr, model.card.persistence_steps)].tolist())
    if paper is not None:
        fired["paper"] = paper_fired
    t_us = np.concatenate([k[0] for k in kept])
    force = ForceObserver.for_profile(base).run(np.concatenate([k[2] for k in kept]))
    for label, (f_n, hold_s, k) in OBSERVER_RULES.items():
        fired[label] = SustainedForce(f_n, hold_s, k).run(t_us, force)
    phys = np.concatenate([k[1] for k in kept])
    tid = np.concatenate([k[2] for k in kept])
    if truth["start_ms"] is not None:
        win = (t_us >= truth["start_ms"] * 1e3) & (t_us <= truth["end_ms"] * 1e3 + 1e6)
    else:
        win = np.isfinite(tid)
    peak_tid = float(np.nanmax(tid[win])) if np.isfinite(tid[win]).any() else math.nan
    peak = float(np.nanmax(phys[win])) if np.isfinite(phys[win]).any() else math.nan
    trace = (t_us[::10][: len(t_us) // 10], _blocks(phys, 10), _blocks(tid, 10))
    return Detected(tlog.stem, truth, fired, peak_tid, peak, bool(result.summary["hover"]), trace)


def _blocks(x: np.ndarray, k: int) -> np.ndarray:
    """Means of ``k`` consecutive samples (NaN where a block has none finite)."""
    blocks = x[: len(x) // k * k].reshape(-1, k)
    ok = np.isfinite(blocks)
    total = np.where(ok, blocks, 0.0).sum(axis=1)
    return np.where(ok.any(axis=1), total / np.maximum(ok.sum(axis=1), 1), np.nan)


def interactions(truth: dict[str, Any], isp: str) -> tuple[Interaction, ...]:
    """The recording's labelled interaction: a pull (single or double) is the model's ISP (for a
    CDDP model only a double pull); anything else keeps its own kind (a negative)."""
    if truth["start_ms"] is None:
        return ()
    kind = truth["kind"]
    if truth["positive"] and (isp != "cddp" or kind == "cddp"):
        kind = isp
    return (Interaction(kind, truth["start_ms"] * 1e3, truth["end_ms"] * 1e3,
                        tuple((a * 1e3, b * 1e3) for a, b in truth["pulls_ms"])),)


def _duration(truth: dict[str, Any]) -> float | None:
    if truth["start_ms"] is None:
        return None
    return (truth["end_ms"] - truth["start_ms"]) / 1e3


def _cell(s: Score, positive: bool) -> str:
    if positive:
        text = f"{s.latencies_s[0]:.2f} s" if s.detected else "**miss**"
        return text + (f" +{s.false_detections}" if s.false_detections else "")
    return "·" if not s.false_detections else f"**{s.false_detections} false**"


def score(args: argparse.Namespace) -> int:
    folder = Path(args.dir)
    air, base = load_profile(args.profile), load_profile(args.base)
    model = load_model(args.model)
    model.check_tid(base)
    isp = model.card.isp
    b = model.card.evaluation.get("baseline")
    thresholds = {f"e_z > {THRESHOLD_M * 100:g} cm": THRESHOLD_M}
    if isinstance(b, dict) and b.get("feature") == "e_z":
        thresholds[f"e_z > card {float(b['threshold']) * 100:.1f} cm"] = float(b["threshold"])
    paper_weights = None
    try:
        from companion.train import papernet

        paper_weights = papernet.PaperWeights.load(papernet.PAPER_NETWORK_DIR)
    except (ImportError, ModelError) as exc:
        print(f"note: the paper's network does not run here: {exc}", file=sys.stderr)
    labels = {"model": f"model {Path(args.model).name}", **{k: k for k in thresholds},
              **{k: k for k in OBSERVER_RULES}}
    if paper_weights is not None:
        labels["paper"] = "paper network"
    tlogs = sorted(p for p in folder.glob("*.tlog") if p.with_suffix(".json").is_file())
    if not tlogs:
        print(f"{folder}: no NAME.tlog with a NAME.json beside it", file=sys.stderr)
        return 2
    done: list[Detected] = []
    t_start = time.monotonic()
    for p in tlogs:
        truth = json.loads(p.with_suffix(".json").read_text(encoding="utf-8"))
        done.append(detect(p, truth, air, base, model, thresholds, paper_weights))
        print(f"[{time.monotonic() - t_start:5.1f} s] {p.name}", file=sys.stderr, flush=True)
    totals = {k: Score() for k in labels}
    rows = []
    for d in done:
        inter = interactions(d.truth, isp)
        positive = any(i.kind == isp for i in inter)
        cells = []
        for k in labels:
            s = score_recording(d.name, inter, d.fired[k], isp, DEFAULT_GRACE_S)
            totals[k].add(s)
            cells.append(_cell(s, positive))
        dur = _duration(d.truth)
        rows.append([d.name, d.truth["kind"] + (" (+)" if positive else ""),
                     "—" if dur is None else f"{dur:.2f}", f"{100 * d.peak_e_z:.1f}",
                     f"{100 * d.peak_tid_e_z:.1f}", *cells])
        if not d.hover:
            rows[-1][0] += " (no hover declared)"
    print(f"\n### {folder}: {len(done)} recordings, {air.name} → {base.name} TID, ISP {isp}\n")
    print("Per detector: latency from the contact's start (positives) or false detections; "
          "`·` nothing fired; `+N` false detections beside a found pull. Peak e_z over the contact "
          "and the second after (for hover, the whole hover), measured and in the TID domain.\n")
    head = ["recording", "kind", "contact s", "peak e_z cm", "TID e_z cm", *labels.values()]
    _table(head, rows)
    print("\n### Summary\n")
    srows = []
    for k, s in totals.items():
        by = {name: s.by_length.get(name, [0, 0]) for name, _, _ in LENGTHS}
        srows.append([labels[k], f"{s.detected}/{s.interactions}", str(s.false_detections),
                      f"{s.negatives - s.negatives_clear}/{s.negatives}",
                      _fmt(s.latency(0.5)), _fmt(s.latency(0.95)),
                      *(f"{f}/{n}" for f, n in by.values())])
    _table(["detector", "found", "false detections", "negatives that fired", "latency p50 s",
            "latency p95 s", *(name for name, _, _ in LENGTHS)], srows)
    if args.plot:
        plot(done, Path(args.plot), labels)
    return 0


def _fmt(x: float) -> str:
    return "—" if math.isnan(x) else f"{x:.2f}"


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---" for _ in head) + "|")
    for r in rows:
        print("| " + " | ".join(r) + " |")


def plot(done: Sequence[Detected], folder: Path, labels: dict[str, str]) -> None:
    """One PNG a recording: e_z measured and in the TID domain, the SITL input, detections."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    colours = dict(zip(labels, ("magenta", "tab:green", "tab:olive", "tab:red"), strict=False))
    for d in done:
        t_us, phys, tid = d.trace
        t0 = (d.truth["start_ms"] * 1e3) if d.truth["start_ms"] is not None else float(t_us[0]) + 5e6
        fig, (ax, ax2) = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True, height_ratios=(3, 1))
        ax.plot((t_us - t0) / 1e6, 100 * phys, lw=0.9, label="e_z measured")
        ax.plot((t_us - t0) / 1e6, 100 * tid, lw=0.9, label="e_z TID")
        ax.set_ylabel("e_z (cm, + below target)")
        for k, times in d.fired.items():
            for j, t in enumerate(times):
                ax.axvline((t - t0) / 1e6, color=colours.get(k, "k"), lw=1.0, ls="--",
                           label=labels[k] if j == 0 else None)
        for a, b_ in d.truth["pulls_ms"] or ([[d.truth["start_ms"], d.truth["end_ms"]]]
                                            if d.truth["start_ms"] is not None else []):
            for axis in (ax, ax2):
                axis.axvspan((a * 1e3 - t0) / 1e6, (b_ * 1e3 - t0) / 1e6, color="0.9", zorder=0)
        sig = d.truth.get("wind") or d.truth["shove"]
        if sig:
            ts = np.array([x[0] for x in sig], float)
            vs = np.array([x[1] for x in sig], float)
            ax2.step((ts * 1e3 - t0) / 1e6, vs, where="post", color="k", lw=0.9)
        ax2.set_ylabel("wind m/s" if d.truth.get("wind") else "SIM_SHOVE m/s²")
        ax2.set_xlabel("s from the contact")
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
        ax2.grid(alpha=0.3)
        ax.set_title(f"{d.name}: {d.truth['kind']} {json.dumps(d.truth['params'])[:150]}", fontsize=8)
        fig.tight_layout()
        fig.savefig(folder / f"{d.name}.png", dpi=90)
        plt.close(fig)


# --------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record", help="fly the schedule on SITL; a tlog and a truth JSON each")
    r.add_argument("--out", required=True, metavar="DIR")
    r.add_argument("--frame", default="quad", choices=sorted(proof.FRAMES))
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--instance", type=int, default=None, help="SITL instance (default: the first free)")
    r.add_argument("--limit", type=int, default=None, help="fly only the first N of the schedule (a trial)")
    r.set_defaults(func=record)
    s = sub.add_parser("score", help="replay every tlog of DIR; the detectors' table")
    s.add_argument("dir", metavar="DIR")
    s.add_argument("--model", required=True, metavar="MODEL_DIR")
    s.add_argument("--profile", default=str(ROOT / "airframes" / "arducopter-sitl-quad.yaml"))
    s.add_argument("--base", default=str(ROOT / "airframes" / "qdrone-base.yaml"))
    s.add_argument("--plot", metavar="DIR", help="also draw each recording's e_z into DIR/NAME.png")
    s.set_defaults(func=score)
    args = ap.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
