"""An airframe's loop model from a logged flight: what ``companion identify`` does.

The TID needs, per loop, the closed loop that turns an external force into the error the
features see (:mod:`companion.loopmodel`): the plant (K_eq, T_p, τ, T_1, the mass or inertia)
and the controller. A real autopilot's controller is a cascade whose gains are its parameters,
so they are *read*, not fitted (:func:`controller_from_params`, from the PARAM_VALUE messages in
the log); the plant is *fitted*, from the motors to the motion:

    a(t) = Σ_i k_i L(pwm_i)(t) − ẋ(t) / T_1 + c,     L = e^{−τ s} / (T_p s + 1)

with a the vertical acceleration (the IMU's specific force rotated into the world, gravity
removed) for the altitude loop, and the yaw (roll) angular acceleration for the yaw (tilt) loop.
For altitude every motor counts alike (k_i = K_pwm / N on the mean PWM); for yaw and roll each
motor's deviation from the mean has its own k_i, whose signs are the motors' spin (yaw) and
side (roll). T_p and τ are found by a grid and a refinement; k, 1/T_1 and c by least squares.
The fit uses the first repetition of the excitation (or the first half of the airborne time)
and is scored by R² on the second: the held-out part.

K_eq is the acceleration per unit of the *controller's* output. For altitude that output is the
throttle (ArduPilot) or the normalised thrust (PX4), which both autopilots linearise so that
their hover value gives g: K_eq = g / hover thrust (MOT_THST_HOVER, MPC_THR_HOVER). The fit
gives the same in PWM units (K_pwm), so their ratio is the motors' PWM per unit of throttle at
hover, measured. ArduPilot's mixer adds a yaw or roll output to each motor with a factor
normalised to ±0.5, so for those axes K_eq = 0.5 · (PWM per throttle) · Σ k_i² / max |k_i|.

Refused with an :class:`IdentifyError` naming why: a missing stream or parameter, an
excitation too small to identify anything, or a held-out R² below :data:`MIN_R2`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from itertools import combinations
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy import optimize, signal

from companion.errors import CompanionError
from companion.frames import GRAVITY, down_axis_frd
from companion.loopmodel import Cascade, Pid
from companion.messages import (
    Attitude,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    ParamValue,
    PidTuning,
    PositionTargetLocalNed,
    ServoOutputRaw,
)
from companion.pipeline import Binding
from companion.profile import Loop
from companion.tlog import read_tlog
from companion.vehicle import Flavour, flavour_of

Array = NDArray[np.float64]

RATE_HZ = 400.0
"""The grid every stream is interpolated onto (τ is resolved to 1/RATE_HZ before refining)."""
MIN_R2 = 0.9
"""The held-out R² below which a loop is refused (or, for tilt and yaw, left assumed)."""
MIN_ALTITUDE_SPAN_M = 0.03
"""The least altitude excursion (5th to 95th percentile) that counts as an excitation."""
MIN_YAW_SPAN_RAD = math.radians(3.0)
MIXER_FIT_HZ = 10.0
"""The low-pass on both sides of the motors-per-unit-of-output regression (PID_TUNING's jitter)."""
AIRBORNE_MIN_M = 0.5
"""Samples with the motors running this far above where they stood still count as airborne."""

ARDUPILOT_THROTTLE_CUTOFF_HZ = 2.0
"""ArduCopter's POSCONTROL_THROTTLE_CUTOFF_FREQ_HZ: the motors' filter on the altitude
controller's throttle, a constant of its code, not a parameter (AC_PosControl.cpp)."""


class IdentifyError(CompanionError):
    """Raised when a flight cannot identify a loop: what is missing or too poor, and why."""


# --------------------------------------------------------------------------------------------
# The flight


@dataclass
class Flight:
    """A log's streams on one uniform grid of the autopilot's clock (seconds since boot)."""

    path: str
    flavour: Flavour
    params: dict[str, float]
    t: Array
    z_up: Array  # m, up
    vz_up: Array
    a_up: Array  # inertial vertical acceleration, up, from the IMU and the attitude
    roll: Array
    pitch: Array
    yaw: Array  # unwrapped
    rollspeed: Array
    yawspeed: Array
    pwm: Array  # (n, motors)
    motors: int
    target_z_up: Array  # NaN where the log has no position target
    airborne: NDArray[np.bool_]
    segments: list[dict[str, object]] = field(default_factory=list)
    rates_hz: dict[str, float] = field(default_factory=dict)
    #: ArduPilot's PID_TUNING output (ff + p + i + d) per axis (1 roll, 3 yaw, 4 accz), on the
    #: grid, where the log has it (NaN outside its span)
    pid_out: dict[int, Array] = field(default_factory=dict)


_FRAME_CLASS_MOTORS = {1: 4, 2: 6, 3: 8, 4: 8, 5: 6, 7: 3, 12: 12, 14: 10}
"""ArduPilot FRAME_CLASS → motor outputs (quad, hexa, octa, octa-quad, Y6, tri, dodeca-hexa,
deca)."""


def load_flight(path: str | Path, *, motors: int | None = None) -> Flight:
    """Read a ``.tlog``: bind to its autopilot, put the streams on :data:`RATE_HZ`'s grid.

    Raises :class:`IdentifyError` naming a stream the log lacks (ATTITUDE, LOCAL_POSITION_NED,
    HIGHRES_IMU, SERVO_OUTPUT_RAW) or when it holds no parameters.
    """
    p = Path(path)
    binding = Binding()
    flavour: Flavour | None = None
    params: dict[str, float] = {}
    att: list[tuple[float, ...]] = []
    pos: list[tuple[float, ...]] = []
    imu: list[tuple[float, ...]] = []
    srv: list[tuple[float, ...]] = []
    tgt: list[tuple[float, ...]] = []
    pid: dict[int, list[tuple[float, float]]] = {}
    clock: list[tuple[float, float]] = []  # (logger µs, autopilot s) of the ATTITUDEs
    servo_wraps, last_servo = 0, -1.0
    for rec in read_tlog(p):
        rx = rec.received
        m = rx.message
        if isinstance(m, Heartbeat) and flavour is None and binding.system_id is None:
            flavour = flavour_of(m.autopilot)
        if not binding.accepts(rx):
            continue
        if isinstance(m, Heartbeat) and flavour is None:
            flavour = flavour_of(m.autopilot)
        elif isinstance(m, Attitude):
            att.append((m.time_boot_ms / 1e3, m.roll, m.pitch, m.yaw, m.rollspeed, m.yawspeed))
            clock.append((float(rec.t_us), m.time_boot_ms / 1e3))
        elif isinstance(m, PidTuning):
            pid.setdefault(m.axis, []).append((float(rec.t_us), m.ff + m.p + m.i + m.d))
        elif isinstance(m, LocalPositionNed):
            pos.append((m.time_boot_ms / 1e3, m.z, m.vz))
        elif isinstance(m, HighresImu):
            imu.append((m.time_usec / 1e6, m.xacc, m.yacc, m.zacc))
        elif isinstance(m, ServoOutputRaw) and m.port == 0:
            us = float(m.time_usec)
            if last_servo >= 0.0 and us + servo_wraps * 2.0**32 < last_servo - 2.0**31:
                servo_wraps += 1  # the 32-bit microsecond counter wrapped
            us += servo_wraps * 2.0**32
            last_servo = us
            srv.append((us / 1e6, *(float(v) for v in m.servo[:16])))
        elif isinstance(m, PositionTargetLocalNed):
            z = math.nan if m.type_mask & 0b100 else m.z
            tgt.append((m.time_boot_ms / 1e3, z))
        elif isinstance(m, ParamValue):
            params[m.param_id] = float(m.param_value)
    for name, rows in (("ATTITUDE", att), ("LOCAL_POSITION_NED", pos), ("HIGHRES_IMU", imu),
                       ("SERVO_OUTPUT_RAW", srv)):
        if len(rows) < 10:
            raise IdentifyError(
                f"{p}: the log has {len(rows)} {name} messages from its autopilot; expected that "
                f"stream throughout the flight (ask for it with SET_MESSAGE_INTERVAL, or let "
                f"`companion identify --connection` record the flight)")
    if not params:
        raise IdentifyError(
            f"{p}: the log holds no PARAM_VALUE message; expected the autopilot's parameters in "
            f"it (the controller's gains are read from them): fetch them while logging, or let "
            f"`companion identify --connection` record the flight")
    if flavour is None:
        raise IdentifyError(f"{p}: no HEARTBEAT from a PX4 or ArduPilot autopilot; expected one "
                            f"to know which controller's parameters to read")
    a_att, a_pos, a_imu, a_srv = (_monotonic(np.array(r, dtype=np.float64))
                                  for r in (att, pos, imu, srv))
    t0 = max(a[0, 0] for a in (a_att, a_pos, a_imu, a_srv))
    t1 = min(a[-1, 0] for a in (a_att, a_pos, a_imu, a_srv))
    if t1 - t0 < 5.0:
        raise IdentifyError(f"{p}: the streams overlap for {max(t1 - t0, 0.0):.1f} s of the "
                            f"autopilot's clock; expected a flight of a minute or more")
    t = np.arange(t0, t1, 1.0 / RATE_HZ)

    def col(a: Array, k: int) -> Array:
        return np.asarray(np.interp(t, a[:, 0], a[:, k]), dtype=np.float64)

    roll, pitch = col(a_att, 1), col(a_att, 2)
    yaw = np.asarray(np.interp(t, a_att[:, 0], np.unwrap(a_att[:, 3])), dtype=np.float64)
    r31, r32, r33 = down_axis_frd(roll, pitch)
    a_down = r31 * col(a_imu, 1) + r32 * col(a_imu, 2) + r33 * col(a_imu, 3) + GRAVITY
    n_motors = motors or _motor_count(flavour, params, a_srv)
    pwm = np.column_stack([col(a_srv, 1 + i) for i in range(n_motors)])
    z_up = -col(a_pos, 1)
    if tgt:
        a_tgt = _monotonic(np.array(tgt, dtype=np.float64))
        target = np.asarray(-np.interp(t, a_tgt[:, 0], a_tgt[:, 1], left=np.nan, right=np.nan),
                            dtype=np.float64)
    else:
        target = np.full(t.shape, np.nan)
    # airborne: the motors well above their minimum, and (where the log has the vehicle on the
    # ground, motors stopped) above the ground's height
    pwm_min = params.get("MOT_PWM_MIN", 0.0) or params.get("PWM_MAIN_MIN", 0.0) or 1000.0
    spinning = np.mean(pwm, axis=1) > pwm_min + 100.0
    airborne = spinning.copy()
    if (~spinning).any():
        ground = float(np.median(z_up[~spinning]))
        airborne &= z_up > ground + AIRBORNE_MIN_M
    rates = {name: (len(a) - 1) / (a[-1, 0] - a[0, 0]) for name, a in
             (("attitude", a_att), ("local_position_ned", a_pos), ("highres_imu", a_imu),
              ("servo_output_raw", a_srv))}
    seg_path = p.with_name(p.name + ".segments.json")
    segments: list[dict[str, object]] = []
    if seg_path.exists():
        try:
            raw = json.loads(seg_path.read_text(encoding="utf-8"))
            segments = list(raw["segments"] if isinstance(raw, dict) else raw)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise IdentifyError(f"{seg_path}: not the excitation's segment list ({exc}); "
                                f"expected what `companion identify --connection` writes") from None
    return Flight(
        path=str(p), flavour=flavour, params=params, t=t, z_up=z_up, vz_up=-col(a_pos, 2),
        a_up=-a_down, roll=roll, pitch=pitch, yaw=yaw, rollspeed=col(a_att, 4),
        yawspeed=col(a_att, 5), pwm=pwm, motors=n_motors, target_z_up=target,
        airborne=airborne, segments=segments, rates_hz=rates,
        pid_out=_pid_on_grid(pid, clock, t))


def _pid_on_grid(pid: Mapping[int, list[tuple[float, float]]], clock: list[tuple[float, float]],
                 t: Array) -> dict[int, Array]:
    """PID_TUNING carries no timestamp: each is placed on the autopilot's clock by the logger's
    stamps, through the line that maps the logger's clock onto the ATTITUDEs' (their offset, and
    the rate at which simulated time runs), fitted to the earliest arrivals (a message is late,
    never early)."""
    out: dict[int, Array] = {}
    if not pid or len(clock) < 100:
        return out
    c = np.array(clock)
    a, b = np.polyfit(c[:, 0], c[:, 1], 1)
    lateness = (a * c[:, 0] + b) - c[:, 1]
    b -= float(np.percentile(lateness, 5.0))
    for axis, rows in pid.items():
        r = np.array(rows)
        if r.shape[0] < 50:
            continue
        ts = a * r[:, 0] + b
        order = np.argsort(ts, kind="stable")
        out[axis] = np.asarray(np.interp(t, ts[order], r[order, 1], left=np.nan, right=np.nan),
                               dtype=np.float64)
    return out


def _monotonic(a: Array) -> Array:
    """Rows in time order, duplicates dropped; after a reboot (the clock going back by more
    than a second) only the rows after the last one."""
    back = np.flatnonzero(np.diff(a[:, 0]) < -1.0)
    if back.size:
        a = a[back[-1] + 1:]
    a = a[np.argsort(a[:, 0], kind="stable")]
    keep = np.concatenate([[True], np.diff(a[:, 0]) > 0.0])
    return np.asarray(a[keep], dtype=np.float64)


def _motor_count(flavour: Flavour, params: Mapping[str, float], srv: Array) -> int:
    if flavour == "ardupilot" and int(params.get("FRAME_CLASS", 0)) in _FRAME_CLASS_MOTORS:
        return _FRAME_CLASS_MOTORS[int(params["FRAME_CLASS"])]
    if flavour == "px4" and params.get("CA_ROTOR_COUNT", 0) >= 2:
        return int(params["CA_ROTOR_COUNT"])
    # the leading outputs that move while flying
    active = np.std(srv[:, 1:], axis=0) > 1.0
    n = int(np.argmin(active)) if not active.all() else active.size
    if n < 3:
        raise IdentifyError("cannot tell how many motors the vehicle has (no FRAME_CLASS or "
                            "CA_ROTOR_COUNT parameter, fewer than 3 moving outputs); expected "
                            "--motors N")
    return n


# --------------------------------------------------------------------------------------------
# The controllers, from the parameters


def _param(params: Mapping[str, float], names: str | Sequence[str], used: dict[str, float],
           missing: list[str], default: float | None = None) -> float:
    for n in (names,) if isinstance(names, str) else names:
        if n in params:
            used[n] = params[n]
            return params[n]
    if default is not None:
        return default
    missing.append(names if isinstance(names, str) else names[0])
    return math.nan


def controller_from_params(flavour: Flavour, loop: str, params: Mapping[str, float]
                           ) -> tuple[Cascade, dict[str, float]]:
    """The autopilot's cascade for ``loop`` (altitude, yaw, tilt) from its parameters, with the
    parameters read. Raises :class:`IdentifyError` naming every parameter that is missing."""
    used: dict[str, float] = {}
    missing: list[str] = []

    def g(names: str | Sequence[str], default: float | None = None) -> float:
        return _param(params, names, used, missing, default)

    if flavour == "ardupilot" and loop == "altitude":
        c = Cascade(
            outer_p=g("PSC_POSZ_P"),
            rate=Pid(P=g("PSC_VELZ_P"), I=g("PSC_VELZ_I", 0.0), D=g("PSC_VELZ_D", 0.0),
                     error_hz=g("PSC_VELZ_FLTE", 0.0), d_hz=g("PSC_VELZ_FLTD", 0.0),
                     ff=g("PSC_VELZ_FF", 0.0)),
            accel=Pid(P=g("PSC_ACCZ_P"), I=g("PSC_ACCZ_I", 0.0), D=g("PSC_ACCZ_D", 0.0),
                      error_hz=g("PSC_ACCZ_FLTE", 0.0), d_hz=g("PSC_ACCZ_FLTD", 0.0),
                      target_hz=g("PSC_ACCZ_FLTT", 0.0), ff=g("PSC_ACCZ_FF", 0.0)),
            accel_feedback_hz=g("INS_ACCEL_FILTER", 0.0),
            scale=0.1,  # throttle = 0.001 × PID(cm/s²): 0.1 per m/s²
            output_hz=ARDUPILOT_THROTTLE_CUTOFF_HZ,
        )
    elif flavour == "ardupilot" and loop in ("yaw", "tilt"):
        ax = "YAW" if loop == "yaw" else "RLL"
        c = Cascade(
            outer_p=g(f"ATC_ANG_{ax}_P"),
            rate=Pid(P=g(f"ATC_RAT_{ax}_P"), I=g(f"ATC_RAT_{ax}_I", 0.0), D=g(f"ATC_RAT_{ax}_D", 0.0),
                     error_hz=g(f"ATC_RAT_{ax}_FLTE", 0.0), d_hz=g(f"ATC_RAT_{ax}_FLTD", 0.0),
                     target_hz=g(f"ATC_RAT_{ax}_FLTT", 0.0), ff=g(f"ATC_RAT_{ax}_FF", 0.0)),
            rate_feedback_hz=g("INS_GYRO_FILTER", 0.0),
            scale=1.0, output_hz=0.0,
        )
    elif flavour == "px4" and loop == "altitude":
        hover = g("MPC_THR_HOVER")
        c = Cascade(
            outer_p=g("MPC_Z_P"),
            rate=Pid(P=g("MPC_Z_VEL_P_ACC"), I=g("MPC_Z_VEL_I_ACC", 0.0),
                     D=g("MPC_Z_VEL_D_ACC", 0.0), d_hz=g("MPC_VELD_LP", 0.0)),
            scale=hover / GRAVITY,  # thrust = acceleration × hover thrust / g
            output_hz=0.0,
        )
    elif flavour == "px4" and loop in ("yaw", "tilt"):
        ax = "YAW" if loop == "yaw" else "ROLL"
        k = g(f"MC_{ax}RATE_K", 1.0)
        c = Cascade(
            outer_p=g(f"MC_{ax}_P"),
            rate=Pid(P=k * g(f"MC_{ax}RATE_P"), I=k * g(f"MC_{ax}RATE_I", 0.0),
                     D=k * g(f"MC_{ax}RATE_D", 0.0), d_hz=g("IMU_DGYRO_CUTOFF", 0.0),
                     ff=g(f"MC_{ax}RATE_FF", 0.0)),
            rate_feedback_hz=g("IMU_GYRO_CUTOFF", 0.0),
            scale=1.0, output_hz=0.0,
        )
    else:
        raise IdentifyError(f"no controller model for the {loop} loop of {flavour}")
    if missing:
        raise IdentifyError(
            f"the log's parameters lack {', '.join(sorted(set(missing)))}: expected the {flavour} "
            f"{loop} controller's gains (is this a multicopter on {flavour}?)")
    return c, used


def hover_thrust(flight: Flight) -> tuple[float, str, list[str]]:
    """The hover throttle / thrust (0–1) the altitude controller's output reaches at hover, its
    source and notes.

    ArduPilot: ``MOT_THST_HOVER`` as last logged when the autopilot learns it in flight
    (MOT_HOVER_LEARN ≠ 0, its default); with learning off the parameter may be stale, so the
    throttle is worked out from the motors' hover PWM through ArduPilot's own thrust curve
    (MOT_PWM_MIN/MAX, MOT_SPIN_MIN/MAX, MOT_THST_EXPO; battery and air-density compensation
    left out). PX4: ``MPC_THR_HOVER``.
    """
    params = flight.params
    name = "MOT_THST_HOVER" if flight.flavour == "ardupilot" else "MPC_THR_HOVER"
    v = params.get(name)
    notes: list[str] = []
    curve = _ardupilot_curve_hover(flight) if flight.flavour == "ardupilot" else None
    if curve is not None:
        notes.append(f"the motors' hover PWM through ArduPilot's thrust curve gives {curve:.3f}")
    if flight.flavour == "ardupilot" and params.get("MOT_HOVER_LEARN", 2.0) == 0.0 and curve is not None:
        notes.append(f"MOT_HOVER_LEARN is 0: {name} = {v} is not learned in flight, the thrust "
                     f"curve's value is used")
        return curve, "the hover PWM through the thrust curve", notes
    if v is None or not 0.05 <= v <= 0.95:
        raise IdentifyError(f"the log's parameters give {name} = {v}; expected the hover thrust "
                            f"between 0.05 and 0.95 (K_eq = g / hover thrust)")
    if curve is not None and abs(curve - v) > 0.15 * v:
        notes.append(f"{name} {v:.3f} and the thrust curve's {curve:.3f} differ by more than 15 %: "
                     f"check MOT_THST_EXPO and MOT_SPIN_*")
    return float(v), name, notes


def _ardupilot_curve_hover(flight: Flight) -> float | None:
    """ArduPilot's throttle at hover from the motors' median airborne PWM (AP_MotorsMulticopter:
    pwm = min + (max − min)(spin_min + (spin_max − spin_min) a), thrust = (1 − expo) a + expo a²)."""
    p = flight.params
    try:
        lo = p.get("MOT_PWM_MIN") or 1000.0
        hi = p.get("MOT_PWM_MAX") or 2000.0
        s0, s1, expo = p["MOT_SPIN_MIN"], p["MOT_SPIN_MAX"], p["MOT_THST_EXPO"]
    except KeyError:
        return None
    if not flight.airborne.any() or hi <= lo or s1 <= s0:
        return None
    pwm = float(np.median(np.mean(flight.pwm[flight.airborne], axis=1)))
    act = ((pwm - lo) / (hi - lo) - s0) / (s1 - s0)
    if not 0.0 < act < 1.0:
        return None
    return float((1.0 - expo) * act + expo * act * act)


# --------------------------------------------------------------------------------------------
# Fitting the plant


@dataclass(frozen=True)
class PlantFit:
    """a = Σ k_i L(u_i) − rate / T_1 + c, L = e^{−τ s}/(T_p s + 1), and how well it predicts."""

    k: tuple[float, ...]
    inv_T_1: float
    c: float
    T_p: float
    tau: float
    r2_fit: float
    r2_holdout: float
    samples_fit: int
    samples_holdout: int

    @property
    def T_1(self) -> float:
        """The drag time constant (s); capped at 100 s where the fit finds no drag."""
        return 100.0 if self.inv_T_1 <= 0.01 else 1.0 / self.inv_T_1


def lag(u: Array, T_p: float, tau: float, rate_hz: float = RATE_HZ) -> Array:
    """u (one column per input, or one input) through e^{−τ s}/(T_p s + 1): the exact
    first-order response of held samples, then a delay by linear interpolation; at rest at u[0]
    before the start."""
    a = math.exp(-1.0 / (rate_hz * T_p))
    y = np.asarray(signal.lfilter([1.0 - a], [1.0, -a], u - u[0], axis=0) + u[0], dtype=np.float64)
    shift = tau * rate_hz
    if shift <= 0.0:
        return y
    k, frac = int(shift), shift - int(shift)
    # y(t − shift) = (1 − frac) y[i − k] + frac y[i − k − 1], y[j < 0] = y[0]
    pad = np.concatenate([np.repeat(y[:1], k + 1, axis=0), y])
    n = y.shape[0]
    return np.asarray((1.0 - frac) * pad[1:n + 1] + frac * pad[:n], dtype=np.float64)


def r2(y: Array, yhat: Array) -> float:
    ss = float(np.sum((y - np.mean(y)) ** 2))
    return 1.0 - float(np.sum((y - yhat) ** 2)) / ss if ss > 0.0 else -math.inf


def fit_plant(u: Array, accel: Array, rate: Array, fit: NDArray[np.bool_],
              holdout: NDArray[np.bool_], *, rate_hz: float = RATE_HZ) -> PlantFit:
    """Fit ``accel = Σ k_i L(u_i) − rate / T_1 + c`` on ``fit``, score it on ``holdout``.

    ``u`` has one column per input. A grid over T_p (2 ms–0.5 s) and τ (0–0.15 s), then a
    Nelder–Mead refinement of both; least squares for the rest at each point.
    """
    u2 = u.reshape(len(u), -1)

    def solve(tp: float, tau: float) -> tuple[float, Array]:
        x = np.column_stack([lag(u2, tp, tau, rate_hz), -rate, np.ones_like(rate)])
        theta = np.asarray(np.linalg.lstsq(x[fit], accel[fit], rcond=None)[0], dtype=np.float64)
        resid = accel[fit] - x[fit] @ theta
        return float(resid @ resid), theta

    best = (math.inf, 0.02, 0.0)
    for tau in np.arange(0.0, 0.1501, 0.01):
        for tp in np.geomspace(0.002, 0.5, 18):
            c, _ = solve(float(tp), float(tau))
            if c < best[0]:
                best = (c, float(tp), float(tau))

    def cost(p: Array) -> float:
        tp, tau = math.exp(p[0]), max(float(p[1]), 0.0)
        return solve(tp, tau)[0]

    res = optimize.minimize(cost, np.array([math.log(best[1]), best[2]]), method="Nelder-Mead",
                            options={"xatol": 1e-4, "fatol": 1e-9, "maxiter": 200})
    tp, tau = math.exp(float(res.x[0])), max(float(res.x[1]), 0.0)
    _, theta = solve(tp, tau)
    x = np.column_stack([lag(u2, tp, tau, rate_hz), -rate, np.ones_like(rate)])
    pred = x @ theta
    n = u2.shape[1]
    return PlantFit(k=tuple(float(v) for v in theta[:n]), inv_T_1=float(theta[n]),
                    c=float(theta[n + 1]), T_p=tp, tau=tau,
                    r2_fit=r2(accel[fit], pred[fit]), r2_holdout=r2(accel[holdout], pred[holdout]),
                    samples_fit=int(fit.sum()), samples_holdout=int(holdout.sum()))


def derivative(x: Array, rate_hz: float = RATE_HZ, cutoff_hz: float = 20.0) -> Array:
    """dx/dt, zero-phase low-passed at ``cutoff_hz`` (an angular acceleration from rates)."""
    sos = signal.butter(2, cutoff_hz, fs=rate_hz, output="sos")
    return np.asarray(np.gradient(signal.sosfiltfilt(sos, x), 1.0 / rate_hz), dtype=np.float64)


# --------------------------------------------------------------------------------------------
# Windows


def windows(flight: Flight, axis: str) -> tuple[NDArray[np.bool_], NDArray[np.bool_], str]:
    """(fit, holdout, how they were chosen) for ``axis``: the excitation's first and second
    repetition where the log carries its segments, else the airborne time's two halves."""
    t_ms = flight.t * 1e3
    segs = [s for s in flight.segments if s.get("axis") == axis]
    air = flight.airborne & _steady(flight)
    if segs:
        reps = sorted({int(str(s.get("repetition", 1))) for s in segs})
        if len(reps) >= 2:
            def mask(rep: int) -> NDArray[np.bool_]:
                m = np.zeros(t_ms.shape, dtype=bool)
                for s in segs:
                    if int(str(s.get("repetition", 1))) == rep:
                        m |= (t_ms >= float(str(s["t_start_ms"]))) & (t_ms < float(str(s["t_end_ms"])))
                return m & air
            return mask(reps[0]), mask(reps[1]), f"excitation repetitions {reps[0]} and {reps[1]}"
    idx = np.flatnonzero(air)
    if idx.size < 2 * RATE_HZ * 5:
        raise IdentifyError(f"{flight.path}: {idx.size / RATE_HZ:.1f} s of steady airborne flight; "
                            f"expected at least 10 s with an excitation")
    mid = idx[idx.size // 2]
    fit = air & (np.arange(air.size) < mid)
    return fit, air & ~fit, "the steady airborne time, first and second half"


def _steady(flight: Flight) -> NDArray[np.bool_]:
    """Away from take-off and landing: 2 s either side of climbing or sinking faster than
    1 m/s (large-signal: the controllers saturate)."""
    fast = np.abs(flight.vz_up) > 1.0
    width = int(2.0 * RATE_HZ)
    near = np.convolve(fast.astype(np.float64), np.ones(2 * width + 1), mode="same") > 0.0
    return np.asarray(~near, dtype=bool)


# --------------------------------------------------------------------------------------------
# Identification


@dataclass(frozen=True)
class LoopResult:
    """One loop as identified: the loop, the fit (None where it stayed assumed), the notes."""

    loop: Loop
    fit: PlantFit | None
    params: dict[str, float]
    notes: tuple[str, ...]
    window: str = ""


@dataclass(frozen=True)
class Identified:
    flavour: Flavour
    mass_kg: float
    loops: dict[str, LoopResult]
    spin: tuple[int, ...] | None
    pwm_per_throttle: float
    flight: Flight


def identify(flight: Flight, *, mass_kg: float, axes: Iterable[str] = ("altitude", "yaw", "tilt"),
             inertia_yaw: float | None = None, inertia_tilt: float | None = None,
             fallback: Mapping[str, Loop] | None = None) -> Identified:
    """Identify the loops of ``axes`` from ``flight``. Altitude is required; a yaw or tilt
    loop that the flight cannot identify (no excitation, a poor fit) is taken from ``fallback``
    (with the autopilot's controller) and marked assumed, with the reason in its notes."""
    axes = tuple(axes)
    results: dict[str, LoopResult] = {}
    alt = _altitude(flight, mass_kg)
    results["altitude"] = alt
    assert alt.fit is not None
    k_pwm = sum(alt.fit.k)
    pwm_per_thr = alt.loop.K_eq / k_pwm
    spin: tuple[int, ...] | None = None
    for name, inertia in (("yaw", inertia_yaw), ("tilt", inertia_tilt)):
        if name in axes:
            try:
                res, s = _attitude_loop(flight, name, alt, pwm_per_thr, inertia)
                if not _stable(res.loop):
                    raise IdentifyError(
                        f"the fitted {name} plant with the autopilot's controller would be an "
                        f"unstable loop, which the vehicle is not: the model is wrong ({res.notes[0]})")
                results[name] = res
                if name == "yaw":
                    spin = s
                continue
            except IdentifyError as exc:
                reason = str(exc)
        else:
            reason = "not asked for (--axes)"
        results[name] = _assumed(flight, name, alt, inertia, fallback, reason)
    return Identified(flight.flavour, mass_kg, results, spin, pwm_per_thr, flight)


def _altitude(flight: Flight, mass_kg: float) -> LoopResult:
    controller, used = controller_from_params(flight.flavour, "altitude", flight.params)
    hover, hover_name, hover_notes = hover_thrust(flight)
    if hover_name in flight.params:
        used[hover_name] = hover
    fit_m, hold_m, how = windows(flight, "altitude")
    for m, part in ((fit_m, "fitting"), (hold_m, "held-out")):
        zs = flight.z_up[m]
        span = float(np.percentile(zs, 95) - np.percentile(zs, 5)) if zs.size else 0.0
        if span < MIN_ALTITUDE_SPAN_M:
            raise IdentifyError(
                f"{flight.path}: the altitude moved {span * 100:.1f} cm in the {part} part "
                f"({how}); expected an excitation of at least {MIN_ALTITUDE_SPAN_M * 100:.0f} cm "
                f"(altitude doublets or steps of ±10 cm)")
    u = np.mean(flight.pwm, axis=1)
    fit = fit_plant(u, flight.a_up, flight.vz_up, fit_m, hold_m)
    if not (fit.k[0] > 0.0 and fit.r2_holdout >= MIN_R2):
        raise IdentifyError(
            f"{flight.path}: the altitude plant fits poorly (held-out R² {fit.r2_holdout:.3f}, "
            f"gain {fit.k[0]:.3g} m/s² per µs); expected R² ≥ {MIN_R2} and a positive gain: "
            f"is the excitation long enough, and are SERVO_OUTPUT_RAW's first {flight.motors} "
            f"outputs the motors?")
    loop = Loop(K_c=math.nan, K_d=math.nan, K_eq=GRAVITY / hover, T_p=fit.T_p,
                T_1=min(max(fit.T_1, 1e-3), 100.0), tau=min(fit.tau, 1.0), inertia=mass_kg,
                assumed=False, controller=controller)
    notes = (f"K_eq = g / hover throttle {hover:.4g} ({hover_name})", *hover_notes,
             "T_p, tau, T_1 fitted from the motors' mean PWM to the "
             "vertical acceleration", f"controller read from {len(used) - 1} parameters",
             f"output filter {ARDUPILOT_THROTTLE_CUTOFF_HZ:g} Hz from ArduCopter's code"
             if flight.flavour == "ardupilot" else "no output filter")
    fit = replace(fit, k=(fit.k[0] / flight.motors,) * flight.motors)  # per motor, for the sum
    return LoopResult(loop, fit, used, notes, how)


def _attitude_loop(flight: Flight, name: str, alt: LoopResult, pwm_per_thr: float,
                   inertia: float | None) -> tuple[LoopResult, tuple[int, ...] | None]:
    if flight.flavour != "ardupilot":
        raise IdentifyError(f"the {name} mixer's scale is modelled for ArduPilot only")
    controller, used = controller_from_params(flight.flavour, name, flight.params)
    assert alt.fit is not None
    angle = flight.yaw if name == "yaw" else flight.roll
    rate = flight.yawspeed if name == "yaw" else flight.rollspeed
    fit_m, hold_m, how = windows(flight, name)
    if name == "yaw":
        for m, part in ((fit_m, "fitting"), (hold_m, "held-out")):
            a = angle[m]
            span = float(np.percentile(a, 95) - np.percentile(a, 5)) if a.size else 0.0
            if span < MIN_YAW_SPAN_RAD:
                raise IdentifyError(f"the yaw moved {math.degrees(span):.1f}° in the {part} part "
                                    f"({how}); expected yaw steps of ±10°")
    dev = flight.pwm - np.mean(flight.pwm, axis=1, keepdims=True)
    accel = derivative(rate)
    spin: tuple[int, ...] | None = None
    gains = _mixer_gains(flight, name, dev)
    if gains is not None:
        # the controller's output, reconstructed from the motors through the gains PID_TUNING
        # measured: the plant is then fitted in the controller's own units, no mixer assumed
        fit = fit_plant(dev @ gains / float(gains @ gains), accel, rate, fit_m, hold_m)
        k_eq = fit.k[0]
        if name == "yaw" and int(np.sign(gains).sum()) == 0:
            spin = tuple(int(v) for v in np.sign(gains))
        how_k = (f"K_eq fitted on the {name} controller's output (ArduPilot's PID_TUNING: each "
                 f"motor moves {np.mean(np.abs(gains)):.1f} µs per unit of it)")
    elif name == "yaw":
        # the motors' deviations from their mean span roll, pitch and yaw (and sum to zero):
        # the yaw output moves them by ± the same amount, so find the balanced sign pattern
        # that explains the yaw acceleration best, then fit the plant on Σ s_i pwm_i
        pattern = _spin_pattern(dev, accel, rate, fit_m, alt.fit.T_p, alt.fit.tau)
        fit = fit_plant(dev @ pattern, accel, rate, fit_m, hold_m)
        if fit.k[0] < 0.0:
            pattern, fit = -pattern, replace(fit, k=(-fit.k[0],))
        spin = tuple(int(v) for v in pattern)
        # ArduPilot's mixer: each motor's output moves by ±0.5 × the yaw output, so Σ s_i pwm_i
        # moves by 0.5 N (PWM per throttle) per unit of it
        k_eq = 0.5 * pwm_per_thr * flight.motors * fit.k[0]
        how_k = f"K_eq = 0.5 × {flight.motors} motors × PWM per throttle ({pwm_per_thr:.1f}) × the fit's gain"
    else:
        fit = fit_plant(dev, accel, rate, fit_m, hold_m)
        k = np.array(fit.k)
        # ArduPilot's mixer: each motor gets factor_i × output, factors normalised to ±0.5
        k_eq = 0.5 * pwm_per_thr * float(np.sum(k**2) / np.max(np.abs(k)))
        how_k = f"K_eq = 0.5 × PWM per throttle ({pwm_per_thr:.1f}) × Σk²/max|k| (ArduPilot's mixer)"
    if fit.r2_holdout < MIN_R2:
        raise IdentifyError(f"the {name} plant fits poorly (held-out R² {fit.r2_holdout:.3f}, "
                            f"{how}); expected ≥ {MIN_R2}")
    guess = inertia if inertia is not None else _inertia_guess(name, alt.loop.inertia)
    loop = Loop(K_c=math.nan, K_d=math.nan, K_eq=k_eq, T_p=fit.T_p,
                T_1=min(max(fit.T_1, 1e-3), 100.0), tau=min(fit.tau, 1.0), inertia=guess,
                assumed=inertia is None, controller=controller)
    notes = (how_k,
             "T_p, tau, T_1 fitted from the motors' PWM deviations to the "
             f"{'yaw' if name == 'yaw' else 'roll'} acceleration"
             + (f", spin {''.join('+' if v > 0 else '-' for v in spin)} measured" if spin else ""),
             "inertia given" if inertia is not None else
             "inertia assumed: scaled from the base QDrone's by mass^(5/3); give --inertia-"
             f"{name} to replace it")
    return LoopResult(loop, fit, used, notes, how), spin


def _mixer_gains(flight: Flight, name: str, dev: Array) -> Array | None:
    """Each motor's PWM (about the motors' mean) per unit of the controller's output, from
    ArduPilot's PID_TUNING where the log has it for this axis (yaw 3, roll 1), by least squares
    over the airborne time with no motor at its limit; None without it, or where it does not
    explain the motors (R² < 0.9)."""
    raw = flight.pid_out.get(3 if name == "yaw" else 1)
    if raw is None or not flight.airborne.any():
        return None
    # a motor at its limit cannot follow the mixer (a light, powerful airframe hovering at 12 %
    # throttle runs out of yaw at its minimum): only the samples where none is clipped
    pwm = flight.pwm[flight.airborne]
    unclipped = np.all((flight.pwm > pwm.min(axis=0) + 2.0) & (flight.pwm < pwm.max(axis=0) - 2.0), axis=1)
    # both sides low-passed (zero phase): PID_TUNING is sampled at 100 Hz and placed by its arrival,
    # whose jitter is tens of ms, noise in the regressor that would bias the gains low
    sos = signal.butter(2, MIXER_FIT_HZ, fs=RATE_HZ, output="sos")
    dev = np.asarray(signal.sosfiltfilt(sos, dev, axis=0), dtype=np.float64)
    best: tuple[float, Array] | None = None
    # PID_TUNING has no timestamp and its arrival lags by tens of ms: the motors' PWM comes
    # from the same loop iteration, so the shift that explains them best is the alignment
    for shift in range(-int(0.1 * RATE_HZ), int(0.1 * RATE_HZ) + 1, 2):
        shifted = np.roll(raw, shift)
        ok = np.isfinite(shifted) & flight.airborne & unclipped
        u = np.asarray(signal.sosfiltfilt(sos, np.where(np.isfinite(shifted), shifted, 0.0)),
                       dtype=np.float64)
        if shift > 0:
            ok[:shift] = False
        elif shift < 0:
            ok[shift:] = False
        if ok.sum() < RATE_HZ * 10 or float(np.std(u[ok])) == 0.0:
            continue
        x = np.column_stack([u[ok], np.ones(int(ok.sum()))])
        gains = np.asarray(np.linalg.lstsq(x, dev[ok], rcond=None)[0][0], dtype=np.float64)
        fit = r2(u[ok], dev[ok] @ gains / float(gains @ gains))
        if best is None or fit > best[0]:
            best = (fit, gains)
    return best[1] if best is not None and best[0] >= MIN_R2 else None


def _spin_pattern(dev: Array, accel: Array, rate: Array, fit: NDArray[np.bool_], T_p: float,
                  tau: float) -> Array:
    """The balanced ±1 pattern s (as many + as −, s_0 = +1) whose Σ s_i L(pwm_i) explains the
    yaw acceleration best in least squares (with −rate/T_1 and a constant)."""
    n = dev.shape[1]
    if n % 2:
        raise IdentifyError(f"{n} motors: the yaw mixer of an odd motor count (a tricopter's "
                            f"tilting servo) is not modelled")
    lagged = lag(dev, T_p, tau)[fit]
    best: tuple[float, Array] | None = None
    for rest in combinations(range(1, n), n // 2 - 1):
        s = -np.ones(n)
        s[[0, *rest]] = 1.0
        x = np.column_stack([lagged @ s, -rate[fit], np.ones(int(fit.sum()))])
        theta = np.linalg.lstsq(x, accel[fit], rcond=None)[0]
        cost = float(np.sum((accel[fit] - x @ theta) ** 2))
        if best is None or cost < best[0]:
            best = (cost, s)
    assert best is not None
    return best[1]


_BASE_INERTIA = {"yaw": 0.0148, "tilt": 0.0100}  # the QDrone's (airframes/qdrone-base.yaml), 1 kg


def _inertia_guess(name: str, mass_kg: float) -> float:
    """I ∝ m r² with r ∝ m^(1/3): the base's inertia scaled by mass^(5/3)."""
    return float(_BASE_INERTIA[name] * mass_kg ** (5.0 / 3.0))


def _assumed(flight: Flight, name: str, alt: LoopResult, inertia: float | None,
             fallback: Mapping[str, Loop] | None, reason: str) -> LoopResult:
    """A loop the flight did not identify, marked assumed: the autopilot's controller (where its
    parameters are in the log) on an attitude plant with the altitude's propulsion and a typical
    multirotor's K_eq (40 rad/s² per unit), else ``fallback``'s loop (the base's), whichever
    first makes a stable closed loop."""
    try:
        controller: Cascade | None
        controller, used = controller_from_params(flight.flavour, name, flight.params)
    except IdentifyError:
        controller, used = None, {}
    fb = fallback.get(name) if fallback else None
    guess = inertia if inertia is not None else _inertia_guess(name, alt.loop.inertia)
    candidates: list[tuple[Loop, str]] = []
    if controller is not None:
        candidates.append((Loop(K_c=math.nan, K_d=math.nan, K_eq=40.0, T_p=alt.loop.T_p, T_1=0.25,
                                tau=alt.loop.tau, inertia=guess, assumed=True, controller=controller),
                           "the autopilot's controller on an assumed plant"))
    if fb is not None:
        candidates.append((replace(fb, inertia=guess, assumed=True), "the base's loop"))
    for loop, what in candidates:
        if _stable(loop):
            return LoopResult(loop, None, used if loop.controller else {},
                              (f"assumed: {reason}", f"{what}, inertia scaled by mass^(5/3)"))
    raise IdentifyError(f"the {name} loop was not identified ({reason}) and no assumed loop is "
                        f"stable with this autopilot's controller; expected a fallback loop")


def _stable(loop: Loop) -> bool:
    from companion.loopmodel import closed_loop_poles

    with np.errstate(all="ignore"):
        poles = closed_loop_poles(loop.K_c, loop.K_d, loop.K_eq, loop.T_p, T_1=loop.T_1,
                                  tau=loop.tau, controller=loop.controller_tf())
    return bool(poles.size and np.all(np.isfinite(poles)) and np.max(poles.real) < 0.0)


# --------------------------------------------------------------------------------------------
# Prediction (the proof: a shove the fit never saw)


def error_response(loop: Loop, t: Array, accel: Array, *, pade_order: int = 2) -> Array:
    """The error e = x_ref − x the loop model predicts for an external acceleration ``accel``
    (force / mass, or torque / inertia; positive along x) over the uniform times ``t``, from rest:

        E(s) = −A(s) (T_p s + 1) M / Z(s)

    (:func:`companion.loopmodel.impedance`, with drag and the delay as a Padé approximant)."""
    from companion.loopmodel import impedance

    z, d = impedance(loop.K_c, loop.K_d, loop.K_eq, loop.T_p, loop.inertia, T_1=loop.T_1,
                     tau=loop.tau, pade_order=pade_order, controller=loop.controller_tf())
    # E/A = −M d / z, with d = (T_p s + 1)·(Padé, controller denominators)
    num = -loop.inertia * d
    _, e, _ = signal.lsim((num, z), accel, t - t[0])
    return np.asarray(e, dtype=np.float64)
