"""The service: telemetry in, a detected interaction, a hold, a release, and a record of it all.

One :class:`Service` runs one vehicle, as one ``asyncio.TaskGroup`` of named tasks:

- **link**: :class:`~companion.link.Link` (heartbeat, binding, streams, commands);
- **pipeline**: the bound autopilot's messages → :class:`~companion.interaction.DetectionPath`
  (align → features → TID → steps → LSTM → decision), in the batches the socket delivers, run
  in the link's read callback (:meth:`Service._messages`, no task switch per datagram); the
  latest state (armed, mode, height, speed, tilt, freshness) for the gate; the task itself
  only ends the service when the link fails;
- **supervisor**: the state machine, every 50 ms, and the health it publishes (ticked in the
  wake-up of the first pull after it is due, its own timer only where no pull comes);
- **actions**: the handover, one at a time: gate → hold → release → give control back;
- **events**: every event to the JSONL log (fsynced), STATUSTEXT and MQTT, in order;
- **mqtt** (when configured) and the **enable/disable** commands it brings.

States, each change an event::

    waiting_for_autopilot → on_ground → airborne → hover_settling → ready
    ready → detected → holding → releasing → released → (enable: re-grab) → hover_settling

Safety gate, checked at the detection, before any command: armed; in a mode the profile
allows; above its minimum height; hovering when the interaction began (speed and tilt inside
the profile's limits for its settle time, at the detection's onset: a pull itself moves the
vehicle); every required stream fresh and at the rate the detector needs, measured on the
autopilot's clock (a lost request leaves a stream at the autopilot's default rate, where the
detector would see an interpolated, lagging signal), and a HEARTBEAT within 3.5 s (the armed
state and the mode are its); the link up; detection enabled; the payload held. A failed check is
an event naming it, and nothing is sent. The same telemetry checks keep the service from
becoming ready.

Choices (documented, not accidental): a hold that the autopilot does not acknowledge aborts the
handover (no release without a hold); a release that fails is retried ``release_attempts``
times and then reported as critical, with the payload still held and the service ready again;
no release is sent or awaited later than ``release_deadline_s`` after the detection, and one
still IN_PROGRESS ``release_progress_s`` after it was sent is sent again (its final ACK may be
the frame a lossy link lost); a release never confirmed says the gripper's state is unknown;
a failure to write the event log is reported (health, STATUSTEXT, MQTT) but does not stop the
service from protecting the payload, nor from releasing it to a deliberate pull.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from companion import vehicle
from companion.errors import ConfigError, LinkError
from companion.events import Event, EventLog
from companion.features import SPEED_PEAK_FACTOR  # the gate and the latch: one rule of hover
from companion.health import write_status
from companion.interaction import DetectionPath, Finding
from companion.link import (
    CommandOutcome,
    CommandResult,
    Link,
    LinkConfig,
    LinkNotice,
    StreamHealth,
    StreamRequest,
    msg_id_of,
)
from companion.lstm import Runtime
from companion.messages import (
    MAV_CMD_DO_GRIPPER,
    MAV_CMD_DO_REPOSITION,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_DO_SET_SERVO,
    MAV_SEVERITY_CRITICAL,
    MAV_SEVERITY_ERROR,
    MAV_SEVERITY_INFO,
    MAV_SEVERITY_NOTICE,
    MAV_SEVERITY_WARNING,
    MSG_ID_ATTITUDE,
    MSG_ID_HEARTBEAT,
    MSG_ID_HIGHRES_IMU,
    MSG_ID_LOCAL_POSITION_NED,
    MSG_ID_POSITION_TARGET_LOCAL_NED,
    MSG_ID_SERVO_OUTPUT_RAW,
    STATUSTEXT_MAX,
    Attitude,
    Heartbeat,
    LocalPositionNed,
    Received,
    SetPositionTargetLocalNed,
    StatusText,
)
from companion.model import Model
from companion.profile import Profile
from companion.sdnotify import Notifier

if TYPE_CHECKING:
    from companion.mqtt import MqttConfig, MqttPublisher

__all__ = ["STATES", "Service", "ServiceConfig"]

STATES = ("waiting_for_autopilot", "on_ground", "airborne", "hover_settling", "ready", "detected",
          "holding", "releasing", "released")
REQUIRED_STREAMS = {MSG_ID_ATTITUDE: "ATTITUDE", MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
                    MSG_ID_HIGHRES_IMU: "HIGHRES_IMU"}
MAV_FRAME_LOCAL_NED = 1
ONSET_LOOKBACK_S = 1.5
FIRST_HEALTH_S = 5.0  # telemetry unhealthy since start this long: said (the health event)
HEARTBEAT_STALE_S = 3.5  # three 1 Hz heartbeats missed: armed and mode are no longer known
_POSITION_ONLY = 0b0000_1101_1111_1000  # SET_POSITION_TARGET type_mask: use x, y, z (and yaw)
_SEVERITIES = {"debug": MAV_SEVERITY_INFO, "info": MAV_SEVERITY_INFO, "notice": MAV_SEVERITY_NOTICE,
               "warning": MAV_SEVERITY_WARNING, "error": MAV_SEVERITY_ERROR,
               "critical": MAV_SEVERITY_CRITICAL}


SUPERVISOR_S = 0.05
"""The supervisor's period (:meth:`Service._supervise`)."""
SUPERVISOR_EARLY_S = 0.01
"""How much before due a tick may run after a pull (the pulls come every 50 ms or faster, at
no fixed phase to the ticks)."""
SUPERVISOR_LATE_S = 0.05
"""How long past due a supervisor tick waits for a pull to run after before its own timer wakes
the loop: while telemetry flows the service pulls at least every 50 ms anyway, and each
wake-up of its own costs this machine about 200 µs of CPU however little it does
(bench/wakeups.py)."""
NEED_FRACTION = 0.5
"""A required stream (ATTITUDE, LOCAL_POSITION_NED, HIGHRES_IMU) must arrive at least at this
fraction of the detector networks' step rate (the models' ``rate_hz``: 100 Hz for the shipped
ones), measured on the autopilot's clock, for the service to be ready: under it most of the
networks' steps would see no new sample of it, only the resampler's interpolation. It is what
the detector needs, not a fraction of what was asked: ArduCopter sends ATTITUDE at ~130 Hz when
250 Hz is asked, and is fine. Where a profile asks for less than twice that, the floor is
:data:`ASKED_FRACTION` of its ask."""
ASKED_FRACTION = 0.5
"""The floor's cap, as a fraction of the rate a profile asks for: a link losing 30 % of its
frames still carries a release (tests/test_faults.py)."""
READ_MARGIN_S = 0.002
"""Paced reads resume this long before the earliest the next pull's data can be read."""
_PACED_STATES = frozenset({"on_ground", "airborne", "hover_settling", "ready"})
"""The states in which reads are paced: waiting for a detection, with no command in flight."""


@dataclass(frozen=True, slots=True)
class ServiceConfig:
    """Everything ``companion run`` was told; checked by :meth:`Service.check`."""

    connection: str
    airframe: Profile
    base: Profile
    models: tuple[Model, ...]
    events_dir: Path
    vehicle: str = ""
    mqtt: MqttConfig | None = None
    dry_run: bool = False
    require_enable: bool = False
    system_id: int = 1
    target_system: int | None = None
    status_file: Path | None = None
    stale_s: float = 0.5  # a required stream older than this fails the gate
    release_attempts: int = 3
    release_deadline_s: float = 3.0  # after the detection: no release is sent or awaited later
    # a release answered IN_PROGRESS whose final ACK has not come this long after it was sent is
    # sent again (the final ACK may be the frame a lossy link dropped; opening twice is harmless)
    release_progress_s: float = 1.5
    statustext: bool = True
    link: LinkConfig | None = None  # overrides the link settings built from the profile
    signing_key: bytes | None = field(default=None, repr=False)  # MAVLink 2 signing
    echo: str = ""  # "text" or "json": print every event on stdout as well (the terminal, journald)
    echo_kinds: frozenset[str] | None = None  # only these kinds (default: all)
    # between pulls, leave the socket unread until the datagram that can complete the next one
    # (DetectionPath.not_due_before); False: read every datagram as it comes
    pace_reads: bool = True
    # what runs the detector networks: "auto" (onnxruntime for chunks of 3+ steps where it is
    # installed, numpy below) or "numpy" (every chunk; 30-40 MB less resident memory)
    network: Runtime = "auto"

    @property
    def stream_need_hz(self) -> float:
        """What the detector needs of each required stream: :data:`NEED_FRACTION` of the
        fastest model's step rate."""
        return NEED_FRACTION * max((m.card.rate_hz for m in self.models), default=0.0)

    def link_config(self) -> LinkConfig:
        if self.link is not None:
            return self.link
        s = self.airframe.streams
        need = self.stream_need_hz

        def floor(asked: float) -> float | None:
            return min(need, ASKED_FRACTION * asked) if need > 0 else None

        streams = tuple(r for r in (
            StreamRequest(MSG_ID_ATTITUDE, "ATTITUDE", s.attitude_hz, min_hz=floor(s.attitude_hz)),
            StreamRequest(MSG_ID_LOCAL_POSITION_NED, "LOCAL_POSITION_NED", s.local_position_ned_hz,
                          min_hz=floor(s.local_position_ned_hz)),
            StreamRequest(MSG_ID_HIGHRES_IMU, "HIGHRES_IMU", s.highres_imu_hz,
                          min_hz=floor(s.highres_imu_hz)),
            StreamRequest(MSG_ID_SERVO_OUTPUT_RAW, "SERVO_OUTPUT_RAW", s.servo_output_raw_hz, required=False),
            StreamRequest(MSG_ID_POSITION_TARGET_LOCAL_NED, "POSITION_TARGET_LOCAL_NED",
                          s.position_target_local_ned_hz, required=False),
        ) if r.rate_hz > 0)
        return LinkConfig(self.connection, system_id=self.system_id, target_system=self.target_system,
                          streams=streams, signing_key=self.signing_key)


@dataclass
class VehicleState:
    """The latest of what the autopilot says, with monotonic arrival times."""

    heartbeat: Heartbeat | None = None
    flavour: vehicle.Flavour | None = None
    position: LocalPositionNed | None = None
    attitude: Attitude | None = None
    last: dict[int, float] = field(default_factory=dict)  # msg id → monotonic arrival
    settled_since_us: float | None = None  # autopilot time since which tilt, height and arming held
    speeds: deque[tuple[float, float]] = field(default_factory=deque)  # (t_us, m/s) over the settle time
    history: deque[tuple[float, bool, LocalPositionNed]] = field(default_factory=lambda: deque(maxlen=2000))

    @property
    def armed(self) -> bool:
        return self.heartbeat is not None and vehicle.is_armed(self.heartbeat)

    @property
    def mode(self) -> str:
        if self.heartbeat is None or self.flavour is None:
            return "UNKNOWN"
        return vehicle.mode_name(self.flavour, self.heartbeat.custom_mode)

    @property
    def height_m(self) -> float:
        return -self.position.z if self.position is not None else math.nan


@dataclass
class _Ticks:
    """The supervisor's clock and what it remembers from tick to tick (loop seconds)."""

    start: float = 0.0
    due: float = math.inf  # the next tick
    timer: asyncio.TimerHandle | None = None  # wakes the supervisor task if no read does
    woken: asyncio.Future[None] | None = None  # what the supervisor task awaits
    watchdog: float | None = None  # systemd's watchdog interval, s
    last_dog: float = 0.0
    last_status: float = 0.0
    healthy_before: bool | None = None
    ticks: int = 0  # ticks so far
    own_wakeups: int = 0  # of them, the ones its timer woke the loop for

    def wake(self) -> None:
        if self.woken is not None and not self.woken.done():
            self.woken.set_result(None)


class Service:
    """One vehicle's handover service (see the module docstring)."""

    def __init__(self, config: ServiceConfig, *, link: Link | None = None,
                 notifier: Notifier | None = None) -> None:
        self.config = config
        self.name = config.vehicle or config.airframe.name
        self.check()
        self.path = DetectionPath(config.airframe, config.base, config.models, network=config.network)
        self.log = EventLog(config.events_dir, vehicle=self.name)
        self.link = link or Link(config.link_config())
        self.notifier = notifier or Notifier()
        self.mqtt: MqttPublisher | None = None
        if config.mqtt is not None:
            from companion.mqtt import MqttPublisher

            self.mqtt = MqttPublisher(config.mqtt)
        self.state = "waiting_for_autopilot"
        self.enabled = not config.require_enable
        self.vehicle = VehicleState()
        self.findings: list[Finding] = []
        self.history: list[str] = [self.state]
        self._events: asyncio.Queue[Event] = asyncio.Queue(10000)
        self.events_dropped = 0
        self._handover: asyncio.Queue[Finding] = asyncio.Queue(1)
        self._regrab = asyncio.Event()
        self._found_mono = math.nan
        self._reboots = 0
        self._commanded_moves = 0
        self.handovers = 0  # completed: released and control given back
        self._hold_mode: str | None = None
        self._log_lock = threading.Lock()  # the events thread and the shutdown path both write
        self.started = asyncio.Event()
        self.flavour_mismatch: str | None = None
        self.last_outcomes: list[tuple[str, CommandOutcome]] = []
        self._tick = _Ticks()  # the supervisor's

    def check(self) -> None:
        """:class:`ConfigError` for a configuration that cannot work, before anything starts."""
        c, air = self.config, self.config.airframe
        if c.require_enable and (c.mqtt is None or not c.mqtt.commands):
            raise ConfigError("--require-enable needs a way to enable: --mqtt with the command topic "
                              "(the enable/disable commands arrive there)")
        if air.release.method == "dynamixel":
            raise ConfigError(f"{air.path}: release.method dynamixel: a Dynamixel servo on the companion's "
                              "own port is not supported by this version; use gripper or servo")
        if air.hold.method == "offboard":
            raise ConfigError(f"{air.path}: hold.method offboard: PX4 OFFBOARD needs a continuous setpoint "
                              "stream, not supported by this version; use loiter or reposition")
        if not c.models:
            raise ConfigError("no --model given: expected at least one detector model folder")

    # -- running ----------------------------------------------------------------------------

    async def run(self) -> None:
        """Run until cancelled (SIGINT/SIGTERM in ``companion run``)."""
        prev = self.log.previous
        previous_run = None if prev is None else {
            "clean": prev.get("kind") == "stopped", "last_seq": prev.get("seq"),
            "last_kind": prev.get("kind"), "last_state": self.log.previous_state}
        crashed = previous_run is not None and not previous_run["clean"]
        self.emit("started", {"vehicle": self.name, "airframe": self.config.airframe.name,
                              "connection": self.config.connection,
                              "models": [m.card.isp for m in self.config.models],
                              "network": self.path.runtimes,
                              "dry_run": self.config.dry_run, "enabled": self.enabled,
                              "pid": os.getpid(), "previous_run": previous_run},
                  severity="warning" if crashed else "notice",
                  text=(f"restarted after a crash in {self.log.previous_state}: check the payload"
                        if crashed else None))
        self.link.listen(self._messages)
        try:
            async with self.link, asyncio.TaskGroup() as tg:
                tg.create_task(self._events_task(), name="events")
                tg.create_task(self._pipeline_task(), name="pipeline")
                tg.create_task(self._supervisor_task(), name="supervisor")
                tg.create_task(self._actions_task(), name="actions")
                tg.create_task(self._notices_task(), name="link notices")
                if self.mqtt is not None:
                    tg.create_task(self.mqtt.run(), name="mqtt")
                    tg.create_task(self._commands_task(), name="mqtt commands")
                self.notifier.ready(f"state {self.state}")
                self.started.set()
        finally:
            self.notifier.stopping()
            self._drain_events_sync()
            self._write(Event("stopped", {"state": self.state}, severity="notice"))
            with self._log_lock:
                self.log.close()

    # -- events -----------------------------------------------------------------------------

    def emit(self, kind: str, detail: dict[str, Any], *, severity: str = "info",
             time_boot_ms: int | None = None, text: str | None = None) -> None:
        """Queue an event for the log, MQTT and (with ``text``) the ground station."""
        if text is not None:
            detail = {**detail, "text": text}
        try:
            self._events.put_nowait(Event(kind, detail, time_boot_ms, severity))
        except asyncio.QueueFull:
            self.events_dropped += 1

    async def _events_task(self) -> None:
        while True:
            ev = await self._events.get()
            record = await asyncio.to_thread(self._write, ev)
            if self.config.echo and (self.config.echo_kinds is None or ev.kind in self.config.echo_kinds):
                print(_echo(record, ev, self.config.echo), flush=True)
            if self.mqtt is not None:
                self.mqtt.publish_event(record)
            text = ev.detail.get("text")
            if self.config.statustext and isinstance(text, str):
                await self.link.send(StatusText(_SEVERITIES.get(ev.severity, MAV_SEVERITY_INFO),
                                                ("HC " + text)[:STATUSTEXT_MAX]))

    def _write(self, ev: Event) -> dict[str, Any]:
        with self._log_lock:
            return self.log.write(ev)

    def _drain_events_sync(self) -> None:
        while not self._events.empty():
            self._write(self._events.get_nowait())

    # -- state ------------------------------------------------------------------------------

    def _set_state(self, state: str, why: str, **detail: Any) -> None:
        if state == self.state:
            return
        before, self.state = self.state, state
        self.history.append(state)
        self.emit("state", {"from": before, "to": state, "why": why, **detail},
                  severity="notice", time_boot_ms=self._now_boot_ms(), text=f"{state}: {why}"[:45])
        if self.mqtt is not None:
            self.mqtt.publish_state(self._state_record())

    def _state_record(self) -> dict[str, Any]:
        v = self.vehicle
        return {"state": self.state, "enabled": self.enabled, "armed": v.armed, "mode": v.mode,
                "flavour": v.flavour, "height_m": _round(v.height_m), "link": self.link.connected}

    def _now_boot_ms(self) -> int | None:
        p = self.vehicle.position
        return p.time_boot_ms if p is not None else None

    # -- pipeline ---------------------------------------------------------------------------

    async def _pipeline_task(self) -> None:
        """The detection path runs in the link's read callback (:meth:`_messages`): a
        datagram's telemetry is turned into findings, and a detection queued for the actions
        task, before the event loop does anything else. This task ends the service when the
        link fails (the callback's exceptions included)."""
        early = self.link.pending_messages()  # any that came before the listener was set
        if early:
            self._messages(early)
        await self.link.join()
        raise LinkError("the MAVLink link stopped")

    def _messages(self, batch: list[tuple[float, Received]]) -> None:
        path = self.path
        pace = self.config.pace_reads
        for mono, rx in batch:
            arrived = mono if pace else None  # the arrival times serve paced reads only
            self._observe(mono, rx)
            path.push(rx, arrived)
        if path.pull_due():
            found = False
            for f in path.pull():
                self._found(f)
                found = True
            # the supervisor's tick, if due, right after a pull: the next datagram that can
            # complete a detection is a detector step away (in an earlier wake-up the tick
            # could delay it); not after a detection (its actions go first)
            tick = self._tick
            if tick.timer is not None and not found:
                now = asyncio.get_running_loop().time()
                if now >= tick.due - SUPERVISOR_EARLY_S:
                    self._supervise(now)
        if self.config.pace_reads and self.state in _PACED_STATES:
            # nothing can complete the next pull before this: let the socket fill until
            # just before it (one wake-up per pull, not one per datagram)
            at = path.not_due_before()
            if at is not None:
                self.link.defer_reads(at - READ_MARGIN_S)

    def _observe(self, mono: float, rx: Any) -> None:
        m, v = rx.message, self.vehicle
        if isinstance(m, Heartbeat):
            self._heartbeat(m)
        elif isinstance(m, LocalPositionNed):
            v.position = m
            self._settle(m)
        elif isinstance(m, Attitude):
            v.attitude = m
        msg_id = msg_id_of(m)
        if msg_id is not None:
            v.last[msg_id] = mono

    def _heartbeat(self, hb: Heartbeat) -> None:
        v = self.vehicle
        flavour = vehicle.flavour_of(hb.autopilot)
        if v.flavour is None and flavour is not None:
            v.flavour = flavour
            pinned = self.config.airframe.autopilot
            if pinned != "auto" and pinned != flavour:
                self.flavour_mismatch = f"the profile pins {pinned}, the autopilot says {flavour}"
                self.emit("error", {"what": "autopilot flavour mismatch", "profile": pinned,
                                    "heartbeat": flavour}, severity="error",
                          text=f"profile is {pinned}, autopilot {flavour}")
            else:
                self.emit("autopilot", {"flavour": flavour, "mav_type": hb.type,
                                        "mode": vehicle.mode_name(flavour, hb.custom_mode)})
        before = v.heartbeat
        v.heartbeat = hb
        if before is not None and v.flavour is not None and before.custom_mode != hb.custom_mode:
            self.emit("mode", {"from": vehicle.mode_name(v.flavour, before.custom_mode), "to": v.mode})
        if before is not None and vehicle.is_armed(before) != vehicle.is_armed(hb):
            self.emit("armed" if vehicle.is_armed(hb) else "disarmed", {}, severity="notice")

    def _settle(self, p: LocalPositionNed) -> None:
        v, s = self.vehicle, self.config.airframe.safety
        att = v.attitude
        speed = math.sqrt(p.vx ** 2 + p.vy ** 2 + p.vz ** 2)
        tilt = _tilt_deg(att) if att is not None else math.inf
        ok = tilt <= s.max_tilt_deg and -p.z >= s.min_height_m and v.armed
        t_us = p.time_boot_ms * 1000.0
        back = bool(v.history) and t_us < v.history[-1][0]  # the clock went back: a reboot
        if ok:
            if v.settled_since_us is None or back:
                v.settled_since_us = t_us
        else:
            v.settled_since_us = None
        w = v.speeds
        if back:
            w.clear()
        w.append((t_us, speed))
        while w[0][0] < t_us - s.hover_settle_s * 1e6:
            w.popleft()
        calm = sum(x for _, x in w) / len(w) <= s.max_speed_m_s and \
            max(x for _, x in w) <= SPEED_PEAK_FACTOR * s.max_speed_m_s
        settled = calm and v.settled_since_us is not None and \
            t_us - v.settled_since_us >= s.hover_settle_s * 1e6
        v.history.append((t_us, settled, p))

    def _hovering_at(self, t_us: float) -> tuple[bool, LocalPositionNed | None]:
        """Whether the vehicle was hovering (settled for the profile's settle time) within
        :data:`ONSET_LOOKBACK_S` before autopilot time ``t_us``, and the position of the last
        such sample: where the interaction began. The onset of a detection lags the first touch
        (P rises while the pull is under way, when the vehicle may already be moving)."""
        latest: LocalPositionNed | None = None
        for t, settled, p in reversed(self.vehicle.history):
            if t > t_us:
                continue
            if latest is None:
                latest = p
            if t < t_us - ONSET_LOOKBACK_S * 1e6:
                break
            if settled:
                return True, p
        return False, latest

    def _found(self, f: Finding) -> None:
        self.findings.append(f)
        detail = {"isp": f.isp, "p": round(f.p, 4), "onset_ms": int(f.onset_us // 1000),
                  "state": self.state}
        if self.state != "ready":
            self.emit("detection", {**detail, "acted": False, "why": f"state is {self.state}"},
                      time_boot_ms=f.time_boot_ms)
            return
        try:
            self._handover.put_nowait(f)
        except asyncio.QueueFull:
            self.emit("detection", {**detail, "acted": False, "why": "a handover is in progress"},
                      time_boot_ms=f.time_boot_ms)
            return
        self._found_mono = asyncio.get_running_loop().time()
        self._set_state("detected", f"{f.isp} p={f.p:.2f}")
        self.emit("detection", {**detail, "acted": True}, time_boot_ms=f.time_boot_ms,
                  severity="notice", text=f"{f.isp.upper()} detected p={f.p:.2f}")

    # -- the gate ---------------------------------------------------------------------------

    def gate(self, f: Finding | None = None) -> list[str]:
        """The failed checks (empty: a release may go ahead)."""
        c, s, v = self.config, self.config.airframe.safety, self.vehicle
        failed = []
        now = asyncio.get_running_loop().time()
        if not self.link.connected:
            failed.append("link down")
        if self.flavour_mismatch:
            failed.append(f"autopilot flavour mismatch ({self.flavour_mismatch})")
        if not v.armed:
            failed.append("not armed")
        if v.mode not in s.allowed_modes:
            failed.append(f"mode {v.mode} not allowed (allowed: {', '.join(s.allowed_modes)})")
        if not v.height_m >= s.min_height_m:
            failed.append(f"height {_round(v.height_m)} m below {s.min_height_m:g} m")
        for msg_id, name in REQUIRED_STREAMS.items():
            t = v.last.get(msg_id)
            if t is None or now - t > c.stale_s:
                failed.append(f"{name} stale")
        if not self._heartbeat_fresh(now):
            failed.append("HEARTBEAT stale (armed and mode unknown)")
        failed += self._telemetry_slow()
        if f is not None:
            hovering, _ = self._hovering_at(f.onset_us)
            if not hovering:
                failed.append("not hovering when the interaction began")
        if not self.enabled:
            failed.append("detection disabled")
        return failed

    def _telemetry_slow(self) -> list[str]:
        """Each required stream under what the detector needs (:data:`NEED_FRACTION`; a lost
        request or ACK, or an autopilot port that cannot send that much), measured on the
        autopilot's clock, with hysteresis (:data:`~companion.link.RECOVER_FACTOR`). With
        :meth:`_telemetry_stale`: why the telemetry cannot carry a release now."""
        return [f"{h.request.name} at {h.rate_hz:.0f} Hz, under the {h.request.floor_hz:g} Hz needed "
                f"({h.request.rate_hz:g} asked)" for h in self.link.slow_streams()]

    def _telemetry_stale(self) -> list[str]:
        """The link down, the HEARTBEAT stale, a required stream silent for a second: what the
        vehicle's state is then not known from."""
        now = asyncio.get_running_loop().time()
        if not self.link.connected:
            return ["link down"]
        out = [] if self._heartbeat_fresh(now) else ["HEARTBEAT stale"]
        silent = max(self.config.stale_s, 1.0)
        return out + [f"{name} stale" for i, name in REQUIRED_STREAMS.items()
                      if (t := self.vehicle.last.get(i)) is None or now - t > silent]

    def _heartbeat_fresh(self, now: float) -> bool:
        # the other streams may go on while the HEARTBEAT stops (a router's filter, a stream
        # set to 0): the mode and the armed state it said would then be stale without notice
        t = self.vehicle.last.get(MSG_ID_HEARTBEAT)
        return t is not None and now - t <= HEARTBEAT_STALE_S

    # -- supervisor -------------------------------------------------------------------------

    async def _supervisor_task(self) -> None:
        """Tick :meth:`_supervise` every :data:`SUPERVISOR_S`: right after the first pull once a
        tick is due (:meth:`_messages`), or here, woken by a timer, where no pull came within
        :data:`SUPERVISOR_LATE_S` of it (no telemetry, a lost link). A tick's exception ends
        the service either way (from the read callback it fails the link)."""
        loop = asyncio.get_running_loop()
        tick = self._tick
        tick.start = loop.time()
        tick.watchdog = self.notifier.watchdog_interval_s
        self._supervise(tick.start)
        assert tick.timer is not None
        try:
            while True:
                tick.woken = loop.create_future()
                await tick.woken
                tick.own_wakeups += 1
                self._supervise(loop.time())
        finally:
            tick.timer.cancel()
            tick.timer = None  # and no more ticks from the read callback

    def _supervise(self, now: float) -> None:
        """One tick of the supervisor: the state machine's timed transitions, the health event,
        the systemd watchdog and the status file; then the next tick is due in
        :data:`SUPERVISOR_S`, its timer :data:`SUPERVISOR_LATE_S` later."""
        tick = self._tick
        loop = asyncio.get_running_loop()
        tick.due = now + SUPERVISOR_S
        if tick.timer is not None:
            tick.timer.cancel()
        tick.timer = loop.call_at(tick.due + SUPERVISOR_LATE_S, tick.wake)
        tick.ticks += 1
        stale, slow = self._telemetry_stale(), self._telemetry_slow()
        self._advance(stale, slow)
        problems = stale + slow
        healthy = not problems
        # unhealthy at start is said only when it lasts: the streams start slow, at the
        # autopilot's default rates, until the requests for them are answered
        if healthy != tick.healthy_before and (
                tick.healthy_before is not None or healthy or now - tick.start >= FIRST_HEALTH_S):
            self.emit("health", {"telemetry": "healthy" if healthy else "unhealthy",
                                 "release": "enabled" if healthy else "disabled",
                                 "problems": problems, **self._stream_report()},
                      severity="notice" if healthy else "warning",
                      text="telemetry healthy" if healthy else
                      f"telemetry: {', '.join(problems)}: no release")
            tick.healthy_before = healthy
        if tick.watchdog is not None and now - tick.last_dog >= tick.watchdog / 2:
            self.notifier.watchdog()
            tick.last_dog = now
        if now - tick.last_status >= 1.0:
            tick.last_status = now
            self._publish_status(healthy)

    def _advance(self, stale: list[str], slow: list[str]) -> None:
        """The state machine's transitions that time and telemetry make (not the handover);
        ``stale`` and ``slow``: what :meth:`_telemetry_stale` and :meth:`_telemetry_slow` say now."""
        v, s = self.vehicle, self.config.airframe.safety
        if self.state in ("detected", "holding", "releasing"):
            return  # the actions task owns these
        if not self.link.connected or v.heartbeat is None:
            if self.state != "released":
                self._set_state("waiting_for_autopilot", "no autopilot" if v.heartbeat is None
                                else "link lost")
            return
        if self.state == "released":
            return  # until an enable command brings a new payload
        reboots = self.path.pipeline.aligner.stats.reboots
        if reboots != self._reboots:
            self._reboots = reboots
            v.history.clear()
            v.speeds.clear()
            v.settled_since_us = None
            self.emit("autopilot", {"what": "reboot", "reboots": reboots}, severity="warning",
                      text="autopilot rebooted")
            if self.state == "ready":
                self._set_state("hover_settling", "autopilot rebooted")
        if stale:
            if self.state == "ready":
                self._set_state("hover_settling", "telemetry: " + ", ".join(stale))
            elif self.state == "waiting_for_autopilot" and not v.armed:
                # the HEARTBEAT says disarmed, whatever else is missing (a rebooted ArduCopter
                # streams no position until its EKF has an origin, ~40 s)
                self._set_state("on_ground", "disarmed")
            return
        if self.state == "ready" and slow:
            self._set_state("hover_settling", "telemetry: " + ", ".join(slow))
        if self.state == "ready" and not self.path.hovering:
            moves = self.path.pipeline.commanded_moves
            self._set_state("hover_settling", "the autopilot's target moved: a commanded move"
                            if moves != self._commanded_moves else "hover references lost")
        self._commanded_moves = self.path.pipeline.commanded_moves
        airborne = v.armed and v.height_m >= s.min_height_m
        if not airborne:
            self._set_state("on_ground", "disarmed" if not v.armed else
                            f"below {s.min_height_m:g} m")
            return
        if self.state in ("waiting_for_autopilot", "on_ground"):
            self._set_state("airborne", f"armed, {v.height_m:.2f} m")
        settled = bool(v.history) and v.history[-1][1]
        if self.state == "airborne":
            self._set_state("hover_settling", "airborne")
        if self.state == "hover_settling" and settled and self.path.hovering and not slow:
            self._set_state("ready", "hovering, payload held" + ("" if self.enabled else
                                                                 ", detection disabled"))

    def _stream_report(self) -> dict[str, Any]:
        now = asyncio.get_running_loop().time()
        def age(h: StreamHealth) -> float | None:
            return None if h.last_mono is None else round(now - h.last_mono, 3)

        hb = self.vehicle.last.get(MSG_ID_HEARTBEAT)
        return {"streams": {h.request.name: {"rate_hz": round(h.rate_hz, 1), "asked_hz": h.request.rate_hz,
                                              "needed_hz": round(h.request.floor_hz, 1)
                                              if h.request.required else None,
                                              "age_s": age(h), "missing": h.missing}
                            for h in self.link.streams.values()},
                "heartbeat_age_s": None if hb is None else round(now - hb, 3)}

    def _publish_status(self, healthy: bool) -> None:
        reasons = ([] if healthy else ["telemetry: " + ", ".join(self.gate()[:3])]) + (
            [] if self.log.healthy else [f"event log: {self.log.last_error}"])
        status = {**self._state_record(), "healthy": healthy and self.log.healthy,
                  "reason": "; ".join(reasons) or None,
                  "telemetry_healthy": healthy, "event_log_healthy": self.log.healthy,
                  "event_log_error": self.log.last_error, "events_dropped": self.events_dropped,
                  "link_dropped": self.link.dropped, "ignored_senders": self.link.ignored,
                  "queues": {"events": self._events.qsize(), "link": self.link.queued,
                             "notices": self.link.notices.qsize()},
                  "link_degraded": self.link.degraded,
                  "p": {k: _round(p) for k, p in self.path.last_p.items()},
                  "detections": len(self.findings), **self._stream_report()}
        if self.mqtt is not None:
            self.mqtt.publish_health(status)
        if self.config.status_file is not None:
            with contextlib.suppress(OSError):
                write_status(self.config.status_file, status)

    # -- notices and commands -----------------------------------------------------------------

    async def _notices_task(self) -> None:
        while True:
            n: LinkNotice = await self.link.notices.get()
            severity = {"lost": "warning", "stream_missing": "warning", "transport_closed": "warning",
                        "degraded": "warning", "other_sender": "notice", "stream_unavailable": "notice",
                        "clean": "notice"}.get(n.kind, "info")
            text = {"lost": "link lost", "restored": "link restored",
                    "stream_missing": f"stream {n.detail.get('stream')} missing",
                    "degraded": f"link degraded: {n.detail.get('lost_pct')}% lost, "
                                f"{n.detail.get('garbled_pct')}% garbled" + (
                                    f", {n.detail['kernel_dropped']} dropped here (read too slowly)"
                                    if n.detail.get("kernel_dropped") else ""),
                    "clean": "link clean again"}.get(n.kind)
            self.emit("link", {"notice": n.kind, **n.detail}, severity=severity, text=text)

    async def _commands_task(self) -> None:
        assert self.mqtt is not None
        while True:
            word = await self.mqtt.commands.get()
            self.set_enabled(word == "enable", "mqtt")

    def set_enabled(self, enabled: bool, source: str) -> None:
        """Enable or disable detection; enabling after a release re-grabs a new payload."""
        self.emit("command", {"command": "enable" if enabled else "disable", "source": source},
                  severity="notice", text="detection " + ("enabled" if enabled else "disabled"))
        self.enabled = enabled
        if enabled and self.state == "released":
            self._regrab.set()
        if self.mqtt is not None:
            self.mqtt.publish_state(self._state_record())

    # -- the handover ---------------------------------------------------------------------------

    async def _actions_task(self) -> None:
        while True:
            finding = await self._handover.get()
            try:
                await self._handover_one(finding)
            finally:
                if self.state in ("detected", "holding", "releasing"):
                    self._set_state("hover_settling", "handover ended")

    async def _command(self, what: str, command: int, params: Sequence[float],
                       within_s: float | None = None, *,
                       in_progress_s: float | None = None) -> CommandOutcome:
        if self.config.dry_run:
            self.emit("command", {"what": what, "command": command, "params": list(params),
                                  "dry_run": True}, text=f"dry run: would {what}")
            return CommandOutcome(command, CommandResult.ACCEPTED, 0, 0.0)
        self.emit("command", {"what": what, "command": command, "params": _json_params(params)})
        out = await self.link.command(command, params, within_s=within_s, in_progress_s=in_progress_s)
        self.last_outcomes.append((what, out))
        self.emit("ack", {"what": what, **out.describe()},
                  severity="info" if out.ok else "error",
                  text=f"{what}: {out.result.value}" if not out.ok or what.startswith("release") else None)
        return out

    async def _handover_one(self, f: Finding) -> None:
        failed = self.gate(f)
        if failed:
            self.emit("gate", {"passed": False, "failed": failed, "isp": f.isp},
                      severity="warning", time_boot_ms=f.time_boot_ms,
                      text=("no release: " + failed[0])[:45])
            self._set_state("ready" if self.enabled else "hover_settling", "gate refused")
            return
        self.emit("gate", {"passed": True, "isp": f.isp}, time_boot_ms=f.time_boot_ms)
        v = self.vehicle
        mode_before = v.mode
        _, at = self._hovering_at(f.onset_us)
        self._set_state("holding", f"at the onset position {_xyz(at)}")
        if not (await self._hold(at)).ok:
            self.emit("error", {"what": "hold not acknowledged: release aborted, payload still held"},
                      severity="critical", text="hold failed: no release")
            return
        held_at = asyncio.get_running_loop().time()
        self._set_state("releasing", self.config.airframe.release.method)
        released = None
        loop = asyncio.get_running_loop()
        unknown = False
        for attempt in range(1, self.config.release_attempts + 1):
            left = self.config.release_deadline_s - (loop.time() - self._found_mono)
            if left <= 0:
                break
            out = await self._release(open_=True, within_s=left)
            if out.ok:
                released = out
                break
            moving = out.result is CommandResult.IN_PROGRESS or (
                unknown and out.result is CommandResult.TEMPORARILY_REJECTED)  # PX4: "busy moving"
            if moving:
                # the gripper is moving, or its final ACK was lost: ask again (idempotent)
                unknown = True
                self.emit("command", {"what": "release in progress, not yet confirmed: asking again",
                                      "attempt": attempt, **out.describe()}, severity="warning")
                if out.result is CommandResult.TEMPORARILY_REJECTED:
                    await asyncio.sleep(0.25)  # still moving: give it a moment before asking again
                continue
            unknown |= out.result is CommandResult.TIMED_OUT
            self.emit("error", {"what": "release failed", "attempt": attempt, **out.describe()},
                      severity="critical", text=f"RELEASE FAILED ({out.result.value}) try {attempt}")
        if released is None:
            if unknown:
                # the gripper may still be moving, or never heard us: say so, do not claim it holds
                self.emit("error", {"what": "release not confirmed by the deadline: the gripper's state "
                                            "is unknown", "deadline_s": self.config.release_deadline_s},
                          severity="critical", text="RELEASE UNCONFIRMED: check the payload")
            self._set_state("ready" if self.enabled else "hover_settling",
                            "release unconfirmed: gripper state unknown" if unknown
                            else "release failed: payload held")
            await self._restore(mode_before, held_at)
            return
        self._set_state("released", f"{self.config.airframe.release.method} acknowledged")
        latency = asyncio.get_running_loop().time() - self._found_mono
        self.emit("released", {"isp": f.isp, "detection_to_ack_ms": round(latency * 1e3, 1),
                               "onset_ms": int(f.onset_us // 1000)},
                  time_boot_ms=self._now_boot_ms(), severity="notice", text="payload released")
        await asyncio.sleep(self.config.airframe.hold.time_s)
        await self._restore(mode_before, held_at)
        self.handovers += 1
        await self._regrab.wait()
        self._regrab.clear()
        out = await self._release(open_=False)
        self.path.relatch()
        self._set_state("hover_settling", "re-grabbed a payload" if out.ok else
                        f"re-grab {out.result.value}")

    async def _hold(self, at: LocalPositionNed | None) -> CommandOutcome:
        air, flavour = self.config.airframe, self.vehicle.flavour or "px4"
        method = air.hold.method
        if method == "reposition" and flavour == "px4":
            self._hold_mode = "AUTO.LOITER"  # PX4 switches to it for a reposition
            nan = math.nan
            return await self._command("hold (DO_REPOSITION)", MAV_CMD_DO_REPOSITION,
                                       (-1.0, 1.0, 0.0, nan, nan, nan, nan))
        mode = _hold_mode(flavour, method)
        self._hold_mode = mode
        if self.vehicle.mode == mode and method != "guided":
            self.emit("command", {"what": f"hold: already in {mode}"})
            return CommandOutcome(MAV_CMD_DO_SET_MODE, CommandResult.ACCEPTED, 0, 0.0)
        out = await self._command(f"hold (mode {mode})", MAV_CMD_DO_SET_MODE,
                                  vehicle.set_mode_params(flavour, mode))
        if out.ok and method == "guided" and at is not None and not self.config.dry_run:
            tgt = self.link.target or (1, 1)
            await self.link.send(SetPositionTargetLocalNed(
                at.time_boot_ms, tgt[0], tgt[1], MAV_FRAME_LOCAL_NED, _POSITION_ONLY, at.x, at.y, at.z))
            self.emit("command", {"what": "position target", "x": _round(at.x), "y": _round(at.y),
                                  "z": _round(at.z)})
        return out

    async def _release(self, *, open_: bool, within_s: float | None = None) -> CommandOutcome:
        r = self.config.airframe.release
        word = "release" if open_ else "grab"
        if r.method == "gripper":
            return await self._command(f"{word} (DO_GRIPPER)", MAV_CMD_DO_GRIPPER,
                                       (float(r.gripper_instance), 0.0 if open_ else 1.0), within_s,
                                       in_progress_s=self.config.release_progress_s if open_ else None)
        pwm = r.pwm_open if open_ else r.pwm_closed
        return await self._command(f"{word} (DO_SET_SERVO {r.servo} {pwm})", MAV_CMD_DO_SET_SERVO,
                                   (float(r.servo), float(pwm)), within_s)

    async def _restore(self, mode_before: str, held_at: float) -> None:
        """Give the autopilot back the mode it had before the hold, unless someone (the pilot,
        the ground station, a failsafe) has changed the mode since: theirs wins.

        The mode is read from a HEARTBEAT that came after the hold was acknowledged (``held_at``,
        monotonic): an older one still shows the mode before the hold (a release that fails at
        once is over before the next 1 Hz HEARTBEAT). Without one in :data:`HEARTBEAT_STALE_S`
        the mode is unknown, and nothing is sent."""
        flavour = self.vehicle.flavour
        if flavour is None or mode_before.startswith("UNKNOWN"):
            return
        loop = asyncio.get_running_loop()
        while self.vehicle.last.get(MSG_ID_HEARTBEAT, -math.inf) <= held_at:
            if loop.time() > held_at + HEARTBEAT_STALE_S:
                self.emit("command", {"what": f"no HEARTBEAT since the hold, the mode is unknown: "
                                              f"{mode_before} not restored"}, severity="warning")
                return
            await asyncio.sleep(0.05)
        if self.vehicle.mode == mode_before:
            return
        if self._hold_mode is not None and self.vehicle.mode != self._hold_mode:
            self.emit("command", {"what": f"mode is {self.vehicle.mode}, changed by someone else during "
                                          f"the hold: {mode_before} not restored"}, severity="notice")
            return
        await self._command(f"give control back (mode {mode_before})", MAV_CMD_DO_SET_MODE,
                            vehicle.set_mode_params(flavour, mode_before))


def _echo(record: dict[str, Any], ev: Event, how: str) -> str:
    if how == "json":
        return json.dumps(record, default=str)
    d = dict(ev.detail)
    text = d.pop("text", None)
    t = "" if ev.time_boot_ms is None else f" t={ev.time_boot_ms / 1000:.3f}s"
    body = text if isinstance(text, str) else ", ".join(f"{k}={v}" for k, v in d.items())
    return f"[{ev.severity:>8}] {ev.kind:<10}{t} {body}"


def _hold_mode(flavour: vehicle.Flavour, method: str) -> str:
    if flavour == "px4":
        return "AUTO.LOITER"
    return {"guided": "GUIDED", "brake": "BRAKE"}.get(method, "LOITER")


def _tilt_deg(a: Attitude) -> float:
    c = math.cos(a.roll) * math.cos(a.pitch)
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _round(x: float, nd: int = 3) -> float | None:
    return round(x, nd) if isinstance(x, float | int) and math.isfinite(x) else None


def _xyz(p: LocalPositionNed | None) -> str:
    return "unknown" if p is None else f"({p.x:.2f}, {p.y:.2f}, {p.z:.2f})"


def _json_params(params: Sequence[float]) -> list[float | None]:
    return [float(x) if math.isfinite(x) else None for x in params]


async def run_until_signal(service: Service) -> int:
    """Run ``service`` until SIGINT or SIGTERM; 0 on a clean stop."""
    loop = asyncio.get_running_loop()
    task = asyncio.create_task(service.run(), name="service")
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, task.cancel)
    try:
        await task
    except asyncio.CancelledError:
        return 0
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    return 0
