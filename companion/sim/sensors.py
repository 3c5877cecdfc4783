"""Sensors and telemetry: the true state → the MAVLink messages an autopilot would send.

Streams (rates from the profile's ``streams``; 0 turns one off) sample the truth on their own
grid with a random phase; the autopilot stamps each sample on that grid (``time_boot_ms`` on
ATTITUDE, LOCAL_POSITION_NED and POSITION_TARGET_LOCAL_NED, ``time_usec`` since boot on
HIGHRES_IMU and SERVO_OUTPUT_RAW) on a boot clock that started ``boot_offset_us`` before the
scenario. Arrival on the link is later by a latency with jitter, first in first out, so
messages bunch but never overtake one another.

* HIGHRES_IMU: specific force in FRD, ``Rᵀ (a − g)`` (≈ (0, 0, −9.81) level at rest), plus a
  constant bias, white noise and motor vibration: for each motor a sinusoid at its rotation
  frequency (``vib_hover_hz`` at hover, ∝ √command) and its second harmonic, amplitude growing
  with the command; gyro = body rates + bias + noise + a little vibration.
* ATTITUDE: the true Euler angles and body rates plus small noise (an estimator's output).
* LOCAL_POSITION_NED: motion-capture-like position (mm noise) and velocity.
* POSITION_TARGET_LOCAL_NED: the position reference and its rate.
* SERVO_OUTPUT_RAW: motor commands as PWM, 16 channels (unused 0).
* HEARTBEAT at 1 Hz: armed, in the profile's first allowed hover mode.

Values are rounded to float32, as MAVLink carries them, so a message read back from a tlog
equals the one simulated. Noise levels are calibrated against the real QDrone flights
(docs/simulator.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.signal import lfilter

from companion.frames import GRAVITY, rotation_ned_from_frd, wrap_pi
from companion.messages import (
    Attitude,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    Message,
    PositionTargetLocalNed,
    ServoOutputRaw,
)
from companion.profile import Profile
from companion.sim.dynamics import Truth

Array = NDArray[np.float64]

__all__ = [
    "STREAMS",
    "SensorConfig",
    "Stream",
    "control_noise",
    "heartbeat_for",
    "messages_from_streams",
    "telemetry",
]

STREAMS = ("heartbeat", "attitude", "local_position_ned", "highres_imu", "servo_output_raw",
           "position_target_local_ned")

SERVO_CHANNELS = 16
MAV_FRAME_LOCAL_NED = 1
# POSITION_TARGET_LOCAL_NED.type_mask: position and velocity used; acceleration, yaw, yaw rate not
TARGET_TYPE_MASK = 0b1101_1100_0000

MAV_TYPE_QUADROTOR, MAV_TYPE_HEXAROTOR, MAV_TYPE_OCTOROTOR = 2, 13, 14
MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4 = 3, 12
MAV_STATE_ACTIVE = 4
# base_mode: safety armed | stabilize | guided | custom mode enabled
BASE_MODE_ARMED_CUSTOM = 128 | 16 | 8 | 1

# custom_mode of the hover modes: PX4 main_mode << 16 | sub_mode << 24; ArduCopter mode number
_PX4_MODES = (("POSCTL", 3 << 16), ("ALTCTL", 2 << 16), ("OFFBOARD", 6 << 16),
              ("AUTO.LOITER", (4 << 16) | (3 << 24)), ("AUTO.MISSION", (4 << 16) | (4 << 24)))
_ARDUCOPTER_MODES = (("GUIDED", 4), ("LOITER", 5), ("POSHOLD", 16), ("AUTO", 3), ("BRAKE", 17),
                     ("ALT_HOLD", 2))


@dataclass(frozen=True, slots=True)
class SensorConfig:
    """Noise, vibration, latency and clock of the simulated autopilot (SI units, per sample)."""

    acc_noise: tuple[float, float, float] = (0.09, 0.09, 0.40)  # m/s², white
    acc_bias: float = 0.06  # m/s², std of the constant bias per axis
    vib: tuple[float, float, float] = (0.05, 0.06, 0.55)  # m/s² RMS at hover command
    vib_hover_hz: float | None = None  # None: 175 Hz · (mass / 1 kg)^−0.5
    vib_harmonic: float = 0.5  # second harmonic / fundamental
    gyro_noise: float = 0.003  # rad/s
    gyro_bias: float = 0.002
    gyro_vib: float = 0.01  # rad/s RMS at hover command
    attitude_noise: float = 0.0004  # rad
    rate_noise: float = 0.002  # rad/s
    position_noise_m: float = 0.0008
    velocity_noise_m_s: float = 0.004
    latency_us: tuple[int, int] = (600, 2500)  # fixed part, drawn per scenario
    jitter_us: float = 500.0  # mean of the exponential part, per message
    boot_offset_s: tuple[float, float] = (20.0, 60.0)
    # sensor noise seen through each controller (altitude, roll, pitch, yaw), in units of u:
    # what makes real motor commands jitter at hover; low-passed with control_noise_corr_s
    control_noise: tuple[float, float, float, float] = (0.2, 0.035, 0.035, 0.04)
    control_noise_corr_s: float = 0.05


@dataclass(frozen=True, slots=True)
class Stream:
    """One message stream as arrays: ``fields`` by MAVLink field name (float32 values, int64
    timestamps and ids), ``arrival_us`` (boot clock) and ``order`` (position of each message in
    the merged arrival order)."""

    name: str
    fields: dict[str, NDArray[np.generic]]
    arrival_us: NDArray[np.int64]
    order: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.arrival_us.shape[0])


def heartbeat_for(profile: Profile) -> Heartbeat:
    """The HEARTBEAT the simulated autopilot sends: frame type by motor count, armed, hover mode."""
    n = len(profile.motors.spin)
    mav_type = {6: MAV_TYPE_HEXAROTOR, 8: MAV_TYPE_OCTOROTOR}.get(n, MAV_TYPE_QUADROTOR)
    ardu = profile.autopilot == "ardupilot"
    table = _ARDUCOPTER_MODES if ardu else _PX4_MODES
    known = dict(table)
    mode = next((known[m] for m in profile.safety.allowed_modes if m in known), table[0][1])
    return Heartbeat(type=mav_type, autopilot=MAV_AUTOPILOT_ARDUPILOTMEGA if ardu else MAV_AUTOPILOT_PX4,
                     base_mode=BASE_MODE_ARMED_CUSTOM, custom_mode=mode, system_status=MAV_STATE_ACTIVE)


def control_noise(rng: np.random.Generator, n: int, rate_hz: float,
                  config: SensorConfig | None = None) -> Array:
    """The noise the four controllers add to their outputs, shape (n, 4) (see SensorConfig)."""
    cfg = config if config is not None else SensorConfig()
    a = math.exp(-1.0 / (cfg.control_noise_corr_s * rate_hz))
    w = rng.normal(size=(n, 4)) * np.asarray(cfg.control_noise)[None, :]
    w[1:] *= math.sqrt(1.0 - a * a)
    return np.asarray(lfilter([1.0], [1.0, -a], w, axis=0), dtype=np.float64)


def telemetry(profile: Profile, truth: Truth, rng: np.random.Generator, boot_offset_us: int,
              config: SensorConfig | None = None, *, hover_throttle: float = 0.55) -> dict[str, Stream]:
    """Sample the truth into the profile's streams (see the module docstring).

    ``hover_throttle`` is the motor command at hover (the vibration's reference level).
    """
    cfg = config if config is not None else SensorConfig()
    s = profile.streams
    duration = truth.t.shape[0] / _rate(truth)
    rates = {
        "heartbeat": 1.0,
        "attitude": s.attitude_hz,
        "local_position_ned": s.local_position_ned_hz,
        "highres_imu": s.highres_imu_hz,
        "servo_output_raw": s.servo_output_raw_hz,
        "position_target_local_ned": s.position_target_local_ned_hz,
    }
    # each stream draws from its own generator, so turning one off changes no other
    seeds = rng.integers(0, 2**63 - 1, size=len(STREAMS) + 1)
    gens = {name: np.random.default_rng(int(seeds[i])) for i, name in enumerate(STREAMS)}
    link = np.random.default_rng(int(seeds[-1]))
    out: dict[str, tuple[Array, dict[str, NDArray[np.generic]]]] = {}
    for name in STREAMS:
        rate = rates[name]
        if rate <= 0.0:
            continue
        g = gens[name]
        t = (float(g.uniform(0.0, 1.0 / rate)) + np.arange(int(duration * rate) + 1) / rate)
        t = t[t < duration]
        fields = _sample(name, profile, truth, t, g, boot_offset_us, cfg, hover_throttle)
        # MAVLink carries float32: round here, so a message survives a tlog unchanged
        out[name] = (t, {k: v.astype(np.float32) if v.dtype.kind == "f" else v for k, v in fields.items()})

    # the link: emission at the sample time, fixed latency + jitter, first in first out
    names = [n for n in STREAMS if n in out]
    t_all = np.concatenate([out[n][0] for n in names])
    which = np.concatenate([np.full(out[n][0].shape[0], i) for i, n in enumerate(names)])
    emit = boot_offset_us + np.round(t_all * 1e6).astype(np.int64)
    by_emit = np.lexsort((which, emit))
    lat = int(link.integers(cfg.latency_us[0], cfg.latency_us[1] + 1))
    jitter = np.asarray(link.exponential(cfg.jitter_us, size=emit.shape[0])).astype(np.int64)
    arrival_sorted = np.maximum.accumulate(emit[by_emit] + lat + jitter)
    arrival = np.empty_like(arrival_sorted)
    arrival[by_emit] = arrival_sorted
    order = np.empty(emit.shape[0], dtype=np.int64)
    order[by_emit] = np.arange(emit.shape[0])
    streams: dict[str, Stream] = {}
    start = 0
    for n in names:
        m = out[n][0].shape[0]
        streams[n] = Stream(n, out[n][1], arrival[start:start + m], order[start:start + m])
        start += m
    return streams


def messages_from_streams(streams: dict[str, Stream]) -> list[tuple[int, Message]]:
    """The messages of ``streams`` as ``(arrival_us, message)`` in arrival order."""
    total = sum(len(s) for s in streams.values())
    slots: list[tuple[int, Message] | None] = [None] * total
    for name, st in streams.items():
        for i, (when, msg) in enumerate(zip(st.arrival_us.tolist(), _build(name, st), strict=True)):
            slots[int(st.order[i])] = (int(when), msg)
    return [x for x in slots if x is not None]


def _build(name: str, st: Stream) -> list[Message]:
    f = {k: v.tolist() for k, v in st.fields.items()}
    if name == "heartbeat":
        return [Heartbeat(*row) for row in zip(f["type"], f["autopilot"], f["base_mode"],
                                               f["custom_mode"], f["system_status"], strict=True)]
    if name == "attitude":
        return [Attitude(*row) for row in zip(f["time_boot_ms"], f["roll"], f["pitch"], f["yaw"],
                                              f["rollspeed"], f["pitchspeed"], f["yawspeed"], strict=True)]
    if name == "local_position_ned":
        return [LocalPositionNed(*row) for row in zip(f["time_boot_ms"], f["x"], f["y"], f["z"],
                                                      f["vx"], f["vy"], f["vz"], strict=True)]
    if name == "highres_imu":
        return [HighresImu(*row) for row in zip(f["time_usec"], f["xacc"], f["yacc"], f["zacc"],
                                                f["xgyro"], f["ygyro"], f["zgyro"], strict=True)]
    if name == "servo_output_raw":
        return [ServoOutputRaw(tu, port, tuple(servo)) for tu, port, servo in
                zip(f["time_usec"], f["port"], f["servo"], strict=True)]
    if name == "position_target_local_ned":
        return [PositionTargetLocalNed(*row) for row in zip(
            f["time_boot_ms"], f["coordinate_frame"], f["type_mask"], f["x"], f["y"], f["z"],
            f["vx"], f["vy"], f["vz"], strict=True)]
    raise ValueError(f"unknown stream {name!r}")


def _rate(truth: Truth) -> float:
    return 1.0 / float(truth.t[1] - truth.t[0]) if truth.t.shape[0] > 1 else 1000.0


def _interp(t: Array, truth: Truth, x: Array) -> Array:
    """Columns of ``x`` (truth grid) linearly interpolated at times ``t``."""
    if x.ndim == 1:
        return np.interp(t, truth.t, x)
    return np.stack([np.interp(t, truth.t, x[:, i]) for i in range(x.shape[1])], axis=1)


def _sample(name: str, profile: Profile, truth: Truth, t: Array, g: np.random.Generator,
            boot_us: int, cfg: SensorConfig, hover: float) -> dict[str, NDArray[np.generic]]:
    m = t.shape[0]
    stamp_us = boot_us + np.round(t * 1e6).astype(np.int64)
    stamp_ms = stamp_us // 1000
    if name == "heartbeat":
        hb = heartbeat_for(profile)
        return {k: np.full(m, getattr(hb, k), dtype=np.int64)
                for k in ("type", "autopilot", "base_mode", "custom_mode", "system_status")}
    if name == "attitude":
        eul = _interp(t, truth, truth.euler) + g.normal(0.0, cfg.attitude_noise, (m, 3))
        rates = _interp(t, truth, truth.body_rate) + g.normal(0.0, cfg.rate_noise, (m, 3))
        return {"time_boot_ms": stamp_ms, "roll": eul[:, 0], "pitch": eul[:, 1],
                "yaw": wrap_pi(eul[:, 2]), "rollspeed": rates[:, 0], "pitchspeed": rates[:, 1],
                "yawspeed": rates[:, 2]}
    if name == "local_position_ned":
        pos = _interp(t, truth, truth.pos_ned) + g.normal(0.0, cfg.position_noise_m, (m, 3))
        vel = _interp(t, truth, truth.vel_ned) + g.normal(0.0, cfg.velocity_noise_m_s, (m, 3))
        return {"time_boot_ms": stamp_ms, "x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2],
                "vx": vel[:, 0], "vy": vel[:, 1], "vz": vel[:, 2]}
    if name == "position_target_local_ned":
        ref = _interp(t, truth, truth.ref_ned)
        vref = _interp(t, truth, truth.ref_vel_ned)
        return {"time_boot_ms": stamp_ms,
                "coordinate_frame": np.full(m, MAV_FRAME_LOCAL_NED, dtype=np.int64),
                "type_mask": np.full(m, TARGET_TYPE_MASK, dtype=np.int64),
                "x": ref[:, 0], "y": ref[:, 1], "z": ref[:, 2],
                "vx": vref[:, 0], "vy": vref[:, 1], "vz": vref[:, 2]}
    if name == "servo_output_raw":
        mot = _interp(t, truth, truth.motors)
        lo, hi = profile.motors.pwm_min, profile.motors.pwm_max
        pwm = np.zeros((m, SERVO_CHANNELS), dtype=np.int64)
        pwm[:, : mot.shape[1]] = np.round(lo + np.clip(mot, 0.0, 1.0) * (hi - lo)).astype(np.int64)
        return {"time_usec": stamp_us, "port": np.zeros(m, dtype=np.int64), "servo": pwm}
    if name == "highres_imu":
        return {"time_usec": stamp_us, **_imu(profile, truth, t, g, cfg, hover)}
    raise ValueError(f"unknown stream {name!r}")


def _imu(profile: Profile, truth: Truth, t: Array, g: np.random.Generator,
         cfg: SensorConfig, hover: float) -> dict[str, NDArray[np.generic]]:
    m = t.shape[0]
    eul = _interp(t, truth, truth.euler)
    acc = _interp(t, truth, truth.acc_ned)
    r = rotation_ned_from_frd(eul[:, 0], eul[:, 1], eul[:, 2])
    spec = np.einsum("kji,kj->ki", r, acc - np.array([0.0, 0.0, GRAVITY]))  # Rᵀ (a − g)
    spec += g.normal(0.0, cfg.acc_bias, 3)[None, :] + g.normal(0.0, 1.0, (m, 3)) * np.asarray(cfg.acc_noise)
    gyro = _interp(t, truth, truth.body_rate)
    gyro += g.normal(0.0, cfg.gyro_bias, 3)[None, :] + g.normal(0.0, cfg.gyro_noise, (m, 3))

    # vibration: each motor at its rotation frequency (∝ √command), amplitude ∝ command
    f_hover = cfg.vib_hover_hz if cfg.vib_hover_hz is not None else 175.0 * profile.mass_kg ** -0.5
    cmd = np.maximum(truth.motors, 0.02)
    dt = float(truth.t[1] - truth.t[0]) if truth.t.shape[0] > 1 else 1e-3
    phase = 2.0 * math.pi * np.cumsum(f_hover * np.sqrt(cmd / hover), axis=0) * dt
    n_m = cmd.shape[1]
    phase_t = _interp(t, truth, phase)
    level = _interp(t, truth, cmd) / hover
    h = cfg.vib_harmonic
    norm = 1.0 / math.sqrt(n_m / 2.0 * (1.0 + h * h))
    gain = g.normal(1.0, 0.25, (n_m, 3)) * norm
    off1 = g.uniform(0.0, 2.0 * math.pi, (n_m, 3))
    off2 = g.uniform(0.0, 2.0 * math.pi, (n_m, 3))
    vib = np.zeros((m, 3))
    for i in range(n_m):
        p = phase_t[:, i : i + 1]
        wave = np.sin(p + off1[i][None, :]) + h * np.sin(2.0 * p + off2[i][None, :])
        vib += level[:, i : i + 1] * gain[i][None, :] * wave
    spec += vib * np.asarray(cfg.vib)[None, :]
    gyro += vib * cfg.gyro_vib
    return {"xacc": spec[:, 0], "yacc": spec[:, 1], "zacc": spec[:, 2],
            "xgyro": gyro[:, 0], "ygyro": gyro[:, 1], "zgyro": gyro[:, 2]}
