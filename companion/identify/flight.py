"""The flight a log holds, on one uniform grid of the autopilot's clock (see :mod:`companion.identify`)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from companion.errors import IdentifyError
from companion.frames import GRAVITY, down_axis_frd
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
from companion.tlog import read_tlog
from companion.vehicle import Flavour, flavour_of

Array = NDArray[np.float64]

RATE_HZ = 400.0
"""The grid every stream is interpolated onto (τ is resolved to 1/RATE_HZ before refining)."""
AIRBORNE_MIN_M = 0.5
"""Samples with the motors running this far above where they stood still count as airborne."""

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
