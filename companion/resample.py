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

* non-finite (a required stream's sample with a NaN or infinite value): dropped;
* implausible (a finite value that no sensor or estimator gives, beyond :data:`LIMITS`: a
  horizontal position beyond 10 000 km, an altitude beyond 100 km, a speed beyond 1000 m/s, a
  specific force beyond 10 000 m/s² (1000 g), a body rate beyond 1000 rad/s): dropped, on the
  optional position target too. Such a value is corruption, not flight, and a burst of them,
  interpolated, can make the detector fire (bench/fuzz.py found one). Angles have no limit:
  they enter the features only through sin, cos and wrapping;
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
import operator
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

try:  # what np.interp calls after its argument checks: one column costs half as much
    from numpy._core.multiarray import interp as _np_interp
except ImportError:  # another numpy layout: the public function, the same values
    _np_interp = np.interp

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
_POSITION = {"x": 1e7, "y": 1e7, "z": 1e5, "vx": 1e3, "vy": 1e3, "vz": 1e3}
LIMITS: dict[str, dict[str, float]] = {
    "attitude": {"rollspeed": 1e3, "pitchspeed": 1e3, "yawspeed": 1e3},
    "position": _POSITION,
    "imu": {"xacc": 1e4, "yacc": 1e4, "zacc": 1e4},
    "target": {f"target_{k}": v for k, v in _POSITION.items()},
}
"""|value| beyond which a sample is corruption, not flight (see the module docstring)."""
# the same, as (index in the stream's values, limit) pairs
_LIMITS = {s: tuple((STREAM_FIELDS[s].index(k), v) for k, v in lim.items()) for s, lim in LIMITS.items()}
REQUIRED = ("attitude", "position", "imu")
_newest = operator.itemgetter(-1)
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
    implausible: int = 0  # a value beyond LIMITS
    held_back: int = 0  # far-back samples held as possible reboots and dropped
    clock_mismatch: int = 0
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
        self._max_gap_us = self.config.max_gap_s * 1e6
        self.stats = AlignerStats()
        self.events: deque[AlignerEvent] = deque(maxlen=256)
        self._reset_clock()

    def _reset_clock(self) -> None:
        n = self.config.buffer
        self._t: dict[str, deque[float]] = {s: deque(maxlen=n) for s in STREAM_FIELDS}
        self._v: dict[str, deque[tuple[float, ...]]] = {s: deque(maxlen=n) for s in STREAM_FIELDS}
        self._required = [self._t[s] for s in REQUIRED]  # their sample times, for ready_ticks
        # the streams whose buffer may hold two consecutive samples more than max_gap apart: a
        # sample appended that far after the newest (putting one back in order splits a step,
        # dropping the oldest joins none); the others need no gap search
        self._gapped: set[str] = set()
        self._reported: dict[str, float] = {}  # per stream, the start of the last gap reported
        self._next_tick: int | None = None  # index k of the next tick, t = k · period
        self._emitted_until = -math.inf
        self._segment_start = True
        self._back: dict[str, float | None] = dict.fromkeys(STREAM_FIELDS)
        self._clock_warned = False

    # ------------------------------------------------------------------ input

    def push(self, msg: Message) -> tuple[str, float] | None:
        """Feed one message (only the bound autopilot's: the caller filters senders).
        Returns (stream, autopilot µs) of the sample kept, None where none was."""
        sample = stream_sample(msg)
        if sample is None:
            return None
        stream, t, values = sample
        if stream == "servo":  # SERVO_OUTPUT_RAW.time_usec is 32 bits: it wraps every 71.6 min
            t = self._unwrap_servo(t)
        if stream in REQUIRED and not all(map(math.isfinite, values)):
            self.stats.non_finite += 1
            return None
        if any(abs(values[i]) > lim for i, lim in _LIMITS.get(stream, ())):
            self.stats.implausible += 1  # (a NaN, allowed in the target, compares false)
            return None
        ts, vs = self._t[stream], self._v[stream]
        if ts and t <= ts[-1]:
            if t == ts[-1] or t in ts:
                self.stats.duplicate += 1
                return None
            if ts[-1] - t > self.config.reboot_s * 1e6 and stream in REQUIRED:
                if self._reboot_candidate(stream, t):
                    self.stats.held_back += 1
                    return None
                self._reboot(stream, t)
                ts, vs = self._t[stream], self._v[stream]
            elif t <= self._emitted_until:
                self.stats.late += 1
                return None
            else:
                if len(ts) == ts.maxlen:  # a full buffer: the oldest sample makes room
                    ts.popleft()
                    vs.popleft()
                    self.stats.overflow += 1
                i = _bisect(ts, t)
                ts.insert(i, t)
                vs.insert(i, values)
                self.stats.reordered += 1
                self.stats.accepted[stream] += 1
                return stream, t
        self._back[stream] = None
        if len(ts) == ts.maxlen:
            self.stats.overflow += 1
        if ts and t - ts[-1] > self._max_gap_us:
            self._gapped.add(stream)
        ts.append(t)
        vs.append(values)
        self.stats.accepted[stream] += 1
        return stream, t

    def _unwrap_servo(self, t: float) -> float:
        """Put a 32-bit servo timestamp on the 64-bit boot clock of the other streams.

        The wrap count is the one that brings it nearest the newest required sample (or the
        servo stream's own newest, before any), so a link joined after 71.6 minutes of uptime
        works as well as one that saw the wrap happen.
        """
        refs = [self._t[s][-1] for s in REQUIRED if self._t[s]]
        ref = max(refs) if refs else (self._t["servo"][-1] if self._t["servo"] else None)
        if ref is None:
            return t
        return t + round((ref - t) / 2.0**32) * 2.0**32

    def _reboot_candidate(self, stream: str, t: float) -> bool:
        """First sample that goes far back: remember it. True while not yet a reboot."""
        prev = self._back[stream]
        if prev is None or t <= prev:
            self._back[stream] = t
            return True
        return False

    def _reboot(self, stream: str, t: float) -> None:
        """Start again on the new clock: the first sample seen on it (held back) is dropped,
        the second (``t``) starts the stream."""
        self.stats.reboots += 1
        self.events.append(AlignerEvent("reboot", stream, t, f"{stream} clock went back to {t/1e6:.3f} s"))
        self._reset_clock()

    # ----------------------------------------------------------------- output

    def ready_ticks(self) -> int:
        """How many ticks :meth:`pull` could emit now, at most (cheap: no arrays are built).
        Large when the clock has not started yet, so that the first pull is not held back."""
        required = self._required  # called for every message: no generators
        if not all(required):
            return 0
        if self._next_tick is None:
            return 1 << 30
        ready_until: float = min(map(_newest, required))
        return max(0, math.floor(ready_until / self.period_us + 1e-9) - self._next_tick + 1)

    def tick_time_us(self, ahead: int) -> float | None:
        """Autopilot time of the ``ahead``-th tick from the next one to emit (1: that one);
        None before the clock has started."""
        if self._next_tick is None:
            return None
        return (self._next_tick + ahead - 1) * self.period_us

    def newest_us(self, stream: str) -> float:
        """Autopilot time of a stream's newest sample (−inf: none)."""
        ts = self._t[stream]
        return ts[-1] if ts else -math.inf

    def pull(self) -> list[AlignedBatch]:
        """Every tick that can be computed now, as batches of consecutive ticks."""
        if any(not self._t[s] for s in REQUIRED):
            return []
        ready_until = min(self._t[s][-1] for s in REQUIRED)
        if self._next_tick is None:
            start = max(self._t[s][0] for s in REQUIRED)
            if start - ready_until > self.config.reboot_s * 1e6:
                # the streams are on different clocks (e.g. HIGHRES_IMU stamped in UNIX time):
                # nothing can be aligned; say so once and wait
                if not self._clock_warned:
                    self._clock_warned = True
                    self.stats.clock_mismatch += 1
                    firsts = ", ".join(f"{s} {self._t[s][0] / 1e6:.3f} s" for s in REQUIRED)
                    self.events.append(AlignerEvent(
                        "clock", "all", start, f"the streams' clocks disagree ({firsts}): "
                        "expected every stream stamped with time since boot"))
                self._trim(ready_until)
                return []
            self._next_tick = math.ceil(start / self.period_us - 1e-9)
        k0 = self._next_tick
        k1 = math.floor(ready_until / self.period_us + 1e-9)  # last tick index
        if k1 < k0:
            return []
        arrays = {s: np.fromiter(self._t[s], dtype=np.float64, count=len(self._t[s])) for s in REQUIRED}
        index = self._valid_ticks(k0, k1, arrays)
        ticks = np.asarray(index * self.period_us, dtype=np.float64)
        valid: NDArray[np.bool_] | None = None  # None: every tick (the usual case)
        fields: dict[str, Array] = {}
        for s in REQUIRED:
            ts = arrays[s]
            vs = np.asarray(self._v[s], dtype=np.float64)  # (samples, fields)
            names = STREAM_FIELDS[s]
            angles = len(_ANGLES.get(s, ()))  # the first fields
            if angles:
                unwrapped = _unwrap(vs[:, :angles])
                for j in range(angles):
                    fields[names[j]] = _np_interp(ticks, ts, unwrapped[:, j])
                # yaw back into [-pi, pi); roll and pitch never leave it
                fields[names[2]] = (fields[names[2]] + np.pi) % (2 * np.pi) - np.pi
            for j in range(angles, len(names)):
                fields[names[j]] = _np_interp(ticks, ts, vs[:, j])
            ok = _usable(ticks, ts, self._max_gap_us, s not in self._gapped)
            if ok is not None:
                valid = ok if valid is None else valid & ok
        for s in OPTIONAL:
            names = STREAM_FIELDS[s]
            if not self._t[s]:
                for name in names:
                    fields[name] = np.full(ticks.shape[0], np.nan)
                continue
            ts = np.fromiter(self._t[s], dtype=np.float64, count=len(self._t[s]))
            vs = np.asarray(self._v[s], dtype=np.float64)
            idx = np.searchsorted(ts, ticks, side="right") - 1
            at = np.maximum(idx, 0)
            fresh = (idx >= 0) & (ticks - ts[at] <= self.config.hold_s * 1e6)
            held = vs.take(at, axis=0)  # every field at once: one column each
            np.copyto(held, np.nan, where=~fresh[:, None])
            for j, name in enumerate(names):
                fields[name] = held[:, j]
        self._next_tick = k1 + 1
        self._emitted_until = k1 * self.period_us
        self._trim(self._emitted_until)
        # a batch also breaks where ticks were skipped (a gap between them)
        breaks = None if index.shape[0] == k1 - k0 + 1 else (  # None: none skipped
            np.concatenate([index[:1] > k0, np.diff(index) > 1]))
        return self._split(ticks, fields, valid, breaks)

    def _valid_ticks(self, k0: int, k1: int, arrays: dict[str, Array]) -> NDArray[np.int64]:
        """Tick indices in [k0, k1] outside every gap of a required stream (``arrays``: each
        one's sample times); gaps reported. Only the streams in ``_gapped`` are searched, and
        those found without a gap leave it.

        Built without allocating the ticks inside a gap, however long the outage was.
        """
        max_gap = self._max_gap_us
        gaps: list[tuple[float, float, str]] = []
        for s in REQUIRED:
            ts = arrays[s]
            if s not in self._gapped:
                continue  # no gap: the usual case, without a search
            steps = ts[1:] - ts[:-1]
            if ts.shape[0] < 2 or steps.max() <= max_gap:
                self._gapped.discard(s)  # none now (dropping the oldest samples makes none)
                continue
            for i in np.flatnonzero(steps > max_gap):
                a, b = float(ts[i]), float(ts[i + 1])
                if b > k0 * self.period_us:
                    gaps.append((a, b, s))
        keep: list[tuple[int, int]] = []
        lo = k0
        for a, b, s in sorted(gaps):
            ka = math.floor(a / self.period_us + 1e-9)  # last tick at or before a
            kb = math.ceil(b / self.period_us - 1e-9)  # first tick at or after b
            if ka >= lo:
                keep.append((lo, min(ka, k1)))
            if kb > lo:
                # one outage, one report: not for a stream whose gap lies inside another's, nor
                # again at the next pull (a gap not yet passed stays in the buffer)
                if not any(g[0] < a < g[1] for g in gaps) and self._reported.get(s) != a:
                    self._reported[s] = a
                    self.stats.gaps += 1
                    self.events.append(AlignerEvent(
                        "gap", s, a, f"no {s} sample for {(b - a) / 1e6:.3f} s "
                                     f"(more than {self.config.max_gap_s:g} s)"))
                lo = max(lo, kb)
        if lo <= k1:
            keep.append((lo, k1))
        if len(keep) == 1:
            return np.arange(keep[0][0], keep[0][1] + 1, dtype=np.int64)
        parts = [np.arange(x, y + 1, dtype=np.int64) for x, y in keep if y >= x]
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)

    def _split(self, ticks: Array, fields: dict[str, Array], valid: NDArray[np.bool_] | None,
               breaks: NDArray[np.bool_] | None) -> list[AlignedBatch]:
        """Runs of valid ticks, split where ticks were skipped; each break starts a segment.
        ``valid`` None: every tick is; ``breaks`` None: none was skipped."""
        out: list[AlignedBatch] = []
        if ticks.shape[0] == 0:
            self._segment_start = True
            return out
        if (valid is None or valid.all()) and (breaks is None or not breaks.any()):
            out.append(AlignedBatch(ticks, fields, self._segment_start))  # one run, the usual case
            self._segment_start = False
            self.stats.ticks += int(ticks.shape[0])
            return out
        if valid is None:
            valid = np.ones(ticks.shape[0], dtype=bool)
        if breaks is None:
            breaks = np.zeros(ticks.shape[0], dtype=bool)
        starts = valid & (np.concatenate([[True], ~valid[:-1]]) | breaks)
        edges = np.flatnonzero(starts)
        for i, a in enumerate(edges):
            end = int(edges[i + 1]) if i + 1 < len(edges) else len(ticks)
            run = np.flatnonzero(valid[a:end])
            b = int(a) + int(run[-1]) + 1 if run.size else int(a)
            start = self._segment_start or a > 0 or bool(breaks[a])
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


def _unwrap(p: Array) -> Array:
    """``np.unwrap(p, axis=0)`` (columns of angles in radians, period 2π), with the same
    arithmetic (equal to the bit) and a tenth of its cost on the short columns a pull has."""
    dd = p[1:] - p[:-1]
    if not (np.abs(dd) >= math.pi).any():
        return p  # nothing to correct (np.unwrap would add zeros)
    ddmod = np.mod(dd + math.pi, 2 * math.pi) - math.pi
    np.copyto(ddmod, math.pi, where=(ddmod == -math.pi) & (dd > 0))
    correct = ddmod - dd
    np.copyto(correct, 0.0, where=np.abs(dd) < math.pi)
    up = np.array(p, dtype=np.float64)
    up[1:] = p[1:] + correct.cumsum(axis=0)
    return up


def _usable(x: Array, xp: Array, max_gap: float, gap_free: bool) -> NDArray[np.bool_] | None:
    """Whether each tick of the increasing ``x`` can be interpolated from the samples at the
    increasing ``xp``: it is a sample time, or lies between two samples at most ``max_gap``
    apart (or beyond the newest: the aligner never asks for one there). None where every one
    can: ``gap_free`` (no two consecutive samples further apart) and none before the oldest."""
    if gap_free and (x.shape[0] == 0 or x[0] >= xp[0]):
        return None
    n = xp.shape[0]
    j = np.searchsorted(xp, x, side="right") - 1  # xp[j] <= x < xp[j + 1]
    if n == 1:
        return j >= 0
    jc = np.maximum(j, 0)
    j0 = np.minimum(jc, n - 2)
    span = xp[j0 + 1] - xp[j0]
    at = (xp[jc] == x) | (x >= xp[-1])
    ok: NDArray[np.bool_] = (j >= 0) & (at | (span <= max_gap))
    return ok


def _bisect(ts: deque[float], t: float) -> int:
    lo, hi = 0, len(ts)
    while lo < hi:
        mid = (lo + hi) // 2
        if ts[mid] < t:
            lo = mid + 1
        else:
            hi = mid
    return lo
