"""Multi-rate, jittery telemetry streams → samples on the TID clock.

The autopilot stamps every message with its own clock (``time_boot_ms`` on ATTITUDE,
LOCAL_POSITION_NED and POSITION_TARGET_LOCAL_NED; ``time_usec`` since boot on HIGHRES_IMU and
SERVO_OUTPUT_RAW). Arrival time is never used. The TID clock ticks at multiples of 1/rate on
that boot clock; each tick gets the required streams linearly interpolated between the two
samples around it (angles unwrapped first), and the optional streams held at their latest
sample. A tick is emitted once every required stream has a sample at or after it, so the
aligner adds at most one period of the slowest required stream of latency.

Defined outcomes (each counted in :class:`AlignerStats`, the structural ones also reported as
:class:`AlignerEvent`):

* duplicate (same stream, same timestamp): dropped;
* reordered (older than the stream's newest, but not yet needed): put back in order;
* late (older than a tick already emitted): dropped;
* gap (two samples of a required stream further apart than ``max_gap_s``): the ticks between
  them are not emitted and the next batch starts a new *segment* (``AlignedBatch.segment_start``:
  filters downstream must restart);
* reboot (a required stream's clock goes back by more than ``reboot_s`` twice in a row, the
  second sample after the first): everything is cleared and alignment starts again on the new
  clock;
* a stale optional stream (nothing for ``hold_s``) reads as NaN;
* SERVO_OUTPUT_RAW's 32-bit ``time_usec`` wrapping (every 71.6 minutes) is unwrapped.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.messages import (
    Attitude,
    HighresImu,
    LocalPositionNed,
    Message,
    PositionTargetLocalNed,
    ServoOutputRaw,
)

Array = NDArray[np.float64]

# stream name → field names (in order), required?, angle fields to unwrap
STREAM_FIELDS: dict[str, tuple[str, ...]] = {
    "attitude": ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"),
    "position": ("x", "y", "z", "vx", "vy", "vz"),
    "imu": ("xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro"),
    "servo": tuple(f"servo{i}" for i in range(1, 17)),
    "target": ("target_x", "target_y", "target_z", "target_vx", "target_vy", "target_vz"),
}
REQUIRED = ("attitude", "position", "imu")
OPTIONAL = ("servo", "target")
_ANGLES = {"attitude": (0, 1, 2)}


@dataclass(frozen=True, slots=True)
class AlignerConfig:
    rate_hz: float = 1000.0
    max_gap_s: float = 0.25
    reboot_s: float = 1.0
    hold_s: float = 1.0
    buffer: int = 4096  # samples kept per stream (bounded); overflow is counted

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"TID rate must be a positive number of Hz, got {self.rate_hz}")


@dataclass(frozen=True, slots=True)
class AlignedBatch:
    """Consecutive TID ticks: ``time_us`` (n,) and one (n,) array per field."""

    time_us: Array
    fields: dict[str, Array]
    segment_start: bool

    def __len__(self) -> int:
        return int(self.time_us.shape[0])


@dataclass(frozen=True, slots=True)
class AlignerEvent:
    kind: str  # "gap" | "reboot"
    stream: str
    time_us: float
    detail: str


@dataclass
class AlignerStats:
    accepted: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STREAM_FIELDS, 0))
    duplicate: int = 0
    reordered: int = 0
    late: int = 0
    overflow: int = 0
    gaps: int = 0
    reboots: int = 0
    non_finite: int = 0
    ticks: int = 0


def stream_sample(msg: Message) -> tuple[str, float, tuple[float, ...]] | None:
    """(stream, autopilot time in µs, values) for the messages the aligner uses, else None."""
    if isinstance(msg, Attitude):
        return "attitude", msg.time_boot_ms * 1000.0, (
            msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
    if isinstance(msg, LocalPositionNed):
        return "position", msg.time_boot_ms * 1000.0, (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
    if isinstance(msg, HighresImu):
        return "imu", float(msg.time_usec), (
            msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro)
    if isinstance(msg, ServoOutputRaw):
        if msg.port != 0:
            return None
        pwm = tuple(float(v) for v in msg.servo[:16]) + (0.0,) * max(0, 16 - len(msg.servo))
        return "servo", float(msg.time_usec), pwm
    if isinstance(msg, PositionTargetLocalNed):
        # type_mask bits 0-2 ignore position, 3-5 velocity (MAVLink POSITION_TARGET_TYPEMASK)
        nan = math.nan
        pos = (nan, nan, nan) if msg.type_mask & 0b111 else (msg.x, msg.y, msg.z)
        vel = (nan, nan, nan) if msg.type_mask & 0b111000 else (msg.vx, msg.vy, msg.vz)
        return "target", msg.time_boot_ms * 1000.0, pos + vel
    return None


class Aligner:
    """Bring ATTITUDE, LOCAL_POSITION_NED, HIGHRES_IMU (+ servo, target) onto the TID clock."""

    def __init__(self, config: AlignerConfig | None = None) -> None:
        self.config = config or AlignerConfig()
        self.period_us = 1e6 / self.config.rate_hz
        self.stats = AlignerStats()
        self.events: deque[AlignerEvent] = deque(maxlen=256)
        self._reset_clock()

    def _reset_clock(self) -> None:
        n = self.config.buffer
        self._t: dict[str, deque[float]] = {s: deque(maxlen=n) for s in STREAM_FIELDS}
        self._v: dict[str, deque[tuple[float, ...]]] = {s: deque(maxlen=n) for s in STREAM_FIELDS}
        self._next_tick: int | None = None  # index k of the next tick, t = k · period
        self._emitted_until = -math.inf
        self._segment_start = True
        self._back: dict[str, float | None] = dict.fromkeys(STREAM_FIELDS)
        self._servo_wrap = 0.0

    # ------------------------------------------------------------------ input

    def push(self, msg: Message) -> None:
        """Feed one message (only the bound autopilot's: the caller filters senders)."""
        sample = stream_sample(msg)
        if sample is None:
            return
        stream, t, values = sample
        if stream == "servo":  # SERVO_OUTPUT_RAW.time_usec is 32 bits: it wraps every 71.6 min
            t += self._servo_wrap
            if self._t[stream] and self._t[stream][-1] - t > 2.0**31:
                self._servo_wrap += 2.0**32
                t += 2.0**32
        if stream in REQUIRED and not all(math.isfinite(v) for v in values):
            self.stats.non_finite += 1
            return
        ts, vs = self._t[stream], self._v[stream]
        if ts and t <= ts[-1]:
            if t == ts[-1] or t in ts:
                self.stats.duplicate += 1
                return
            if ts[-1] - t > self.config.reboot_s * 1e6 and stream in REQUIRED:
                if self._reboot_candidate(stream, t):
                    return
                self._reboot(stream, t)
                ts, vs = self._t[stream], self._v[stream]
            elif t <= self._emitted_until:
                self.stats.late += 1
                return
            else:
                i = _bisect(ts, t)
                ts.insert(i, t)
                vs.insert(i, values)
                self.stats.reordered += 1
                self.stats.accepted[stream] += 1
                return
        self._back[stream] = None
        if len(ts) == ts.maxlen:
            self.stats.overflow += 1
        ts.append(t)
        vs.append(values)
        self.stats.accepted[stream] += 1

    def _reboot_candidate(self, stream: str, t: float) -> bool:
        """First sample that goes far back: remember it. True while not yet a reboot."""
        prev = self._back[stream]
        if prev is None or t <= prev:
            self._back[stream] = t
            return True
        return False

    def _reboot(self, stream: str, t: float) -> None:
        first = self._back[stream]
        self.stats.reboots += 1
        self.events.append(AlignerEvent("reboot", stream, t, f"{stream} clock went back to {t/1e6:.3f} s"))
        self._reset_clock()
        # the first sample on the new clock (``first``) is dropped, the second starts the stream
        del first

    # ----------------------------------------------------------------- output

    def pull(self) -> list[AlignedBatch]:
        """Every tick that can be computed now, as batches of consecutive ticks."""
        if any(not self._t[s] for s in REQUIRED):
            return []
        ready_until = min(self._t[s][-1] for s in REQUIRED)
        if self._next_tick is None:
            start = max(self._t[s][0] for s in REQUIRED)
            self._next_tick = math.ceil(start / self.period_us - 1e-9)
        k0 = self._next_tick
        k1 = math.floor(ready_until / self.period_us + 1e-9)  # last tick index
        if k1 < k0:
            return []
        ticks = np.arange(k0, k1 + 1, dtype=np.float64) * self.period_us
        valid = np.ones(ticks.shape[0], dtype=bool)
        fields: dict[str, Array] = {}
        gap_at: list[tuple[str, float]] = []
        for s in REQUIRED:
            ts = np.fromiter(self._t[s], dtype=np.float64, count=len(self._t[s]))
            vs = np.asarray(self._v[s], dtype=np.float64)
            idx = np.searchsorted(ts, ticks, side="left")  # ts[idx-1] < tick <= ts[idx]
            hi = np.clip(idx, 0, len(ts) - 1)
            lo = np.clip(idx - 1, 0, len(ts) - 1)
            exact = ts[hi] == ticks
            span = ts[hi] - ts[lo]
            ok = exact | ((idx > 0) & (span <= self.config.max_gap_s * 1e6))
            if not np.all(ok):
                bad = ticks[~ok]
                gap_at.append((s, float(bad[0])))
            valid &= ok
            for j in _ANGLES.get(s, ()):
                vs[:, j] = np.unwrap(vs[:, j])
            for j, name in enumerate(STREAM_FIELDS[s]):
                col = np.interp(ticks, ts, vs[:, j])
                if j in _ANGLES.get(s, ()) and j == 2:
                    col = (col + np.pi) % (2 * np.pi) - np.pi
                fields[name] = col
        for s in OPTIONAL:
            names = STREAM_FIELDS[s]
            if not self._t[s]:
                for name in names:
                    fields[name] = np.full(ticks.shape[0], np.nan)
                continue
            ts = np.fromiter(self._t[s], dtype=np.float64, count=len(self._t[s]))
            vs = np.asarray(self._v[s], dtype=np.float64)
            idx = np.searchsorted(ts, ticks, side="right") - 1
            fresh = (idx >= 0) & (ticks - ts[np.clip(idx, 0, None)] <= self.config.hold_s * 1e6)
            for j, name in enumerate(names):
                col = vs[np.clip(idx, 0, None), j]
                fields[name] = np.where(fresh, col, np.nan)
        for s, t in gap_at:
            self.stats.gaps += 1
            self.events.append(AlignerEvent("gap", s, t, f"no {s} sample for more than "
                                                         f"{self.config.max_gap_s:g} s"))
        self._next_tick = k1 + 1
        self._emitted_until = float(ticks[-1])
        self._trim(float(ticks[-1]))
        return self._split(ticks, fields, valid)

    def _split(self, ticks: Array, fields: dict[str, Array], valid: NDArray[np.bool_]
               ) -> list[AlignedBatch]:
        out: list[AlignedBatch] = []
        edges = np.flatnonzero(np.diff(np.concatenate([[0], valid.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            start = self._segment_start or (a > 0 and not valid[a - 1])
            out.append(AlignedBatch(ticks[a:b], {k: v[a:b] for k, v in fields.items()}, bool(start)))
            self._segment_start = False
        if not valid[-1]:
            self._segment_start = True
        self.stats.ticks += int(valid.sum())
        return out

    def _trim(self, until: float) -> None:
        """Drop samples no longer needed: keep the last one at or before ``until``."""
        for s in STREAM_FIELDS:
            ts, vs = self._t[s], self._v[s]
            while len(ts) >= 2 and ts[1] <= until:
                ts.popleft()
                vs.popleft()

    def align_all(self, messages: Iterable[Message], every: int = 256) -> list[AlignedBatch]:
        """Offline use: push everything, pulling as it goes; the batches in order."""
        out: list[AlignedBatch] = []
        for i, m in enumerate(messages):
            self.push(m)
            if i % every == every - 1:
                out.extend(self.pull())
        out.extend(self.pull())
        return out


def _bisect(ts: deque[float], t: float) -> int:
    lo, hi = 0, len(ts)
    while lo < hi:
        mid = (lo + hi) // 2
        if ts[mid] < t:
            lo = mid + 1
        else:
            hi = mid
    return lo
