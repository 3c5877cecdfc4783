"""The same command sequence, sent as the companion sends it, to any ArduPilot endpoint: what a
real ArduCopter (SITL) answers is the reference the fake autopilot (``companion sim serve``) is
checked against (``test_service_sitl.py::test_the_fake_autopilot_answers_as_arducopter_does``).

Written from the MAVLink command protocol (common.xml: COMMAND_LONG → COMMAND_ACK with result
and progress; SET_MESSAGE_INTERVAL's 0 = default and −1 = off; DO_SET_MODE's base mode flag
and custom mode), not from the fake. :func:`probe` connects as the service does (system 1,
component 191), sends each :data:`STEPS` command to the autopilot (1, 1), and records for
each: every COMMAND_ACK for it within :data:`WINDOW_S`
(result, progress), the STATUSTEXTs, and the mode the next HEARTBEAT reports; for the stream
steps, ATTITUDE's rate on the autopilot's clock over the 2 s after.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

from pymavlink import mavutil

WINDOW_S = 1.5
ATTITUDE = 30


@dataclass(frozen=True)
class Step:
    name: str
    command: int
    params: tuple[float, ...]
    target: tuple[int, int] = (1, 1)
    rate: bool = False  # measure ATTITUDE's rate after


STEPS: tuple[Step, ...] = (
    Step("SET_MESSAGE_INTERVAL ATTITUDE 100 Hz", 511, (ATTITUDE, 10_000), rate=True),
    Step("SET_MESSAGE_INTERVAL ATTITUDE off (-1)", 511, (ATTITUDE, -1), rate=True),
    Step("SET_MESSAGE_INTERVAL ATTITUDE default (0)", 511, (ATTITUDE, 0)),
    Step("SET_MESSAGE_INTERVAL ATTITUDE 100 Hz again", 511, (ATTITUDE, 10_000), rate=True),
    Step("SET_MESSAGE_INTERVAL an unknown message", 511, (12_345, 10_000)),
    Step("DO_SET_MODE BRAKE", 176, (1, 17, 0)),
    Step("DO_SET_MODE GUIDED", 176, (1, 4, 0)),
    Step("DO_SET_MODE no custom-mode flag", 176, (0, 4, 0)),
    Step("DO_SET_MODE an unknown mode (99)", 176, (1, 99, 0)),
    Step("DO_GRIPPER release", 211, (1, 0)),
    Step("DO_GRIPPER grab", 211, (1, 1)),
    Step("DO_GRIPPER an unknown action (5)", 211, (1, 5)),
    Step("DO_SET_SERVO 9 1500", 183, (9, 1500)),
    Step("COMMAND_LONG to another system (42)", 211, (1, 1), target=(42, 1)),
    Step("an unknown command (31999)", 31_999, ()),
)


@dataclass
class Answer:
    step: str
    results: list[tuple[int, int]] = field(default_factory=list)  # (result, progress) per ACK
    texts: list[str] = field(default_factory=list)
    mode: int | None = None
    attitude_hz: float | None = None


def probe(connection: str, timeout_s: float = 60.0, *, wait_for_attitude: bool = False) -> list[Answer]:
    """Send :data:`STEPS` on ``connection``; what came back for each. ``wait_for_attitude``: first
    wait for the autopilot's ATTITUDE stream (an endpoint that streams without being asked)."""
    deadline = time.monotonic() + timeout_s
    while True:  # a fake just started may not listen yet
        try:
            m = mavutil.mavlink_connection(connection, source_system=1, source_component=191,
                                           autoreconnect=False)
            break
        except ConnectionRefusedError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)
    try:
        while True:  # the autopilot's own HEARTBEAT (ArduPilot routes the GCS's too)
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if hb is not None and (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1):
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"{connection}: no autopilot HEARTBEAT in {timeout_s:g} s")
        # the fake sends only heartbeats while it simulates its scenario, which on a busy machine
        # outlasts the first step's window (CI measured ATTITUDE at 0 Hz there); ArduCopter streams
        # nothing on the companion's port until asked
        while wait_for_attitude and m.recv_match(type="ATTITUDE", blocking=True, timeout=1.0) is None:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{connection}: no ATTITUDE stream in {timeout_s:g} s")
        return [_step(m, s) for s in STEPS]
    finally:
        m.close()


def _heartbeat_now(m: Any) -> None:
    m.mav.heartbeat_send(18, 8, 0, 0, 4)  # MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID


def _step(m: Any, s: Step) -> Answer:
    a = Answer(s.name)
    p = [float(x) for x in s.params] + [0.0] * (7 - len(s.params))
    _heartbeat_now(m)
    m.mav.command_long_send(s.target[0], s.target[1], s.command, 0, *p)
    end = time.monotonic() + WINDOW_S
    acked_at: float | None = None
    while (left := end - time.monotonic()) > 0:
        msg = m.recv_match(blocking=True, timeout=min(left, 0.2))
        if msg is None or (msg.get_srcSystem(), msg.get_srcComponent()) != (1, 1):
            continue
        kind = msg.get_type()
        if kind == "COMMAND_ACK" and msg.command == s.command:
            a.results.append((int(msg.result), int(getattr(msg, "progress", 0) or 0)))
            acked_at = time.monotonic()
        elif kind == "STATUSTEXT":
            a.texts.append(str(msg.text))
        elif kind == "HEARTBEAT" and a.mode is None and acked_at is not None \
                and time.monotonic() > acked_at + 0.05:
            a.mode = int(msg.custom_mode)
    if s.rate:
        a.attitude_hz = _attitude_rate(m)
    return a


def _attitude_rate(m: Any, seconds: float = 2.0) -> float:
    """ATTITUDE messages per second of the autopilot's clock over the next ``seconds``."""
    stamps = []
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        msg = m.recv_match(type="ATTITUDE", blocking=True, timeout=min(left, 0.2))
        if msg is not None and msg.get_srcSystem() == 1:
            stamps.append(msg.time_boot_ms / 1e3)
    if len(stamps) < 3 or stamps[-1] <= stamps[0]:
        return 0.0 if len(stamps) < 2 else math.nan
    return (len(stamps) - 1) / (stamps[-1] - stamps[0])
