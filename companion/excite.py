"""The live excitation flight of ``companion identify``: fly small doublets, record everything.

On a vehicle already hovering under autopilot control, :func:`fly_excitation` connects with the
product's :class:`~companion.link.Link`, reads every parameter (so the controller gains are in
the recording), takes the hover point, and flies with SET_POSITION_TARGET_LOCAL_NED (position and
yaw, MAV_FRAME_LOCAL_NED) the plan of :func:`excitation_plan`: per axis, doublets of ± the
amplitude with half-periods of 0.5, 1 and 2 s, each followed by 3 s at the hover point, the whole
sequence twice (the second repetition is the identifier's held-out part). Every frame received
and sent goes into a standard ``.tlog`` (:class:`~companion.tlog.TlogWriter`); the excitation
windows go beside it as ``<out>.segments.json``.

Timing is the autopilot's: a segment starts at the first ATTITUDE whose ``time_boot_ms`` reaches
its planned start, and the segments report the ``time_boot_ms`` at which each target was sent.
``time.monotonic()`` (the event loop's clock) only judges stale telemetry and bounds the waits.

The flight aborts at once on: a mode change by anybody else, a disarm, a height below the
minimum, telemetry older than ``stale_s``, a height error beyond ``max_error_m`` from the
commanded point or a horizontal one beyond ``max_drift_m``, a lost link. The two are apart
because the excitation is vertical (and yaw): the height follows it closely, while a GPS
position wanders on its own (PX4 SITL's SIH quad, held at one OFFBOARD set-point, wandered
0.79 m in 10 s; one 0.5 m limit on both aborted every PX4 excitation). After a mode change by
someone else, or a disarm, nothing more is sent (the pilot or the ground station has the
vehicle); otherwise the hover point is commanded again and the original mode restored.

ArduPilot flies in GUIDED (entered from LOITER, POSHOLD or BRAKE, and left for that mode at the
end). PX4 flies in OFFBOARD, which it enters only with a setpoint stream already coming (more
than 2 Hz) and leaves for its failsafe when the stream stops: the hover point is streamed at
10 Hz (:data:`KEEPALIVE_MS`) for :data:`PX4_PRESTREAM_S` before the switch from POSCTL or
AUTO.LOITER, and on, at the hover point, until the switch back has been seen.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import NamedTuple

from companion.errors import ExcitationRefused, LinkLost
from companion.link import Link, LinkConfig, StreamRequest
from companion.messages import (
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_PARAM_TYPE_REAL32,
    MSG_ID_ATTITUDE,
    MSG_ID_HIGHRES_IMU,
    MSG_ID_LOCAL_POSITION_NED,
    MSG_ID_PID_TUNING,
    MSG_ID_POSITION_TARGET_LOCAL_NED,
    MSG_ID_SERVO_OUTPUT_RAW,
    Attitude,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    ParamRequestRead,
    ParamSet,
    ParamValue,
    PositionTargetLocalNed,
    Received,
    ServoOutputRaw,
    SetPositionTargetLocalNed,
)
from companion.tlog import TlogWriter
from companion.vehicle import Flavour, flavour_of, is_armed, mode_name, set_mode_params

__all__ = [
    "AXES",
    "STREAMS",
    "TYPE_MASK_POSITION_YAW",
    "ExcitationReport",
    "Segment",
    "excitation_plan",
    "fly_excitation",
]

AXES = ("altitude", "yaw")
"""The axes an excitation can fly, in the order they are flown."""
HALF_PERIODS_S = (0.5, 1.0, 2.0)
REST_S = 3.0
REPEATS = 2
SETTLE_S = 3.0
"""At the hover point before the first doublet (the first segment, a rest)."""
KEEPALIVE_MS = 100
"""A target unchanged this long (autopilot time) is sent again."""
MAV_FRAME_LOCAL_NED = 1
TYPE_MASK_POSITION_YAW = 0b1001_1111_1000
"""POSITION_TARGET_TYPEMASK: use x, y, z and yaw; ignore velocity (bits 3-5), acceleration
(6-8) and yaw rate (11)."""
TAKE_OVER_FROM: dict[Flavour, tuple[str, ...]] = {
    "ardupilot": ("GUIDED", "LOITER", "POSHOLD", "BRAKE"), "px4": ("POSCTL", "AUTO.LOITER")}
"""The modes the excitation may take the vehicle from (and gives it back to at the end). Not PX4
OFFBOARD: someone else streams its setpoints."""
FLY_IN: dict[Flavour, str] = {"ardupilot": "GUIDED", "px4": "OFFBOARD"}
"""The mode the excitation flies in."""
PX4_PRESTREAM_S = 1.0
"""PX4: the setpoint stream runs this long before the switch to OFFBOARD."""
STREAMS = (
    StreamRequest(MSG_ID_ATTITUDE, "ATTITUDE", 250.0),
    StreamRequest(MSG_ID_LOCAL_POSITION_NED, "LOCAL_POSITION_NED", 100.0),
    StreamRequest(MSG_ID_HIGHRES_IMU, "HIGHRES_IMU", 250.0),
    StreamRequest(MSG_ID_SERVO_OUTPUT_RAW, "SERVO_OUTPUT_RAW", 100.0),
    StreamRequest(MSG_ID_POSITION_TARGET_LOCAL_NED, "POSITION_TARGET_LOCAL_NED", 50.0),
)
"""The streams asked for (SET_MESSAGE_INTERVAL), at these rates."""
_STREAM_NAMES = {s.msg_id: s.name for s in STREAMS}
_TYPES = {Attitude: MSG_ID_ATTITUDE, LocalPositionNed: MSG_ID_LOCAL_POSITION_NED,
          HighresImu: MSG_ID_HIGHRES_IMU, ServoOutputRaw: MSG_ID_SERVO_OUTPUT_RAW,
          PositionTargetLocalNed: MSG_ID_POSITION_TARGET_LOCAL_NED}
RESTORE_WAIT_S = 5.0
"""After stale telemetry or a lost link, how long to wait for it to come back before restoring."""
RESTORE_TARGETS = 3
_CONNECT_S = 10.0
_TELEMETRY_S = 5.0
_MODE_S = 3.0
_PARAM_S = 2.0
PID_TUNING_MASK = 1 | 4 | 8
"""ArduPilot's GCS_PID_MASK bits set for the flight: roll, yaw, vertical acceleration."""
PID_TUNING_HZ = 100.0
_RECORD_EVERY_S = 0.05
_SYNC_EVERY_S = 1.0
_TICK_S = 0.05


class Segment(NamedTuple):
    """One piece of the excitation: the offset from the hover point held from ``t_start_ms``
    to ``t_end_ms`` (``time_boot_ms``). ``amplitude``: metres up for ``altitude``, degrees
    (clockwise seen from above, NED yaw) for ``yaw``, 0 for a ``rest``. ``kind``: ``doublet``
    (altitude), ``step`` (yaw) or ``rest``. ``repetition``: 1 for the first pass, 2 for the
    second (the identifier's held-out part)."""

    axis: str
    kind: str
    t_start_ms: int
    t_end_ms: int
    amplitude: float
    repetition: int


@dataclass(frozen=True, slots=True)
class ExcitationReport:
    """What :func:`fly_excitation` flew: the tlog, the segments as flown (autopilot time), why
    it stopped early (``aborted``, None when it did not), how many parameters were read, the
    hover point (x, y, z NED metres, yaw radians) and the stream rates delivered during the
    excitation (messages per second of autopilot time)."""

    path: Path
    axes: tuple[str, ...]
    started_ms: int
    ended_ms: int
    segments: list[Segment]
    aborted: str | None
    params_count: int
    hover: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    rates_hz: dict[str, float] = field(default_factory=dict)
    segments_path: Path | None = None

    @property
    def duration_s(self) -> float:
        """Autopilot seconds from the first target to the last."""
        return (self.ended_ms - self.started_ms) / 1000.0


def excitation_plan(axes: Sequence[str] = AXES, amplitude_m: float = 0.10, amplitude_deg: float = 10.0, *,
                    half_periods_s: Sequence[float] = HALF_PERIODS_S, rest_s: float = REST_S,
                    repeats: int = REPEATS, settle_s: float = SETTLE_S) -> list[Segment]:
    """The planned segments, times in ms from the start: a ``settle_s`` rest, then per axis
    ``repeats`` times, for each half-period h: +amplitude for h, −amplitude for h, ``rest_s`` at
    the hover point. ValueError naming the argument for an unknown axis or a bad number."""
    if not axes or len(set(axes)) != len(axes) or any(a not in AXES for a in axes):
        raise ValueError(f"axes={list(axes)!r}: expected one or more of {', '.join(AXES)}, each once")
    for name, value, hi in (("amplitude_m", amplitude_m, 1.0), ("amplitude_deg", amplitude_deg, 45.0)):
        if not (isinstance(value, int | float) and 0.0 < value <= hi):
            raise ValueError(f"{name}={value!r}: expected more than 0 and at most {hi:g}")
    if not half_periods_s or any(not (0.05 <= h <= 10.0) for h in half_periods_s):
        raise ValueError(f"half_periods_s={list(half_periods_s)!r}: expected seconds from 0.05 to 10")
    for name, value in (("rest_s", rest_s), ("settle_s", settle_s)):
        if not 0.0 <= value <= 30.0:
            raise ValueError(f"{name}={value!r}: expected 0 to 30 seconds")
    if not 1 <= repeats <= 10:
        raise ValueError(f"repeats={repeats!r}: expected 1 to 10")
    plan: list[Segment] = []
    t = round(settle_s * 1000)
    if t:
        plan.append(Segment(axes[0], "rest", 0, t, 0.0, 1))
    for axis in axes:
        kind, amp = ("doublet", float(amplitude_m)) if axis == "altitude" else ("step", float(amplitude_deg))
        for r in range(1, repeats + 1):
            for h in half_periods_s:
                h_ms, rest = round(h * 1000), round(rest_s * 1000)
                plan += [Segment(axis, kind, t, t + h_ms, amp, r),
                         Segment(axis, kind, t + h_ms, t + 2 * h_ms, -amp, r)]
                t += 2 * h_ms
                if rest:
                    plan.append(Segment(axis, "rest", t, t + rest, 0.0, r))
                    t += rest
    return plan


async def fly_excitation(connection: str, out: Path, *, axes: Sequence[str] = AXES, amplitude_m: float = 0.10,
                         amplitude_deg: float = 10.0, min_height_m: float = 1.0, max_error_m: float = 0.5,
                         max_drift_m: float = 2.0, stale_s: float = 0.5,
                         on_event: Callable[[str], None] | None = None,
                         half_periods_s: Sequence[float] = HALF_PERIODS_S, rest_s: float = REST_S,
                         repeats: int = REPEATS, settle_s: float = SETTLE_S,
                         params_timeout_s: float = 60.0) -> ExcitationReport:
    """Fly the excitation of :func:`excitation_plan` on the hovering vehicle at ``connection``
    (``tcp:127.0.0.1:5762``, ``udpin:0.0.0.0:14550``...) and record it into the tlog ``out``.

    Requires a vehicle armed, higher than ``min_height_m`` (LOCAL_POSITION_NED), in a mode of
    :data:`TAKE_OVER_FROM` (ArduPilot: flown in GUIDED; PX4: in OFFBOARD, the hover point
    streamed first); raises :class:`ExcitationRefused` otherwise
    (nothing flown), :class:`~companion.errors.LinkLost` when no autopilot answers,
    :class:`~companion.errors.ParamsIncomplete` when the parameters do not all come. Once
    flying, it does not raise for what the vehicle or the link does: the report's ``aborted``
    says why it stopped early. The tlog is closed and kept in every case; the segments are
    written to ``<out>.segments.json`` whenever something was flown.
    """
    plan = excitation_plan(axes, amplitude_m, amplitude_deg, half_periods_s=half_periods_s,
                           rest_s=rest_s, repeats=repeats, settle_s=settle_s)
    if "altitude" in axes and not max_error_m > 2 * amplitude_m:
        raise ValueError(f"max_error_m={max_error_m!r}: expected more than twice amplitude_m "
                         f"({2 * amplitude_m:g} m: the step from +amplitude to -amplitude)")
    for name, value in (("min_height_m", min_height_m), ("stale_s", stale_s), ("max_error_m", max_error_m),
                        ("max_drift_m", max_drift_m)):
        if not (isinstance(value, int | float) and 0.0 < value < 100.0):
            raise ValueError(f"{name}={value!r}: expected a positive number below 100")
    out = Path(out)
    with TlogWriter(out) as writer:
        async with Link(LinkConfig(connection, streams=STREAMS)) as link:
            frames: list[bytes] = []
            link.tap = link.tap_sent = frames
            recorder = asyncio.create_task(_record(writer, frames), name="excite recorder")
            flight = _Flight(link, plan, tuple(axes), min_height_m=min_height_m, max_error_m=max_error_m,
                             max_drift_m=max_drift_m, stale_s=stale_s, on_event=on_event)
            link.listen(flight.on_messages)
            try:
                report = await flight.run(out, params_timeout_s)
            finally:
                recorder.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await recorder
                _write(writer, frames)
    segments_path = out.with_name(out.name + ".segments.json")
    segments_path.write_text(json.dumps(_segments_document(report, out), indent=1) + "\n")
    return replace(report, segments_path=segments_path)


# -- the flight --------------------------------------------------------------------------------


class _Flight:
    """One excitation on one link: the listener's view of the vehicle, and the loop that flies."""

    def __init__(self, link: Link, plan: list[Segment], axes: tuple[str, ...], *, min_height_m: float,
                 max_error_m: float, max_drift_m: float, stale_s: float,
                 on_event: Callable[[str], None] | None) -> None:
        self.link = link
        self.plan = plan
        self.axes = axes
        self.min_height_m = min_height_m
        self.max_error_m = max_error_m
        self.max_drift_m = max_drift_m
        self.stale_s = stale_s
        self.on_event = on_event
        self.wake = asyncio.Event()
        self.heartbeat: Heartbeat | None = None
        self.attitude: Attitude | None = None
        self.attitude_mono = 0.0
        self.position: LocalPositionNed | None = None
        self.position_mono = 0.0
        self.flavour: Flavour = "ardupilot"
        self.owned = False  # the mode we fly in is ours: any other mode now is someone else's doing
        self.streaming: tuple[float, float, float, float] | None = None  # PX4: the target kept alive
        self.sent_mono = 0.0
        self.target: tuple[float, float, float] | None = None  # the commanded point (NED)
        self.abort: str | None = None
        self.counting = False
        self.counts: dict[int, int] = {}
        self.param_echo: dict[str, float] = {}

    # the listener: runs in the link's read callback, must not block ----------------------------

    def on_messages(self, batch: list[tuple[float, Received]]) -> None:
        for mono, rx in batch:
            m = rx.message
            if isinstance(m, Attitude):
                self.attitude, self.attitude_mono = m, mono
            elif isinstance(m, LocalPositionNed):
                self.position, self.position_mono = m, mono
                self._check_position(m)
            elif isinstance(m, Heartbeat):
                self.heartbeat = m
                self._check_heartbeat(m)
            elif isinstance(m, ParamValue):
                self.param_echo[m.param_id] = m.param_value
            if self.counting:
                msg_id = _TYPES.get(type(m))
                if msg_id is not None:
                    self.counts[msg_id] = self.counts.get(msg_id, 0) + 1
        self.wake.set()

    def _check_heartbeat(self, hb: Heartbeat) -> None:
        if not self.owned or self.abort is not None:
            return
        if not is_armed(hb):
            self.abort = "disarmed"
        elif mode_name(self.flavour, hb.custom_mode) != FLY_IN[self.flavour]:
            self.abort = f"mode changed to {mode_name(self.flavour, hb.custom_mode)} by someone else"

    def _check_position(self, p: LocalPositionNed) -> None:
        if not self.owned or self.abort is not None:
            return
        if -p.z < self.min_height_m:
            self.abort = f"height {-p.z:.2f} m below the minimum {self.min_height_m:g} m"
        elif self.target is not None:
            tx, ty, tz = self.target
            error, drift = abs(p.z - tz), math.hypot(p.x - tx, p.y - ty)
            if error > self.max_error_m:
                self.abort = f"height error {error:.2f} m beyond {self.max_error_m:g} m"
            elif drift > self.max_drift_m:
                self.abort = f"horizontal position error {drift:.2f} m beyond {self.max_drift_m:g} m"

    # the loop ---------------------------------------------------------------------------------

    def say(self, text: str) -> None:
        if self.on_event is not None:
            self.on_event(text)

    async def run(self, out: Path, params_timeout_s: float) -> ExcitationReport:
        link = self.link
        connection = link.config.connection
        await self._wait_for(lambda: link.target is not None and self.heartbeat is not None, _CONNECT_S,
                             LinkLost(f"{connection}: no autopilot heartbeat in {_CONNECT_S:g} s"))
        hb = self.heartbeat
        assert hb is not None and link.target is not None
        flavour = flavour_of(hb.autopilot)
        if flavour is None:
            raise ExcitationRefused(f"autopilot type {hb.autopilot} is neither ArduPilot nor PX4")
        self.flavour = flavour
        fly_in, take_over = FLY_IN[flavour], TAKE_OVER_FROM[flavour]
        self.say(f"bound to {'PX4' if flavour == 'px4' else 'ArduPilot'} {link.target[0]}/{link.target[1]} "
                 f"on {connection}")
        params = await link.fetch_params(timeout_s=params_timeout_s)
        self.say(f"read {len(params)} parameters")
        await self._wait_for(self._fresh, _TELEMETRY_S, ExcitationRefused(
            f"no fresh ATTITUDE and LOCAL_POSITION_NED within {_TELEMETRY_S:g} s "
            "(LOCAL_POSITION_NED needs an EKF origin)"))
        hb, att, pos = self.heartbeat, self.attitude, self.position
        assert hb is not None and att is not None and pos is not None
        original = mode_name(flavour, hb.custom_mode)
        if not is_armed(hb):
            raise ExcitationRefused("the vehicle is not armed")
        if -pos.z < self.min_height_m:
            raise ExcitationRefused(f"height {-pos.z:.2f} m is below the minimum {self.min_height_m:g} m")
        if original not in take_over:
            raise ExcitationRefused(f"mode {original}: expected one of {', '.join(take_over)}")
        hover = (pos.x, pos.y, pos.z, att.yaw)
        self.say(f"hover point x {pos.x:.2f} y {pos.y:.2f} z {pos.z:.2f} m, yaw "
                 f"{math.degrees(att.yaw):.1f} deg, in {original}")
        pid_mask = await self._pid_tuning_on(params) if flavour == "ardupilot" else None
        keepalive = asyncio.create_task(self._keepalive(), name="excite keepalive")
        try:
            if flavour == "px4":
                self.streaming = hover
                await asyncio.sleep(PX4_PRESTREAM_S)  # OFFBOARD is refused without a stream
            if original != fly_in:
                if not await self._set_mode(fly_in):
                    raise ExcitationRefused(f"the switch from {original} to {fly_in} was not taken")
                self.say(f"{original} → {fly_in}")
            self.owned = True
            self.target = hover[:3]
            started, ended, segments = await self._fly(hover)
            if self.abort is not None:
                self.say(f"aborted: {self.abort}")
            await self._restore(hover, original)
        finally:
            self.streaming = None
            keepalive.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await keepalive
            if flavour == "ardupilot":
                await self._after(pid_mask)
        span = max(ended - started, 1) / 1000.0
        rates = {_STREAM_NAMES[i]: round(n / span, 1) for i, n in sorted(self.counts.items())}
        return ExcitationReport(out, self.axes, started, ended, segments, self.abort, len(params),
                                (float(hover[0]), float(hover[1]), float(hover[2]), float(hover[3])), rates)

    async def _fly(self, hover: tuple[float, float, float, float]) -> tuple[int, int, list[Segment]]:
        """Fly the plan from the next ATTITUDE on; (started, ended, segments as flown)."""
        assert self.attitude is not None
        t0 = self.attitude.time_boot_ms
        flown: list[Segment] = []
        i, last_sent, last_target = -1, -(2**31), None
        now_ms = t0
        self.counting = True
        while not self.link.notices.empty():  # what the link noticed before the flight is past
            self.link.notices.get_nowait()
        while self.abort is None:
            self._check_link()
            if self.abort is not None:
                break
            now_ms = self.attitude.time_boot_ms
            while i + 1 < len(self.plan) and now_ms - t0 >= self.plan[i + 1].t_start_ms:
                i += 1
                seg = self.plan[i]
                if flown:
                    flown[-1] = flown[-1]._replace(t_end_ms=now_ms)
                flown.append(seg._replace(t_start_ms=now_ms, t_end_ms=now_ms))
                if seg.kind != "rest" and seg.amplitude > 0:
                    h = (seg.t_end_ms - seg.t_start_ms) / 1000.0
                    self.say(f"{seg.axis} {seg.kind} ±{seg.amplitude:g}, half-period {h:g} s "
                             f"(repetition {seg.repetition})")
            if now_ms - t0 >= self.plan[-1].t_end_ms:
                break
            target = _target(hover, self.plan[i] if i >= 0 else None)
            if target != last_target or now_ms - last_sent >= KEEPALIVE_MS:
                self.target = target[:3]
                if self.streaming is not None:
                    self.streaming = target
                await self._send_target(now_ms, target)
                last_sent, last_target = now_ms, target
            self.wake.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(_TICK_S):
                    await self.wake.wait()
        self.counting = False
        if self.abort is not None and flown:
            now_ms = max(now_ms, self.attitude.time_boot_ms)
        if flown:
            flown[-1] = flown[-1]._replace(t_end_ms=now_ms)
        return t0, now_ms, flown

    def _check_link(self) -> None:
        """Stale telemetry, a link lost: the abort reasons the listener cannot see."""
        now = asyncio.get_running_loop().time()
        lost = None
        while not self.link.notices.empty():
            notice = self.link.notices.get_nowait()
            if notice.kind in ("lost", "transport_closed"):
                lost = f"link lost ({notice.kind}: {notice.detail})"
        if lost is not None:
            self.abort = lost
            return
        for name, mono in (("ATTITUDE", self.attitude_mono), ("LOCAL_POSITION_NED", self.position_mono)):
            if now - mono > self.stale_s:
                self.abort = f"telemetry stale: no {name} for {now - mono:.2f} s (limit {self.stale_s:g} s)"
                return

    async def _keepalive(self) -> None:
        """PX4: send the streamed target whenever none has gone for :data:`KEEPALIVE_MS` (before
        the switch to OFFBOARD, while switching back; the flight loop sends its own)."""
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(KEEPALIVE_MS / 4000.0)
            target = self.streaming
            if target is not None and loop.time() - self.sent_mono >= KEEPALIVE_MS / 1000.0:
                await self._send_target(self.attitude.time_boot_ms if self.attitude else 0, target)

    async def _send_target(self, now_ms: int, target: tuple[float, float, float, float]) -> bool:
        assert self.link.target is not None
        self.sent_mono = asyncio.get_running_loop().time()
        x, y, z, yaw = target
        return await self.link.send(SetPositionTargetLocalNed(
            now_ms, self.link.target[0], self.link.target[1], MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION_YAW,
            x, y, z, yaw=yaw))

    async def _restore(self, hover: tuple[float, float, float, float], original: str) -> None:
        """Back to the hover point and the original mode, unless someone else has the vehicle.
        After stale telemetry or a lost link, first wait (up to :data:`RESTORE_WAIT_S`) for the
        telemetry to come back, so that the hover point is not sent into a dead link."""
        if not self._fresh():
            with contextlib.suppress(TimeoutError):
                await self._wait_for(self._fresh, RESTORE_WAIT_S, TimeoutError())
        hb = self.heartbeat
        fly_in = FLY_IN[self.flavour]
        still_ours = hb is not None and is_armed(hb) and mode_name(self.flavour, hb.custom_mode) == fly_in
        self.owned = False
        if not still_ours:
            self.streaming = None
            self.say(f"not restoring: the vehicle is no longer in our {fly_in}")
            return
        assert self.attitude is not None
        if self.streaming is not None:
            self.streaming = hover
        for _ in range(RESTORE_TARGETS):  # no acknowledgement for a target: send it a few times
            await self._send_target(self.attitude.time_boot_ms, hover)
            await asyncio.sleep(KEEPALIVE_MS / 1000.0)
        self.say("hover point commanded again")
        if original != fly_in:
            if await self._set_mode(original):
                self.say(f"{fly_in} → {original}")
            else:
                self.say(f"could not switch back to {original}: the vehicle holds the hover point in {fly_in}"
                         + (" until PX4's offboard-loss failsafe" if self.flavour == "px4" else ""))
        self.streaming = None

    async def _set_param(self, name: str, value: float) -> bool:
        """PARAM_SET, resent until the autopilot's PARAM_VALUE echoes the value (3 tries)."""
        assert self.link.target is not None
        self.param_echo.pop(name, None)
        for _ in range(3):
            await self.link.send(ParamSet(self.link.target[0], self.link.target[1], name, float(value),
                                          MAV_PARAM_TYPE_REAL32))
            with contextlib.suppress(TimeoutError):
                await self._wait_for(lambda: abs(self.param_echo.get(name, math.nan) - value) < 1e-6,
                                     _PARAM_S, TimeoutError())
                return True
        self.say(f"{name} = {value:g} was not echoed by the autopilot")
        return False

    async def _pid_tuning_on(self, params: dict[str, float]) -> float | None:
        """ArduPilot: have it send PID_TUNING for roll, yaw and the vertical acceleration
        (GCS_PID_MASK bits 1, 4, 8) at 100 Hz for the flight: the controllers' own output, which
        the identifier reads (their gains are parameters, their output is not otherwise sent).
        The mask as it was, to put back; None where it could not be set."""
        old = params.get("GCS_PID_MASK")
        if old is None:
            return None
        want = float(int(old) | PID_TUNING_MASK)
        if want != old and not await self._set_param("GCS_PID_MASK", want):
            return None
        out = await self.link.command(MAV_CMD_SET_MESSAGE_INTERVAL, (MSG_ID_PID_TUNING, 1e6 / PID_TUNING_HZ))
        self.say(f"PID_TUNING at {PID_TUNING_HZ:g} Hz ({'asked' if out.ok else out.result.value})")
        return old

    async def _after(self, pid_mask: float | None) -> None:
        """ArduPilot, at the end: the hover throttle as learned during the flight (a parameter
        the autopilot updates, read again into the log), and GCS_PID_MASK as it was."""
        assert self.link.target is not None
        if self.abort is None:  # an aborted flight identifies nothing: no reason to linger
            self.param_echo.pop("MOT_THST_HOVER", None)
            await self.link.send(ParamRequestRead(self.link.target[0], self.link.target[1],
                                                  "MOT_THST_HOVER", -1))
            with contextlib.suppress(TimeoutError):
                await self._wait_for(lambda: "MOT_THST_HOVER" in self.param_echo, _PARAM_S, TimeoutError())
        if pid_mask is not None and pid_mask != float(int(pid_mask) | PID_TUNING_MASK):
            await self._set_param("GCS_PID_MASK", pid_mask)

    async def _set_mode(self, name: str) -> bool:
        out = await self.link.command(MAV_CMD_DO_SET_MODE, set_mode_params(self.flavour, name))
        if not out.ok:
            self.say(f"DO_SET_MODE {name}: {out.result.value}")
            return False
        with contextlib.suppress(TimeoutError):
            await self._wait_for(lambda: self.heartbeat is not None
                                 and mode_name(self.flavour, self.heartbeat.custom_mode) == name,
                                 _MODE_S, TimeoutError())
            return True
        self.say(f"DO_SET_MODE {name} accepted but the heartbeat does not show it after {_MODE_S:g} s")
        return False

    def _fresh(self) -> bool:
        now = asyncio.get_running_loop().time()
        return (self.attitude is not None and self.position is not None and self.heartbeat is not None
                and now - self.attitude_mono <= self.stale_s and now - self.position_mono <= self.stale_s)

    async def _wait_for(self, ready: Callable[[], bool], timeout_s: float, error: BaseException) -> None:
        try:
            async with asyncio.timeout(timeout_s):
                while not ready():
                    self.wake.clear()
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(_TICK_S):
                            await self.wake.wait()
        except TimeoutError:
            raise error from None


def _target(hover: tuple[float, float, float, float],
            seg: Segment | None) -> tuple[float, float, float, float]:
    """The commanded (x, y, z, yaw) for a segment: the hover point moved up or turned."""
    x, y, z, yaw = hover
    if seg is None or seg.kind == "rest":
        return hover
    if seg.axis == "altitude":
        return x, y, z - seg.amplitude, yaw
    turned = yaw + math.radians(seg.amplitude)
    return x, y, z, math.atan2(math.sin(turned), math.cos(turned))


# -- the recording ------------------------------------------------------------------------------


async def _record(writer: TlogWriter, frames: list[bytes]) -> None:
    """Write the tapped frames every 50 ms; push them to the operating system every second."""
    synced = time.monotonic()
    while True:
        await asyncio.sleep(_RECORD_EVERY_S)
        _write(writer, frames)
        if time.monotonic() - synced >= _SYNC_EVERY_S:
            writer.flush()
            synced = time.monotonic()


def _write(writer: TlogWriter, frames: list[bytes]) -> None:
    now_us = time.time_ns() // 1000  # a tlog stamps frames with the wall clock (its format)
    for f in frames:
        writer.write_raw(now_us, f)
    frames.clear()


def _segments_document(report: ExcitationReport, out: Path) -> dict[str, object]:
    return {"tlog": out.name, "axes": list(report.axes), "started_ms": report.started_ms,
            "ended_ms": report.ended_ms, "aborted": report.aborted, "params_count": report.params_count,
            "hover": dict(zip(("x", "y", "z", "yaw"), report.hover, strict=True)),
            "units": {"time": "time_boot_ms", "altitude": "m up", "yaw": "deg"},
            "rates_hz": report.rates_hz, "segments": [s._asdict() for s in report.segments]}

