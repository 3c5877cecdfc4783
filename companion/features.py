"""Aligned telemetry → the physical features of the detectors (paper Table 3 and §3.1).

SDP / CDDP: ``e_z`` = z_ref − z (paper frame, z up) = z_ned − z_ref,ned; its rate and
acceleration (``e_z_rate`` from LOCAL_POSITION_NED's velocity, ``e_z_acc`` from the IMU's
inertial acceleration) realise the TID transform (see :mod:`companion.tid`); ``acc_norm`` =
‖a‖, the inertial acceleration with gravity removed; ``tilt`` = η, the angle of the body z axis
from the vertical.

SYT: ``roll``, ``pitch``, ``yaw`` (relative to the yaw latched at hover, wrapped to ±π), their
Euler rates, the body specific force ``xacc``, ``yacc``, ``zacc`` (FRD, as HIGHRES_IMU gives it)
and ``yaw_out``, the yaw-loop output read from the motors: Σ spin_i (pwm_i − pwm_min) /
(pwm_max − pwm_min), relative to its value latched at hover (a trimmed airframe's motors are
never perfectly balanced).

The references come from POSITION_TARGET_LOCAL_NED where the autopilot streams it, else from
:class:`HoverLatch`, which declares hover once speed and tilt have stayed inside the profile's
limits for the settle time and latches the mean altitude, yaw and yaw output of that window.
A streamed altitude target more than :data:`TARGET_TRUST_M` from the vehicle is not the
hover's reference: ArduCopter, after a GUIDED take-off with no further target, streams its
target as (0, 0, 0) with the position marked valid (measured on ArduCopter SITL: e_z read
−4.9 m and nothing was ever detected); the latched hover altitude is used there instead.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.frames import vertical_features, wrap_pi
from companion.profile import Motors, Safety
from companion.resample import AlignedBatch

Array = NDArray[np.float64]

TARGET_TRUST_M = 2.0
"""A streamed altitude target farther than this from the vehicle is ignored (no person draws a
hovering drone 2 m from its target; a stale or placeholder target does)."""

TARGET_MOVE_M = 0.05
"""A streamed position target that moves farther than this (any axis) from where it was when
hover was declared is a commanded move (a ground station's go-to, a mission, a pilot's stick in
a mode that streams its target): no person can move the autopilot's target, so the hover's
references are dropped until the vehicle has settled again. Measured on ArduCopter SITL: a
GUIDED descent from 5 m to 0.7 m, with the latched altitude as e_z's reference, read as a pull
and released the payload."""

HOVER_AT_TARGET_M = 0.15
"""Where the autopilot streams a trusted altitude target, hover needs the vehicle's mean
distance from it over the settle window within this (and no sample over
:data:`SPEED_PEAK_FACTOR` times it): a vehicle still creeping into a commanded height (slower
than the profile's speed limit) is not hovering yet. Measured on ArduCopter SITL: hover declared
during the last metre of a GUIDED climb, and the climb's end (the vehicle below its target,
rising back with thrust raised: a pull letting go) read as a pull."""

SPEED_PEAK_FACTOR = 3.0
"""Hover (the latch's and the service's gate's): over the profile's ``hover_settle_s``, tilt
under its ``max_tilt_deg`` at every sample; the speed's *mean* under ``max_speed_m_s`` and the
mean distance from a trusted altitude target under :data:`HOVER_AT_TARGET_M`, with no sample
of either over this factor times its limit. A GPS hover's estimate wanders: PX4 SITL's SIH quad
in AUTO.LOITER, still over its target, read a speed of 0.17 m/s median (0.45 at the 99th
percentile) in one flight and 0.38 (0.77) in another, over 0.3 m/s in 22 % and 67 % of the
samples, and its altitude 0.09 m from the target median (0.46 at the 99th percentile). A limit
on every sample refused all four pulls the SDP detected in one test flight, and held a service
in ``hover_settling`` for a minute in another. A vehicle flying somewhere, or knocked, still
is not hovering."""

JOLT_S = 0.25
"""Hover also needs, at every sample, the velocity within ``max_speed_m_s`` of what it was this
long before: a knock jolts the velocity in a tenth of a second, a GPS estimate wanders slowly.
Measured: on the base in the simulator, a knock of 11 N for 0.18 s passed the window's mean
speed and its 3x peak, the latch took its acceleration into the references (a vertical
acceleration bias of 0.33 m/s² where a still hover gives 0.04), and the SDP fired 0.17 s
after the declaration; PX4 SITL's SIH hover, whose speed estimate wanders to 0.8 m/s, changed
its velocity by at most 0.23 m/s in any 0.25 s (p99 0.17)."""

SETTLED_Z_M = 0.03
"""Hover is declared only over a window whose halves' mean altitudes agree to this: a vehicle
easing into a hover is slow well before it has stopped. Measured on ArduCopter SITL: a window
that still held the last second of a GUIDED climb latched a vertical-acceleration reference
of 0.16 m/s² instead of about 0, which the quad's TID (an integrating cascade mapped onto a PD)
turned into 2.9 m/s² of ‖a‖ for as long as the hover lasted. (The simulator's hovering base
differs by 2 mm; its vertical acceleration's halves by 0.05 m/s² of noise, too much to judge
by.) The acceleration reference is also corrected for the window's change of vertical speed
(:meth:`HoverLatch._acceleration_bias`)."""

PHYSICAL = ("e_z", "acc_norm", "tilt", "roll", "pitch", "yaw", "xacc", "yacc", "zacc", "yaw_out")
DERIVATIVES = ("e_z_rate", "e_z_acc", "roll_rate", "pitch_rate", "yaw_rate")


@dataclass(frozen=True, slots=True)
class References:
    """The hover references features are measured against (NaN: not known yet)."""

    z_ned: float = math.nan
    yaw: float = math.nan
    yaw_out: float = math.nan
    acc_norm: float = math.nan  # mean ‖a‖ at hover: the airframe's noise and vibration floor
    e_z_acc: float = math.nan  # mean vertical acceleration at hover: the accelerometer's bias


def yaw_output(batch: AlignedBatch, motors: Motors) -> Array:
    """Σ spin_i (pwm_i − pwm_min) / (pwm_max − pwm_min) over the profile's motors."""
    span = float(motors.pwm_max - motors.pwm_min)
    out = np.zeros(len(batch))
    for i, sign in enumerate(motors.spin):
        pwm = batch.fields[f"servo{i + 1}"]
        out += sign * (pwm - motors.pwm_min) / span
    return out


def compute(batch: AlignedBatch, refs: References, motors: Motors,
            names: Collection[str] | None = None) -> dict[str, Array]:
    """The physical features and the measured derivatives for one aligned batch: all of them
    (:data:`PHYSICAL` and :data:`DERIVATIVES`), or only ``names`` (what the loaded models
    use: the live service computes no feature that no detector reads). Each one is computed
    the same way whichever others are asked for."""
    want = _OUTPUTS if names is None else names
    unknown = [n for n in want if n not in _OUTPUTS]
    if unknown:
        raise ValueError(f"unknown features {unknown}; expected names from {list(_OUTPUTS)}")
    f = batch.fields
    roll, pitch, yaw = f["roll"], f["pitch"], f["yaw"]
    out: dict[str, Array] = {}
    if "e_z_acc" in want or "acc_norm" in want or "tilt" in want:
        a_d, a_norm, eta = vertical_features(f["xacc"], f["yacc"], f["zacc"], roll, pitch)
        if "e_z_acc" in want:
            out["e_z_acc"] = a_d
        if "acc_norm" in want:
            out["acc_norm"] = a_norm
        if "tilt" in want:
            out["tilt"] = eta
    if "e_z" in want:
        target_z = f["target_z"]
        trusted = np.isfinite(target_z) & (np.abs(f["z"] - target_z) <= TARGET_TRUST_M)
        out["e_z"] = f["z"] - np.where(trusted, target_z, refs.z_ned)
    if "e_z_rate" in want:
        target_vz = f["target_vz"]
        out["e_z_rate"] = f["vz"] - np.where(np.isfinite(target_vz), target_vz, 0.0)
    if "roll" in want:
        out["roll"] = roll
    if "pitch" in want:
        out["pitch"] = pitch
    if "yaw" in want:
        out["yaw"] = wrap_pi(yaw - refs.yaw) if math.isfinite(refs.yaw) else np.full(len(batch), np.nan)
    if "roll_rate" in want or "pitch_rate" in want or "yaw_rate" in want:
        # Euler angle rates from body rates (ZYX)
        p, q, r = f["rollspeed"], f["pitchspeed"], f["yawspeed"]
        sf, cf = np.sin(roll), np.cos(roll)
        if "roll_rate" in want:
            out["roll_rate"] = p + (q * sf + r * cf) * np.tan(pitch)
        if "pitch_rate" in want:
            out["pitch_rate"] = q * cf - r * sf
        if "yaw_rate" in want:
            out["yaw_rate"] = (q * sf + r * cf) / np.cos(pitch)
    for name in ("xacc", "yacc", "zacc"):
        if name in want:
            out[name] = f[name]
    if "yaw_out" in want:
        out["yaw_out"] = yaw_output(batch, motors) - refs.yaw_out
    return {k: np.asarray(out[k], dtype=np.float64) for k in _OUTPUTS if k in out}


_OUTPUTS = ("e_z", "e_z_rate", "e_z_acc", "acc_norm", "tilt", "roll", "pitch", "yaw", "roll_rate",
            "pitch_rate", "yaw_rate", "xacc", "yacc", "zacc", "yaw_out")
"""Every name :func:`compute` gives, in its order (the physical features and derivatives)."""


class HoverLatch:
    """Declares hover and latches the references (altitude, yaw, yaw output).

    Hover: over a window of ``hover_settle_s``, tilt below ``max_tilt_deg`` at every sample,
    the mean speed below ``max_speed_m_s`` and, where a trusted altitude target is streamed,
    the mean distance from it within :data:`HOVER_AT_TARGET_M`, no sample of either over
    :data:`SPEED_PEAK_FACTOR` times its limit (:data:`SPEED_PEAK_FACTOR`'s measurements), no
    jolt (:data:`JOLT_S`), and the window's altitude stationary (:data:`SETTLED_Z_M`). The
    latch holds until :meth:`reset` (the service resets it when it leaves hover on purpose,
    after a release) or until the streamed target moves (:meth:`commanded`).
    """

    def __init__(self, safety: Safety, motors: Motors, rate_hz: float) -> None:
        self.safety = safety
        self.motors = motors
        self.window = max(1, round(safety.hover_settle_s * rate_hz))
        self._z: deque[float] = deque(maxlen=self.window)
        self._yaw: deque[float] = deque(maxlen=self.window)
        self._out: deque[float] = deque(maxlen=self.window)
        self._acc: deque[float] = deque(maxlen=self.window)
        self._acc_d: deque[float] = deque(maxlen=self.window)
        self._vz: deque[float] = deque(maxlen=self.window)
        self._speed: deque[float] = deque(maxlen=self.window)
        self._off: deque[float] = deque(maxlen=self.window)  # from a trusted target; 0 without one
        self._speed_sum = self._off_sum = 0.0
        self._lag = max(1, round(JOLT_S * rate_hz))
        self._v_before: deque[tuple[float, float, float]] = deque(maxlen=self._lag)  # the last velocities
        self.rate_hz = rate_hz
        self.refs = References()
        self.declared_at_us: float | None = None
        # the streamed position target (x, y, z) when hover was declared, or when one first came
        self._target: tuple[float, float, float] | None = None

    def reset(self) -> None:
        self.restart_window()
        self._v_before.clear()
        self.refs = References()
        self.declared_at_us = None
        self._target = None

    def commanded(self, batch: AlignedBatch) -> int | None:
        """While hovering: the index of the first sample whose streamed position target has
        moved more than :data:`TARGET_MOVE_M` from the one at the declaration (None: it has
        not, or no target is streamed). A target that first comes after the declaration is the
        one compared with from then on."""
        if not self.hovering:
            return None
        f = batch.fields
        t = np.column_stack([f["target_x"], f["target_y"], f["target_z"]])
        finite = np.flatnonzero(np.isfinite(t).all(axis=1))
        if not len(finite):
            return None
        if self._target is None:
            self._target = (float(t[finite[0], 0]), float(t[finite[0], 1]), float(t[finite[0], 2]))
        moved = np.abs(t[finite] - np.asarray(self._target)).max(axis=1) > TARGET_MOVE_M
        hits = finite[moved]
        return int(hits[0]) if len(hits) else None

    def restart_window(self) -> None:
        """Forget the samples counted so far (after a gap: the settle time must be continuous)."""
        self._z.clear()
        self._yaw.clear()
        self._out.clear()
        self._acc.clear()
        self._acc_d.clear()
        self._vz.clear()
        self._speed.clear()
        self._off.clear()
        self._speed_sum = self._off_sum = 0.0

    def _calm(self) -> bool:
        """The whole window's mean speed and mean distance from the target within their limits
        (running sums: this is asked at every sample while the window slides)."""
        n = len(self._speed)
        return self._speed_sum / n <= self.safety.max_speed_m_s and self._off_sum / n <= HOVER_AT_TARGET_M

    def _push(self, speed: float, off: float) -> None:
        if len(self._speed) == self.window:
            self._speed_sum -= self._speed[0]
            self._off_sum -= self._off[0]
        self._speed.append(speed)
        self._off.append(off)
        self._speed_sum += speed
        self._off_sum += off

    @property
    def hovering(self) -> bool:
        return self.declared_at_us is not None

    def _acceleration_bias(self) -> float:
        """The accelerometer's vertical bias over the window: the mean vertical acceleration
        less the mean the vehicle really had (its change of vertical speed from the first
        tenth of the window to the last, over the time between them). At a still hover the two
        are the same; in the tail of a move the mean alone is the move's deceleration."""
        a, vz = np.asarray(self._acc_d), np.asarray(self._vz)
        k = max(1, len(vz) // 10)
        span_s = (len(vz) - k) / self.rate_hz
        dv = float(vz[-k:].mean() - vz[:k].mean())
        return float(a.mean()) - (dv / span_s if span_s > 0 else 0.0)

    def _stationary(self) -> bool:
        """The window's two halves' mean altitudes agree within :data:`SETTLED_Z_M`: the
        references latched while a vehicle still eases into a hover are the manoeuvre's."""
        h = self.window // 2
        if h < 1:
            return True
        z = np.asarray(self._z)
        return bool(abs(z[:h].mean() - z[h:].mean()) <= SETTLED_Z_M)

    def update(self, batch: AlignedBatch) -> int | None:
        """Feed a batch; the index in it where hover was declared, if it was declared now."""
        if self.hovering:
            return None
        f = batch.fields
        speed = np.sqrt(f["vx"] ** 2 + f["vy"] ** 2 + f["vz"] ** 2)
        acc_d, acc, eta = vertical_features(f["xacc"], f["yacc"], f["zacc"], f["roll"], f["pitch"])
        off = np.abs(f["z"] - f["target_z"])
        off = np.where(off <= TARGET_TRUST_M, off, 0.0)  # no target, or an untrusted one: no constraint
        ok = (speed <= SPEED_PEAK_FACTOR * self.safety.max_speed_m_s) & \
            (eta <= math.radians(self.safety.max_tilt_deg)) & (off <= SPEED_PEAK_FACTOR * HOVER_AT_TARGET_M)
        v = np.column_stack([f["vx"], f["vy"], f["vz"]])
        before = np.asarray(self._v_before, dtype=float).reshape(-1, 3)
        missing = np.full((self._lag - len(before), 3), np.nan)  # no history yet: no jolt known
        joined = np.vstack([missing, before, v])
        jolt = np.linalg.norm(joined[self._lag:] - joined[:-self._lag], axis=1)  # over JOLT_S
        ok &= ~(jolt > self.safety.max_speed_m_s)
        self._v_before.extend(map(tuple, v[-self._lag:].tolist()))
        yaw_out = yaw_output(batch, self.motors)
        for i in range(len(batch)):
            if not ok[i]:
                self.restart_window()
                continue
            self._z.append(float(f["z"][i]))
            self._yaw.append(float(f["yaw"][i]))
            self._out.append(float(yaw_out[i]))
            self._acc.append(float(acc[i]))
            self._acc_d.append(float(acc_d[i]))
            self._vz.append(float(f["vz"][i]))
            self._push(float(speed[i]), float(off[i]))
            if len(self._z) == self.window:
                if not self._calm():
                    continue  # the window slides on, a sample at a time
                if not self._stationary():
                    # still settling (the tail of a take-off or a commanded move): drop the
                    # older half and judge again once the window is whole
                    for q in (self._z, self._yaw, self._out, self._acc, self._acc_d, self._vz,
                              self._speed, self._off):
                        for _ in range(self.window // 2):
                            q.popleft()
                    self._speed_sum, self._off_sum = sum(self._speed), sum(self._off)
                    continue
                yaws = np.unwrap(np.asarray(self._yaw))
                out = np.asarray(self._out)
                self.refs = References(
                    z_ned=float(np.mean(self._z)),
                    yaw=float(wrap_pi(np.mean(yaws))),
                    # no servo stream, or a stale one: yaw_out stays unknown (NaN), never absolute;
                    # a servo stream that starts a little after the others still gives its mean
                    yaw_out=float(np.mean(out[np.isfinite(out)]))
                    if np.count_nonzero(np.isfinite(out)) >= len(out) // 2 else math.nan,
                    acc_norm=float(np.mean(self._acc)),
                    e_z_acc=self._acceleration_bias(),
                )
                self.declared_at_us = float(batch.time_us[i])
                tx, ty, tz = (float(f[k][i]) for k in ("target_x", "target_y", "target_z"))
                self._target = (tx, ty, tz) if math.isfinite(tx + ty + tz) else None
                return i
        return None
