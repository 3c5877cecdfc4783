"""The proof of ``companion identify`` on ArduCopter SITL: frames of different mass, thrust and
gains, each identified from its own excitation flight (flown by the product over the companion
port, as a user would), then judged on what the fit never saw: SITL's own shoves.

* prediction: the identified loop's error response to the shove's known acceleration against the
  altitude error SITL flew (R²);
* transfer: the same force on two frames; their raw e_z, ‖a‖ and tilt against the TID's mapping
  of one into the other, for each TID variant.

Used by ``tests/sitl/test_identify_sitl.py`` (asserts) and ``bench/identify_sitl.py`` (the table).
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from companion.identify import error_response
from companion.messages import Attitude, LocalPositionNed
from companion.pipeline import FeaturePipeline, concat
from companion.profile import Loop, Profile, load_profile
from companion.sim.ardupilot import ArduCopterSitl
from companion.tid import Variant
from companion.tlog import read_tlog

SHARED_SITL = Path(__file__).resolve().parents[2].parent / "shared" / "sitl"


@dataclass(frozen=True)
class FrameSpec:
    """One SITL airframe: its launcher frame, the mass its model flies, extra parameters."""

    key: str
    frame: str
    mass_kg: float
    defaults: tuple[str, ...] = ()
    height_m: float = 5.0


FRAMES: dict[str, FrameSpec] = {
    # SITL's built-in model: 3 kg (libraries/SITL/SIM_Frame.h, default_model.mass)
    "quad": FrameSpec("quad", "+", 3.0),
    "hexa": FrameSpec("hexa", "hexa", 3.0),
    # frames/freestyle.json: 0.8 kg, hover throttle 0.125, its own gains (freestyle.param)
    "freestyle": FrameSpec("freestyle", "quad:frames/freestyle.json", 0.8,
                           (str(SHARED_SITL / "frames" / "freestyle.param"),)),
    # frames/Callisto.json: a 32.5 kg octa-quad with its own gains
    # (octa-gripper.parm: its eighth motor on SERVO8, where the launcher puts the gripper)
    "callisto": FrameSpec("callisto", "octa-quad:frames/Callisto.json", 32.5,
                          (str(SHARED_SITL / "frames" / "Callisto.param"),
                           str(Path(__file__).resolve().parent / "octa-gripper.parm")), height_m=8.0),
}


def raised_cosine(peak: float, duration_s: float) -> Callable[[float], float]:
    """A pull's acceleration profile: 0 → peak → 0 over the duration (m/s², body z down)."""
    def f(t: float) -> float:
        return 0.5 * peak * (1.0 - math.cos(2.0 * math.pi * min(max(t / duration_s, 0.0), 1.0)))
    return f


@dataclass
class Shove:
    force_n: float
    duration_s: float
    truth: list[tuple[int, float]]  # (time_boot_ms, SIM_SHOVE_Z set), the last at the end
    tlog: Path


@dataclass
class Twist:
    peak_rad_s2: float
    duration_s: float
    truth: list[tuple[int, float]]  # (time_boot_ms, SIM_TWIST_Z set)
    tlog: Path


@dataclass
class FrameRun:
    spec: FrameSpec
    profile_path: Path
    excitation_tlog: Path
    shoves: list[Shove] = field(default_factory=list)
    twists: list[Twist] = field(default_factory=list)
    boot_s: float = 0.0
    excitation_s: float = 0.0  # wall seconds of `companion identify --connection`
    aborted: str | None = None
    output: str = ""

    @property
    def profile(self) -> Profile:
        return load_profile(self.profile_path)


def fly_frame(sitl: ArduCopterSitl, spec: FrameSpec, workdir: Path, forces_n: Sequence[float],
              *, shove_s: float = 1.5, twists_rad_s2: Sequence[float] = (2.0,)) -> FrameRun:
    """Hover ``spec``'s frame, let the product fly and record its excitation over the companion
    port and identify it, then shove it with each force (the same raised cosine) and twist it
    with each yaw acceleration while the GCS side records."""
    workdir.mkdir(parents=True, exist_ok=True)
    profile = workdir / f"arducopter-sitl-{spec.key}.yaml"
    run = FrameRun(spec, profile, profile.with_suffix(".tlog"))
    run.boot_s = sitl.hover(spec.height_m)
    sitl.sleep_sim(5.0)  # let the hover throttle settle
    # as a user runs it: the command, over the companion's own port
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "companion.cli", "identify", "--connection",
                           sitl.companion_connection, "--out", str(profile), "--mass-kg",
                           str(spec.mass_kg)], capture_output=True, text=True, timeout=600)
    run.excitation_s = time.monotonic() - t0
    run.output = done.stdout + done.stderr
    if done.returncode != 0:
        run.aborted = f"companion identify exited {done.returncode}: {run.output[-2000:]}"
        return run
    for k, force in enumerate(forces_n):
        path = workdir / f"{spec.key}-shove{k}.tlog"
        sitl.start_recording(path)
        sitl.sleep_sim(4.0)
        truth = sitl.shove(raised_cosine(force / spec.mass_kg, shove_s), shove_s)
        sitl.sleep_sim(5.0)
        sitl.stop_recording()
        run.shoves.append(Shove(force, shove_s, truth, path))
    for k, peak in enumerate(twists_rad_s2):
        path = workdir / f"{spec.key}-twist{k}.tlog"
        sitl.start_recording(path)
        sitl.sleep_sim(4.0)
        truth = sitl.twist(raised_cosine(peak, shove_s), shove_s)
        sitl.sleep_sim(5.0)
        sitl.stop_recording()
        run.twists.append(Twist(peak, shove_s, truth, path))
    return run


def identified(run: FrameRun, loop: str) -> dict[str, object]:
    """The profile's ``identified`` record of ``loop`` (what companion identify wrote)."""
    doc = yaml.safe_load(run.profile_path.read_text(encoding="utf-8"))
    return dict(doc["loops"][loop].get("identified", {}))


# --------------------------------------------------------------------------------------------
# Prediction


RATE = 400.0


def _altitude(tlog: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t s, z up) of the autopilot's LOCAL_POSITION_NED in a GCS-side recording."""
    rows = [(r.received.message.time_boot_ms / 1e3, -r.received.message.z) for r in read_tlog(tlog)
            if isinstance(r.received.message, LocalPositionNed) and r.received.system_id == 1
            and r.received.component_id == 1]
    a = np.array(sorted(set(rows)))
    return a[:, 0], a[:, 1]


def _yaw(tlog: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t s, unwrapped yaw rad) of the autopilot's ATTITUDE in a GCS-side recording."""
    rows = sorted({(r.received.message.time_boot_ms / 1e3, r.received.message.yaw)
                   for r in read_tlog(tlog) if isinstance(r.received.message, Attitude)
                   and r.received.system_id == 1 and r.received.component_id == 1})
    a = np.array(rows)
    return a[:, 0], np.unwrap(a[:, 1])


def _prediction(loop: Loop, t_x: np.ndarray, x: np.ndarray, truth: list[tuple[int, float]],
                sign: float, after_s: float) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    t0 = truth[0][0] / 1e3
    t_end = truth[-1][0] / 1e3
    grid = np.arange(t0 - 2.0, t_end + after_s, 1.0 / RATE)
    ref = float(np.mean(x[(t_x > t0 - 2.0) & (t_x < t0)]))
    e_meas = ref - np.interp(grid, t_x, x)
    times = np.array([ms / 1e3 for ms, _ in truth])
    values = np.array([v for _, v in truth])
    idx = np.searchsorted(times, grid, side="right") - 1
    applied = np.where((idx >= 0) & (grid < t_end), values[np.clip(idx, 0, None)], 0.0)
    e_pred = error_response(loop, grid, sign * applied)
    ss = float(np.sum((e_meas - e_meas.mean()) ** 2))
    r2 = 1.0 - float(np.sum((e_meas - e_pred) ** 2)) / ss
    return r2, grid - t0, e_meas, e_pred


def shove_prediction(profile: Profile, shove: Shove, *, after_s: float = 4.0
                     ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """(R², t, measured e_z, predicted e_z) over the shove and ``after_s`` after it.

    The truth is what the harness set: SIM_SHOVE_Z (body z, down) held between settings; at
    hover the body z is the world's down, so the external acceleration up is its negative."""
    t_pos, z = _altitude(shove.tlog)
    return _prediction(profile.loops.altitude, t_pos, z, shove.truth, -1.0, after_s)


def twist_prediction(profile: Profile, twist: Twist, *, after_s: float = 4.0
                     ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """(R², t, measured yaw error, predicted) for a SIM_TWIST_Z (body z, down: yaw's own axis)
    held between settings. E/A does not depend on the inertia (an assumed number)."""
    t_att, yaw = _yaw(twist.tlog)
    return _prediction(profile.loops.yaw, t_att, yaw, twist.truth, 1.0, after_s)


# --------------------------------------------------------------------------------------------
# Transfer


FEATURES = ("e_z", "acc_norm", "tilt")


def features(air: Profile, base: Profile, shove: Shove, variant: Variant | None,
             *, after_s: float = 4.0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per feature (t from the shove's start, value) through the product's pipeline: the
    physical feature (``variant`` None) or its TID into ``base`` with every feature's variant
    ``variant``."""
    variants = {} if variant is None else {f: variant for f in FEATURES}
    pipe = FeaturePipeline(air, base, rate_hz=1000.0, variants=variants, tid_features=FEATURES)
    batches = concat(pipe.run(r.received for r in read_tlog(shove.tlog)))
    t = batches.time_us / 1e6 - shove.truth[0][0] / 1e3
    keep = (t >= -0.5) & (t <= shove.duration_s + after_s)
    src = batches.physical if variant is None else batches.tid
    return {f: (t[keep], np.asarray(src[f])[keep]) for f in FEATURES}


def relative_rms(x: tuple[np.ndarray, np.ndarray], ref: tuple[np.ndarray, np.ndarray],
                 feature: str) -> float:
    """RMS(x − ref) / RMS(ref) on ref's times, each taken about its value before the shove (the
    hover's: ‖a‖ and the tilt carry each airframe's own noise floor and trim)."""
    t, r = ref
    v = np.interp(t, x[0], x[1])
    ok = np.isfinite(v) & np.isfinite(r)
    before = ok & (t < 0.0)
    if before.any():
        r = r - np.mean(r[before])
        v = v - np.mean(v[before])
    during = ok & (t >= 0.0)
    return float(np.sqrt(np.mean((v[during] - r[during]) ** 2)) / np.sqrt(np.mean(r[during] ** 2)))


def transfer(a: FrameRun, b: FrameRun, force_n: float,
             variants: Sequence[Variant] = ("eq14", "eq15", "eq17", "full")
             ) -> dict[str, dict[str, float]]:
    """Frame ``a`` mapped into ``b`` for the shove of ``force_n`` flown on both: per feature the
    raw difference and each variant's, relative to ``b``'s own response."""
    sa = next(s for s in a.shoves if s.force_n == force_n)
    sb = next(s for s in b.shoves if s.force_n == force_n)
    pa, pb = a.profile, b.profile
    ref = features(pb, pb, sb, None)
    out: dict[str, dict[str, float]] = {}
    raw = features(pa, pb, sa, None)
    out["raw"] = {f: relative_rms(raw[f], ref[f], f) for f in FEATURES}
    for v in variants:
        mapped = features(pa, pb, sa, v)
        out[v] = {f: relative_rms(mapped[f], ref[f], f) for f in FEATURES}
    return out
