"""The fake autopilot: the simulator served live as a PX4 or ArduPilot autopilot.

:class:`FakeAutopilot` plays a simulated scenario (:func:`~companion.sim.scenarios.simulate`) in
real time over any :mod:`companion.transport` (``udpout:`` like PX4 SITL, ``tcpin:`` like
ArduPilot SITL), streams at the rates it is asked for, and answers commands as the autopilot
it pretends to be does. The service's end-to-end tests run it in their own event loop; users
without a drone run it with ``companion sim serve``.

**The telemetry is scripted.** The simulation is not re-run when the vehicle is told to hold,
to change mode or to fly to a target: the simulated position controller already holds its
reference, so a command changes what the fake *reports* (the heartbeat's mode, the position
target, the servo outputs, the gripper), not the motion.

Timeline. While the scenario is simulated (a fraction of a second, in a thread) only
heartbeats go out. Then, with ``takeoff_s`` > 0: ``ground_s`` on the ground, disarmed; armed; a
minimum-jerk climb of ``takeoff_s`` whose attitude and IMU are consistent with its motion
(specific force ``Rᵀ(a − g)``: z ≈ −9.81 minus the climb acceleration, FRD) and which ends at
the scenario's first true position and yaw; then the scenario. Without take-off the vehicle
is armed and the scenario starts at once (it begins hovering). At the end :meth:`run` returns,
or with ``loop`` the scenario is flown again with the next seed, after a ``transfer_s``
minimum-jerk move to its hover point.

Clocks. The boot clock (``time_boot_ms``, ``time_usec``) reads ``boot_ms`` when :meth:`run`
starts and runs at ``speed`` × real time; :meth:`reboot` sets it back to zero. Message stamps
are the simulated sample times on that clock; pacing uses ``time.monotonic()``.

Streams. ATTITUDE (30), LOCAL_POSITION_NED (32), HIGHRES_IMU (105), SERVO_OUTPUT_RAW (36) and
POSITION_TARGET_LOCAL_NED (85) start at the flavour's defaults (:data:`DEFAULT_RATES_HZ`:
low, as an autopilot's telemetry port; ArduPilot sends no HIGHRES_IMU until asked). After
MAV_CMD_SET_MESSAGE_INTERVAL they follow the request, capped at the rate the simulation
produced (the simulated stream is decimated; samples are never invented). HEARTBEAT: 1 Hz of
boot time, always, live (the simulated heartbeats are replaced, so mode changes show).

Commands (COMMAND_LONG to our system id or 0 and our component or 0; every COMMAND_ACK goes to
the sender's system and component). What each real autopilot does, from its source
(PX4 ``mavlink_receiver.cpp``, ``Commander::handle_command``, ``payload_deliverer.cpp``;
ArduPilot ``GCS_Common.cpp``, ``AP_ServoRelayEvents.cpp``, ``ArduCopter/GCS_Mavlink.cpp``):

===================== ======================================= =====================================
command               PX4                                     ArduPilot (Copter)
===================== ======================================= =====================================
not addressed to us   FAILED                                  no answer
SET_MESSAGE_INTERVAL  ACCEPTED; interval < 0 stops, 0 is the  ACCEPTED; −1 stops, 0 is the default
(511)                 default; HEARTBEAT or an unknown        (FAILED if the stream has none, e.g.
                      stream: FAILED                          HIGHRES_IMU); whole ms, 1 ms–60 s;
                                                              an unknown stream: FAILED
REQUEST_MESSAGE (512) ACCEPTED and the latest sample sent; FAILED when none was sent yet (assumed)
DO_SET_MODE (176)     custom: param2 main, param3 sub;        custom flag set: param2 the mode
                      unknown AUTO sub mode, or OFFBOARD      number; unknown number: FAILED;
                      without a setpoint in the last 1 s:     flag not set: UNSUPPORTED
                      TEMPORARILY_REJECTED; an unknown main
                      mode: ACCEPTED, nothing changes (sic)
DO_GRIPPER (211)      IN_PROGRESS, then ACCEPTED when the     ACCEPTED at once (param2 0 release,
                      gripper has moved (``gripper_s``); in    1 grab); other action: FAILED
                      the state already: ACCEPTED; the same
                      action again meanwhile:
                      TEMPORARILY_REJECTED; the other one:
                      CANCELLED for the first; bad action:
                      DENIED
DO_SET_SERVO (183)    UNSUPPORTED (PX4 uses DO_SET_ACTUATOR)  ACCEPTED, shown in SERVO_OUTPUT_RAW;
                                                              a motor channel or > 16: FAILED
DO_REPOSITION (192)   param2 = 1 (the change-mode flag, no    not in GUIDED and bit 0 not set, or
                      other): AUTO.LOITER, ACCEPTED;          lat/lon zero or not finite: DENIED;
                      otherwise UNSUPPORTED (lat/lon unused)  else GUIDED, ACCEPTED
anything else         UNSUPPORTED                             UNSUPPORTED
===================== ======================================= =====================================

Parameters: a handful (:func:`fake_params`: the position and yaw controller gains at the
flavour's defaults, the system id, the motor count and PWM range from the profile) answer
PARAM_REQUEST_LIST (every one, in index order), PARAM_REQUEST_READ (by index, or by name with
index -1) and PARAM_SET (the new value, index 65535, as both do); PX4's integers are sent
bytewise in the float, ArduPilot's cast to it (their own encodings). :attr:`FakeAutopilot.params`
holds them; ``drop_params`` leaves those indexes out of a list (re-requests by index still
answer).

SET_POSITION_TARGET_LOCAL_NED (no ACK) is recorded; in ArduPilot GUIDED or PX4 OFFBOARD its
position and velocity (MAV_FRAME_LOCAL_NED, fields not masked out) replace the simulated
POSITION_TARGET_LOCAL_NED until the mode changes. PX4 leaves OFFBOARD for AUTO.LOITER when
setpoints stop for 1 s (its offboard-loss failsafe, simplified). ``gripper_fails``: DO_GRIPPER
is answered FAILED (what both do when the gripper is not usable). :class:`CommandPolicy` per
command id overrides all this for fault tests: deny, fail, temporarily reject, in progress
for ever (IN_PROGRESS at once and every second, never a final answer), no answer at all, or
an answer only from the Nth retry (``confirmation`` ≥ N).

Faults (:mod:`companion.sim.faults`) apply to every outgoing frame, and optionally to what is
received; :meth:`FakeAutopilot.cut_link`, :meth:`~FakeAutopilot.reboot`,
:meth:`~FakeAutopilot.reset_rates`, :meth:`~FakeAutopilot.stop_stream` are the runtime controls.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import struct
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from companion.errors import ScenarioError, TransportClosed
from companion.frames import G_NED, GRAVITY, wrap_pi
from companion.link import Encoder, Parser
from companion.messages import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_CMD_DO_GRIPPER,
    MAV_CMD_DO_REPOSITION,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_DO_SET_SERVO,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_PARAM_TYPE_INT8,
    MAV_PARAM_TYPE_INT16,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_CANCELLED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_IN_PROGRESS,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    MAV_SEVERITY_INFO,
    MAV_STATE_ACTIVE,
    MAV_STATE_STANDBY,
    MSG_ID_ATTITUDE,
    MSG_ID_HEARTBEAT,
    MSG_ID_HIGHRES_IMU,
    MSG_ID_LOCAL_POSITION_NED,
    MSG_ID_POSITION_TARGET_LOCAL_NED,
    MSG_ID_SERVO_OUTPUT_RAW,
    Attitude,
    CommandAck,
    CommandLong,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    Message,
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    ParamValue,
    PositionTargetLocalNed,
    Received,
    ServoOutputRaw,
    SetPositionTargetLocalNed,
    StatusText,
)
from companion.profile import Profile
from companion.sim.dynamics import VehicleConfig
from companion.sim.faults import FaultInjector, Faults, FaultStats
from companion.sim.scenarios import INTERACTIONS, SimResult, check_options, simulate
from companion.sim.sensors import MAV_FRAME_LOCAL_NED, TARGET_TYPE_MASK, SensorConfig
from companion.transport import Transport
from companion.vehicle import ARDUPILOT_MODES, PX4_MODES, Flavour, custom_mode, mav_type_for_motors

__all__ = [
    "COMMAND_NAMES",
    "DEFAULT_RATES_HZ",
    "HOVER_MODES",
    "STREAM_IDS",
    "CommandPolicy",
    "FakeAutopilot",
    "Record",
    "Script",
    "ScriptEvent",
    "ServeConfig",
    "fake_params",
]

Answer = Literal["accept", "deny", "fail", "temporarily_rejected", "unsupported", "in_progress", "ignore"]
ANSWERS: tuple[Answer, ...] = ("accept", "deny", "fail", "temporarily_rejected", "unsupported",
                               "in_progress", "ignore")
_ANSWER_RESULT = {"deny": MAV_RESULT_DENIED, "fail": MAV_RESULT_FAILED,
                  "temporarily_rejected": MAV_RESULT_TEMPORARILY_REJECTED,
                  "unsupported": MAV_RESULT_UNSUPPORTED}
RESULT_NAMES = {MAV_RESULT_ACCEPTED: "ACCEPTED", MAV_RESULT_TEMPORARILY_REJECTED: "TEMPORARILY_REJECTED",
                MAV_RESULT_DENIED: "DENIED", MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
                MAV_RESULT_FAILED: "FAILED", MAV_RESULT_IN_PROGRESS: "IN_PROGRESS",
                MAV_RESULT_CANCELLED: "CANCELLED"}
COMMAND_NAMES = {MAV_CMD_DO_SET_MODE: "DO_SET_MODE", MAV_CMD_DO_SET_SERVO: "DO_SET_SERVO",
                 MAV_CMD_DO_REPOSITION: "DO_REPOSITION", MAV_CMD_DO_GRIPPER: "DO_GRIPPER",
                 MAV_CMD_SET_MESSAGE_INTERVAL: "SET_MESSAGE_INTERVAL",
                 MAV_CMD_REQUEST_MESSAGE: "REQUEST_MESSAGE", 400: "COMPONENT_ARM_DISARM",
                 519: "REQUEST_PROTOCOL_VERSION", 520: "REQUEST_AUTOPILOT_CAPABILITIES"}
"""Names of the commands the fake knows or commonly receives, for its log lines."""

STREAM_IDS: dict[str, int] = {"attitude": MSG_ID_ATTITUDE, "local_position_ned": MSG_ID_LOCAL_POSITION_NED,
                              "highres_imu": MSG_ID_HIGHRES_IMU, "servo_output_raw": MSG_ID_SERVO_OUTPUT_RAW,
                              "position_target_local_ned": MSG_ID_POSITION_TARGET_LOCAL_NED}
"""The streamed messages by simulator stream name (HEARTBEAT is not a stream: always 1 Hz)."""
_MSG_ID_OF = {Attitude: MSG_ID_ATTITUDE, LocalPositionNed: MSG_ID_LOCAL_POSITION_NED,
              HighresImu: MSG_ID_HIGHRES_IMU, ServoOutputRaw: MSG_ID_SERVO_OUTPUT_RAW,
              PositionTargetLocalNed: MSG_ID_POSITION_TARGET_LOCAL_NED}

DEFAULT_RATES_HZ: Mapping[Flavour, Mapping[int, float]] = MappingProxyType({
    "px4": MappingProxyType({MSG_ID_ATTITUDE: 10.0, MSG_ID_LOCAL_POSITION_NED: 10.0, MSG_ID_HIGHRES_IMU: 4.0,
                             MSG_ID_SERVO_OUTPUT_RAW: 2.0, MSG_ID_POSITION_TARGET_LOCAL_NED: 4.0}),
    "ardupilot": MappingProxyType({MSG_ID_ATTITUDE: 4.0, MSG_ID_LOCAL_POSITION_NED: 4.0,
                                   MSG_ID_HIGHRES_IMU: 0.0, MSG_ID_SERVO_OUTPUT_RAW: 2.0,
                                   MSG_ID_POSITION_TARGET_LOCAL_NED: 4.0}),
})
"""Stream rates before any SET_MESSAGE_INTERVAL (0: not sent), by flavour. Plausible values
for a telemetry port, not either autopilot's exact per-port table."""

_HISTORY = 10_000  # commands, acks and setpoints kept for inspection
_OUT_QUEUE = 4096  # frames waiting to be sent
_WIRE_QUEUE = 4096  # frames waiting out a delay fault
_JOURNAL = 1000
_LATENCY_US = 1000  # synthetic segments: the link's latency
_BATCH_US = 2000  # frames due this soon go out together (fewer wake-ups)
_WATCH_S = 0.05
_IN_PROGRESS_EVERY_S = 1.0
_OFFBOARD_LOSS_S = 1.0  # PX4 COM_OF_LOSS_T
# DO_SET_MODE numbers → PX4 mode names, from the one table (companion.vehicle); the modes PX4
# does not switch to on this command (AUTO.READY, RATTITUDE) are left out
_PX4_AUTO_SUB = {sub: name for name, (main, sub) in PX4_MODES.items()
                 if main == PX4_MODES["AUTO.LOITER"][0] and name != "AUTO.READY"}
_PX4_MAIN = {main: name for name, (main, _) in PX4_MODES.items()
             if main != PX4_MODES["AUTO.LOITER"][0] and name != "RATTITUDE"}
_ARDU_GUIDED_FLAG_MODES = {"AUTO", "RTL", "LOITER", "AVOID_ADSB", "GUIDED", "CIRCLE", "POSHOLD", "BRAKE",
                           "SMART_RTL", "FOLLOW", "ZIGZAG", "AUTO_RTL"}
_FLAG_MANUAL, _FLAG_STABILIZE, _FLAG_GUIDED, _FLAG_AUTO = 64, 16, 8, 4
HOVER_MODES: Mapping[Flavour, tuple[str, ...]] = MappingProxyType({
    "px4": ("POSCTL", "ALTCTL", "AUTO.LOITER"),
    "ardupilot": ("GUIDED", "LOITER", "POSHOLD", "ALT_HOLD", "BRAKE"),
})
"""The modes a vehicle can sit hovering in (not OFFBOARD: it needs a setpoint stream)."""
_FLAVOUR_NAMES = {"px4": "PX4", "ardupilot": "ArduPilot (Copter)"}
_MAX_TAKEOFF_S = 120.0
_MAX_SPEED = 100.0

GripperState = Literal["closed", "open"]
Phase = Literal["idle", "booting", "ground", "takeoff", "scenario", "transfer", "done"]
RecordKind = Literal["command", "ack", "event", "scenario", "state", "link"]


@dataclass(frozen=True, slots=True)
class CommandPolicy:
    """How the fake answers one command id (for fault tests).

    ``answer``: ``accept`` (the flavour's own behaviour: the default), ``deny``, ``fail``,
    ``temporarily_rejected``, ``unsupported`` (that result, and no effect), ``in_progress``
    (IN_PROGRESS at once and every second, never a final answer, no effect) or ``ignore`` (no
    answer at all). ``from_retry``: transmissions with a ``confirmation`` below it go unanswered.
    ``lose_final``: the first that many final answers that follow an IN_PROGRESS (PX4's gripper)
    are not sent, as if the link had lost them; the action itself happens.
    """

    answer: Answer = "accept"
    from_retry: int = 0
    lose_final: int = 0

    def __post_init__(self) -> None:
        if self.answer not in ANSWERS:
            raise ScenarioError(f"policy answer {self.answer!r}: expected one of {', '.join(ANSWERS)}")
        if not (isinstance(self.from_retry, int) and not isinstance(self.from_retry, bool)
                and 0 <= self.from_retry <= 255):
            raise ScenarioError(f"policy from_retry={self.from_retry!r}: expected a confirmation "
                                "number from 0 to 255")
        if not (isinstance(self.lose_final, int) and not isinstance(self.lose_final, bool)
                and 0 <= self.lose_final <= 255):
            raise ScenarioError(f"policy lose_final={self.lose_final!r}: expected a count from 0 to 255")


@dataclass(frozen=True, slots=True)
class ServeConfig:
    """What the fake autopilot flies and how it behaves (checked at once; ScenarioError names
    the field).

    ``profile``, ``scenario``, ``seed``, ``duration_s``, ``rate_hz``, ``count``, ``wind_m_s``:
    the scenario, as for :func:`~companion.sim.scenarios.simulate`. ``flavour``: ``px4`` or
    ``ardupilot`` (default: the profile's autopilot; PX4 for ``auto``). ``mode``: the mode it
    starts in and goes back to on reboot (default: the profile's first allowed mode that is one
    of :data:`HOVER_MODES`, else POSCTL / LOITER). ``takeoff_s``: the
    climb before the scenario (0: start hovering), after ``ground_s`` disarmed on the ground.
    ``loop``: fly the scenario again with the next seed, after a ``transfer_s`` move, until
    cancelled. ``speed``: boot time per real second. ``boot_ms``: the boot clock at start.
    ``system_id``, ``component_id``: ours. ``faults``: at start (see :meth:`FakeAutopilot.set_faults`).
    ``policies``: command id → :class:`CommandPolicy`. ``gripper_s``: PX4's time from
    IN_PROGRESS to ACCEPTED for DO_GRIPPER (boot seconds). ``gripper_fails``: DO_GRIPPER fails.
    """

    profile: Profile
    scenario: str = "hover"
    seed: int = 0
    duration_s: float = 20.0
    rate_hz: float = 1000.0
    count: int = 1
    wind_m_s: float | None = None
    flavour: Flavour | None = None
    mode: str | None = None
    takeoff_s: float = 0.0
    ground_s: float = 1.0
    loop: bool = False
    transfer_s: float = 3.0
    speed: float = 1.0
    boot_ms: int = 0
    system_id: int = 1
    component_id: int = 1
    faults: Faults = field(default_factory=Faults)
    policies: Mapping[int, CommandPolicy] = field(default_factory=dict)
    gripper_s: float = 0.5
    gripper_fails: bool = False
    signing_key: bytes | None = field(default=None, repr=False)  # MAVLink 2 signing, both ways

    def __post_init__(self) -> None:
        check_options(self.scenario, self.seed, duration_s=self.duration_s, rate_hz=self.rate_hz,
                      count=self.count, wind_m_s=self.wind_m_s)
        if self.flavour not in (None, "px4", "ardupilot"):
            raise ScenarioError(f"flavour={self.flavour!r}: expected 'px4' or 'ardupilot'")
        if self.mode is not None:
            flavour = self.resolved_flavour
            table = PX4_MODES if flavour == "px4" else ARDUPILOT_MODES
            if self.mode not in table:
                raise ScenarioError(f"mode={self.mode!r}: not a mode of {_FLAVOUR_NAMES[flavour]}; "
                                    f"expected one of {', '.join(table)}")
        _check_range("takeoff_s", self.takeoff_s, 0.0, _MAX_TAKEOFF_S)
        _check_range("ground_s", self.ground_s, 0.0, 60.0)
        _check_range("transfer_s", self.transfer_s, 0.5, 60.0)
        _check_range("gripper_s", self.gripper_s, 0.0, 60.0)
        if not (_is_real(self.speed) and 0.0 < self.speed <= _MAX_SPEED):
            raise ScenarioError(f"speed={self.speed!r}: expected more than 0 and at most {_MAX_SPEED:g}")
        if not (_is_int(self.boot_ms) and 0 <= self.boot_ms < 2**31):
            raise ScenarioError(f"boot_ms={self.boot_ms!r}: expected a non-negative integer below 2**31")
        for name in ("system_id", "component_id"):
            value = getattr(self, name)
            if not (_is_int(value) and 1 <= value <= 255):
                raise ScenarioError(f"{name}={value!r}: expected an integer from 1 to 255")
        if not isinstance(self.faults, Faults):
            raise ScenarioError(f"faults={self.faults!r}: expected a Faults")
        for key, policy in self.policies.items():
            if not (_is_int(key) and 0 <= key <= 65535):
                raise ScenarioError(f"policies: command {key!r}: expected a MAV_CMD id from 0 to 65535")
            if not isinstance(policy, CommandPolicy):
                raise ScenarioError(f"policies[{key}]={policy!r}: expected a CommandPolicy")
        if self.signing_key is not None and (not isinstance(self.signing_key, bytes)
                                             or len(self.signing_key) != 32):
            raise ScenarioError("signing_key: expected 32 bytes")
        for name in ("loop", "gripper_fails"):
            if not isinstance(getattr(self, name), bool):
                raise ScenarioError(f"{name}={getattr(self, name)!r}: expected true or false")
        object.__setattr__(self, "policies", MappingProxyType(dict(self.policies)))

    @property
    def resolved_flavour(self) -> Flavour:
        """The flavour served: ``flavour``, else the profile's autopilot (PX4 for ``auto``)."""
        if self.flavour is not None:
            return self.flavour
        return "ardupilot" if self.profile.autopilot == "ardupilot" else "px4"


@dataclass(frozen=True, slots=True)
class ScriptEvent:
    """One scripted event (an interaction or a disturbance) and when it starts.

    ``t_s`` / ``end_t_s``: seconds of scenario time; ``boot_ms``: the fake's time_boot_ms at the
    start (on the boot clock in force when the scenario began: a later reboot moves it);
    ``monotonic``: ``time.monotonic()`` at the start.
    """

    kind: str
    interaction: bool
    t_s: float
    end_t_s: float
    boot_ms: int
    monotonic: float


@dataclass(frozen=True, slots=True)
class Script:
    """One flight of the scenario: the simulation and when it plays.

    ``number``: 0 for the first flight, then 1, 2... with ``loop``; ``start_boot_ms`` and
    ``start_monotonic``: the scenario's t = 0 on the boot clock and on ``time.monotonic()``.
    """

    result: SimResult
    seed: int
    number: int
    start_boot_ms: int
    start_monotonic: float
    speed: float
    events: tuple[ScriptEvent, ...]

    @property
    def interactions(self) -> tuple[ScriptEvent, ...]:
        """The deliberate interactions (pulls, twists) of :attr:`events`."""
        return tuple(e for e in self.events if e.interaction)

    def boot_ms(self, t_s: float) -> int:
        """time_boot_ms at scenario time ``t_s`` (on the boot clock in force at the start)."""
        return self.start_boot_ms + round(t_s * 1000.0)

    def monotonic(self, t_s: float) -> float:
        """``time.monotonic()`` at scenario time ``t_s``."""
        return self.start_monotonic + t_s / self.speed


@dataclass(frozen=True, slots=True)
class Record:
    """One line of the fake's journal: a command, an ACK, a scripted event, a state change."""

    monotonic: float
    time_boot_ms: int
    kind: RecordKind
    text: str


@dataclass(frozen=True, slots=True)
class _Segment:
    """Telemetry to play: ``items`` are (due µs from the segment start, message id, sample stamp
    µs on the ``stamp_base_us`` clock, message), in due order."""

    items: list[tuple[int, int, int, Message]]
    duration_us: int
    stamp_base_us: int
    phase: Phase


class FakeAutopilot:
    """A PX4 or ArduPilot autopilot flying a simulated scenario, on a transport.

    Create it with a :class:`ServeConfig` and an open transport, then ``await run()`` (it
    returns when the script ends; cancel it to stop). Observable state: :attr:`mode`,
    :attr:`armed`, :attr:`gripper`, :attr:`servo_pwm`, :attr:`commands`, :attr:`acks_sent`,
    :attr:`position_targets`, :attr:`intervals`, :meth:`time_boot_ms`, :attr:`script`,
    :attr:`fault_stats`, :attr:`journal`; :attr:`started` is set when telemetry starts and
    :attr:`hovering` when the scenario does.
    """

    def __init__(self, config: ServeConfig, transport: Transport) -> None:
        self.config = config
        self.flavour: Flavour = config.resolved_flavour
        self.transport = transport
        p = config.profile
        self._motors = len(p.motors.spin)
        self._default_mode = config.mode or _default_mode(self.flavour, p.safety.allowed_modes)
        servo = p.release.method == "servo" and p.release.servo > 0
        self._servo_initial: dict[int, int] = {p.release.servo: p.release.pwm_closed} if servo else {}
        self._sim_hz = {STREAM_IDS[name]: float(getattr(p.streams, f"{name}_hz")) for name in STREAM_IDS}

        self.mode: str = self._default_mode
        """The flight mode, by name (PX4's ``POSCTL``, ``AUTO.LOITER``...; ArduPilot's ``GUIDED``...)."""
        self.armed = config.takeoff_s == 0.0
        self.gripper: GripperState = "closed"
        self.servo_pwm: dict[int, int] = dict(self._servo_initial)
        """Servo channel (1-based) → PWM set by DO_SET_SERVO, shown over the simulated outputs."""
        self.commands: deque[tuple[float, CommandLong]] = deque(maxlen=_HISTORY)
        """Every COMMAND_LONG received, with ``time.monotonic()`` at receipt."""
        self.acks_sent: deque[tuple[float, CommandAck]] = deque(maxlen=_HISTORY)
        self.position_targets: deque[tuple[float, SetPositionTargetLocalNed]] = deque(maxlen=_HISTORY)
        self.statustexts: deque[tuple[float, StatusText]] = deque(maxlen=_HISTORY)
        """STATUSTEXT received (what a ground station would be shown)."""
        self.scripts: list[Script] = []
        """Every flight of the scenario so far (several with ``loop``)."""
        self.fault_stats = FaultStats()
        self.phase: Phase = "idle"
        self.started = asyncio.Event()
        """Set when the first telemetry message (not a heartbeat) is sent."""
        self.hovering = asyncio.Event()
        """Set when the scenario starts playing (after any take-off)."""
        self.journal: asyncio.Queue[Record] = asyncio.Queue(maxsize=_JOURNAL)
        """Commands, ACKs, scripted events and state changes; when full, the oldest goes."""
        self.journal_dropped = 0

        self._encoder = Encoder(config.system_id, config.component_id, signing_key=config.signing_key)
        self._injector = FaultInjector(config.faults, self.fault_stats)
        self._out: asyncio.Queue[bytes] = asyncio.Queue(maxsize=_OUT_QUEUE)
        self._wire: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue(maxsize=_WIRE_QUEUE)
        self._mono0: float | None = None
        self._boot_shift_us = config.boot_ms * 1000
        self._generation = 0
        self._cut_until = 0.0
        self._stopped: set[int] = set()
        self._requested: dict[int, int] = {}  # msg id → interval µs (-1: off) asked for
        self._caps: dict[int, int] = {}  # msg id → the shortest interval µs sent (cap_stream)
        self._next_due: dict[int, int] = {}  # msg id → script µs of the next sample to send
        self._last_sample: dict[int, Message] = {}
        self._target: SetPositionTargetLocalNed | None = None  # reflected in POSITION_TARGET_LOCAL_NED
        self._offboard_setpoint: tuple[float, SetPositionTargetLocalNed] | None = None
        self._gripper_pending: tuple[int, tuple[int, int], float, int] | None = None  # action, to, due, gen
        self._finals_lost = 0  # final answers withheld by a lose_final policy
        self._in_progress: dict[int, tuple[tuple[int, int], float, int]] = {}  # cmd → to, next, gen
        self.params: dict[str, tuple[float, int]] = dict(fake_params(p, self.flavour, config.system_id))
        """Parameter name → (value, MAV_PARAM_TYPE), in index order."""
        self.drop_params: set[int] = set()
        """Indexes left out of the answer to PARAM_REQUEST_LIST (as a lossy link would)."""

    # -- observable state ----------------------------------------------------------------------

    @property
    def script(self) -> Script | None:
        """The flight of the scenario playing now (or last), None before the simulation is ready."""
        return self.scripts[-1] if self.scripts else None

    @property
    def intervals(self) -> dict[int, int]:
        """Message id → interval (µs) in force: the request or the default, capped at the
        simulated rate and at :meth:`cap_stream`'s; -1 when not sent. HEARTBEAT (0) is always 1 s."""
        out = {MSG_ID_HEARTBEAT: 1_000_000}
        for msg_id, sim_hz in self._sim_hz.items():
            asked = self._interval_us(msg_id)
            out[msg_id] = -1 if asked < 0 or sim_hz <= 0.0 else max(asked, round(1e6 / sim_hz))
        return out

    def time_boot_ms(self) -> int:
        """The fake's boot clock now, ms."""
        if self._mono0 is None:
            return self.config.boot_ms
        return self._boot_us(self._script_us()) // 1000

    # -- runtime controls ----------------------------------------------------------------------

    def set_faults(self, faults: Faults) -> None:
        """Inject ``faults`` from now on (a fresh random stream from ``faults.seed``)."""
        self._injector = FaultInjector(faults, self.fault_stats)
        self._record("link", f"faults: {faults.describe()}")

    def cut_link(self, seconds: float) -> None:
        """Send and receive nothing for ``seconds`` (real time), then carry on."""
        if not (_is_real(seconds) and seconds >= 0.0):
            raise ValueError(f"cut_link({seconds!r}): expected a non-negative number of seconds")
        self._cut_until = max(self._cut_until, time.monotonic() + seconds)
        self._record("link", f"link cut for {seconds:g} s")

    def reboot(self, silence_s: float = 0.0) -> None:
        """Reboot: the boot clock back to zero, sequence numbers from 0, stream rates and mode
        back to their defaults, servo outputs and position target forgotten, pending answers
        dropped. The scripted flight goes on. ``silence_s``: also cut the link that long."""
        self._generation += 1
        self._boot_shift_us = -self._script_us() if self._mono0 is not None else 0
        self._encoder = Encoder(self.config.system_id, self.config.component_id,
                                signing_key=self.config.signing_key)
        self._requested.clear()
        self._next_due.clear()
        self.mode = self._default_mode
        self._target = None
        self._offboard_setpoint = None
        self.servo_pwm = dict(self._servo_initial)
        self._gripper_pending = None
        self._in_progress.clear()
        self._record("state", "reboot: clock, sequence numbers, stream rates and mode reset")
        if silence_s > 0.0:
            self.cut_link(silence_s)

    def reset_rates(self) -> None:
        """Forget every SET_MESSAGE_INTERVAL: each stream back to its default rate."""
        self._requested.clear()
        self._next_due.clear()
        self._record("state", "stream rates reset to defaults")

    def cap_stream(self, msg_id: int, hz: float | None) -> None:
        """Send one stream at ``hz`` at most whatever is asked (None: no cap), as an autopilot
        whose telemetry port has no bandwidth left does: SET_MESSAGE_INTERVAL is still accepted."""
        self._check_stream(msg_id)
        if hz is None:
            self._caps.pop(msg_id, None)
        elif _is_real(hz) and 0.0 < hz <= 10_000.0:
            self._caps[msg_id] = round(1e6 / hz)
        else:
            raise ValueError(f"cap_stream({msg_id}, {hz!r}): expected a rate from 0 to 10000 Hz, or None")
        self._next_due.pop(msg_id, None)
        self._record("link", f"stream {msg_id} " + ("uncapped" if hz is None else f"capped at {hz:g} Hz"))

    def stop_stream(self, msg_id: int) -> None:
        """Stop sending one stream (HEARTBEAT included) while the others go on."""
        self._check_stream(msg_id)
        self._stopped.add(msg_id)
        self._record("link", f"stream {msg_id} stopped")

    def resume_stream(self, msg_id: int) -> None:
        """Undo :meth:`stop_stream`."""
        self._check_stream(msg_id)
        self._stopped.discard(msg_id)
        self._next_due.pop(msg_id, None)
        self._record("link", f"stream {msg_id} resumed")

    # -- running -------------------------------------------------------------------------------

    async def run(self) -> None:
        """Fly the script (take-off, scenario, loops) until it ends, or until cancelled."""
        if self._mono0 is not None:
            raise RuntimeError("FakeAutopilot.run() can be called once")
        self._mono0 = time.monotonic()
        self.phase = "booting"
        try:
            async with asyncio.TaskGroup() as tg:
                helpers = [tg.create_task(self._faults_loop(), name="fake-faults"),
                           tg.create_task(self._wire_loop(), name="fake-wire"),
                           tg.create_task(self._receive_loop(), name="fake-receive"),
                           tg.create_task(self._heartbeat_loop(), name="fake-heartbeat"),
                           tg.create_task(self._watch_loop(), name="fake-watch")]
                await self._fly(tg)
                await self._drain()
                for task in helpers:
                    task.cancel()
        except BaseExceptionGroup as group:
            if len(group.exceptions) == 1:
                raise group.exceptions[0] from None
            raise

    async def _fly(self, tg: asyncio.TaskGroup) -> None:
        cfg = self.config
        seed = cfg.seed
        result = await asyncio.to_thread(self._simulate, seed)
        start = math.ceil(self._script_us() / 1000.0) * 1000
        p0, yaw0 = _first_state(result)
        if cfg.takeoff_s > 0.0:
            ground = (float(p0[0]), float(p0[1]), 0.0)
            if cfg.ground_s > 0.0:
                start = await self._play(_kinematic(cfg.profile, ground, ground, yaw0, yaw0, cfg.ground_s,
                                                    cfg.rate_hz, flying=False, seed=seed, phase="ground"),
                                         start)
            self.armed = True
            self._record("state", "armed; taking off")
            climb = _kinematic(cfg.profile, ground, p0, yaw0, yaw0, cfg.takeoff_s, cfg.rate_hz, flying=True,
                               seed=seed + 1, phase="takeoff")
            start = await self._play(climb, start)
        number = 0
        while True:
            upcoming = (tg.create_task(asyncio.to_thread(self._simulate, seed + 1), name="fake-simulate")
                        if cfg.loop else None)
            start = await self._play_scenario(result, seed, number, start)
            if upcoming is None:
                break
            nxt = await upcoming
            p_end, yaw_end = _last_state(result)
            p_next, yaw_next = _first_state(nxt)
            move = _kinematic(cfg.profile, p_end, p_next, yaw_end, yaw_next, cfg.transfer_s, cfg.rate_hz,
                              flying=True, seed=seed + 2, phase="transfer")
            start = await self._play(move, start)
            result, seed, number = nxt, seed + 1, number + 1
        self.phase = "done"
        self._record("scenario", "script done")

    def _simulate(self, seed: int) -> SimResult:
        c = self.config
        return simulate(c.profile, c.scenario, seed, duration_s=c.duration_s, rate_hz=c.rate_hz,
                        count=c.count, wind_m_s=c.wind_m_s)

    async def _play_scenario(self, result: SimResult, seed: int, number: int, start: int) -> int:
        base = result.boot_offset_us
        items: list[tuple[int, int, int, Message]] = []
        for arrival, msg in result.messages:
            msg_id = _MSG_ID_OF.get(type(msg))
            if msg_id is None:  # the simulated heartbeats: ours are live
                continue
            if isinstance(msg, HighresImu | ServoOutputRaw):
                stamp = msg.time_usec
            elif isinstance(msg, Attitude | LocalPositionNed | PositionTargetLocalNed):
                stamp = msg.time_boot_ms * 1000 + 500  # the middle of the millisecond it was stamped in
            else:
                continue
            items.append((arrival - base, msg_id, stamp, msg))
        segment = _Segment(items, round(result.duration_s * 1e6), base, "scenario")
        mono_start = self._monotonic(start)
        events = tuple(ScriptEvent(e.kind, e.kind in INTERACTIONS, e.t_start, e.t_end,
                                   self._boot_us(start + round(e.t_start * 1e6)) // 1000,
                                   mono_start + e.t_start / self.config.speed) for e in result.events)
        script = Script(result, seed, number, self._boot_us(start) // 1000, mono_start, self.config.speed,
                        events)
        self.scripts.append(script)
        plan = "; ".join(f"{e.kind} at t={e.t_s:.2f} s (time_boot_ms {e.boot_ms})" for e in events)
        self._record("scenario", f"scenario {self.config.scenario!r} seed {seed} (flight {number + 1}), "
                                 f"{result.duration_s:g} s from time_boot_ms {script.start_boot_ms}: "
                                 f"{plan or 'no events'}")
        self.hovering.set()
        return await self._play(segment, start, events)

    async def _play(self, segment: _Segment, start: int, events: tuple[ScriptEvent, ...] = ()) -> int:
        """Send the segment's items when due (script time from ``start``); returns its end."""
        self.phase = segment.phase
        items = segment.items
        i, n, e = 0, len(items), 0
        speed = self.config.speed
        while True:
            now = self._script_us()
            horizon = now + _BATCH_US
            while i < n and start + items[i][0] <= horizon:
                self._emit(items[i], start, segment.stamp_base_us)
                i += 1
            while e < len(events) and now >= start + round(events[e].t_s * 1e6):
                ev = events[e]
                self._record("event", f"{ev.kind} starts (t={ev.t_s:.2f} s, ends t={ev.end_t_s:.2f} s)")
                e += 1
            nxt = start + items[i][0] if i < n else start + segment.duration_us
            if e < len(events):
                nxt = min(nxt, start + round(events[e].t_s * 1e6))
            if i >= n and e >= len(events) and now >= start + segment.duration_us:
                return start + segment.duration_us
            await asyncio.sleep(max(0.0, (nxt - now) / 1e6 / speed))

    def _emit(self, item: tuple[int, int, int, Message], start: int, base: int) -> None:
        _, msg_id, stamp, msg = item
        if msg_id in self._stopped:
            return
        interval = self._interval_us(msg_id)
        if interval < 0:
            return
        sample = start + stamp - base  # script µs of the sample
        due = self._next_due.get(msg_id, -(2**62))
        if sample + round(5e5 / self._sim_hz[msg_id]) < due:
            return
        self._next_due[msg_id] = due + interval if sample - due < interval else sample + interval
        out = _restamp(msg, self._boot_us(sample))
        if isinstance(out, ServoOutputRaw) and self.servo_pwm:
            servo = list(out.servo)
            for ch, pwm in self.servo_pwm.items():
                if 1 <= ch <= len(servo):
                    servo[ch - 1] = pwm
            out = replace(out, servo=tuple(servo))
        elif isinstance(out, PositionTargetLocalNed) and self._target is not None:
            out = _apply_target(out, self._target)
        self._last_sample[msg_id] = out
        self._send(out)
        if not self.started.is_set():
            self.started.set()

    # -- the link ------------------------------------------------------------------------------

    def _send(self, message: Message) -> None:
        try:
            self._out.put_nowait(self._encoder.encode(message))
        except asyncio.QueueFull:
            self.fault_stats.queue_dropped += 1

    async def _faults_loop(self) -> None:
        while True:
            frame = await self._out.get()
            now = time.monotonic()
            if now < self._cut_until:
                self.fault_stats.cut_out += 1
                continue
            for delay, data in self._injector.outgoing(frame):
                if delay <= 0.0 and self._wire.empty():
                    await self._transmit(data)
                    continue
                try:
                    self._wire.put_nowait((now + delay, data))
                except asyncio.QueueFull:
                    self.fault_stats.queue_dropped += 1

    async def _wire_loop(self) -> None:
        last = 0.0
        while True:
            due, data = await self._wire.get()
            last = max(last, due)  # a late packet delays the ones behind it
            wait = last - time.monotonic()
            if wait > 0.0:
                await asyncio.sleep(wait)
            await self._transmit(data)

    async def _transmit(self, data: bytes) -> None:
        with contextlib.suppress(TransportClosed):
            await self.transport.send(data)

    async def _drain(self) -> None:
        """Let queued frames go out (up to the longest delay fault) before stopping."""
        f = self._injector.faults
        deadline = time.monotonic() + 0.2 + (f.delay_ms + f.spike_ms) / 1000.0
        while (not self._out.empty() or not self._wire.empty()) and time.monotonic() < deadline:
            await asyncio.sleep(0.01)

    async def _receive_loop(self) -> None:
        parser = Parser(signing_key=self.config.signing_key)  # signed: unsigned commands are dropped
        while True:
            try:
                data = await self.transport.recv()
            except TransportClosed:
                return
            if time.monotonic() < self._cut_until:
                self.fault_stats.cut_in += 1
                continue
            for chunk in self._injector.incoming(data):
                for rx in parser.feed(chunk):
                    self._on_message(rx)

    async def _heartbeat_loop(self) -> None:
        while True:
            if MSG_ID_HEARTBEAT not in self._stopped:
                self._send(self._heartbeat())
            await asyncio.sleep(1.0 / self.config.speed)

    async def _watch_loop(self) -> None:
        """Deferred answers, IN_PROGRESS repeats, PX4's offboard loss, the link coming back."""
        while True:
            now = time.monotonic()
            pending = self._gripper_pending
            if pending is not None and now >= pending[2]:
                self._gripper_pending = None
                action, to, _, gen = pending
                if gen == self._generation:
                    self.gripper = "open" if action == 0 else "closed"
                    policy = self.config.policies.get(MAV_CMD_DO_GRIPPER)
                    if policy is not None and self._finals_lost < policy.lose_final:
                        self._finals_lost += 1
                        self._record("ack", f"final answer to DO_GRIPPER not sent: policy lose_final "
                                            f"({self._finals_lost}/{policy.lose_final})")
                    else:
                        self._ack(MAV_CMD_DO_GRIPPER, MAV_RESULT_ACCEPTED, to)
            for cmd, (to, nxt, gen) in list(self._in_progress.items()):
                if gen != self._generation:
                    del self._in_progress[cmd]
                elif now >= nxt:
                    self._in_progress[cmd] = (to, now + _IN_PROGRESS_EVERY_S / self.config.speed, gen)
                    self._ack(cmd, MAV_RESULT_IN_PROGRESS, to)
            if self.flavour == "px4" and self.mode == "OFFBOARD" and not self._offboard_signal(now):
                self._set_mode("AUTO.LOITER", "offboard setpoints lost")
            if self._cut_until and now >= self._cut_until:
                self._cut_until = 0.0
                self._record("link", "link back")
            await asyncio.sleep(_WATCH_S)

    # -- what comes in -------------------------------------------------------------------------

    def _on_message(self, rx: Received) -> None:
        msg = rx.message
        if isinstance(msg, CommandLong):
            self._on_command(rx, msg)
        elif isinstance(msg, SetPositionTargetLocalNed):
            self._on_setpoint(msg)
        elif isinstance(msg, ParamRequestList | ParamRequestRead | ParamSet):
            self._on_param(msg)
        elif isinstance(msg, StatusText):
            # an autopilot forwards a companion's STATUSTEXT to the ground station
            self.statustexts.append((time.monotonic(), msg))
            self._record("event", f"STATUSTEXT from {rx.system_id}/{rx.component_id}: {msg.text}")

    def _on_command(self, rx: Received, cmd: CommandLong) -> None:
        now = time.monotonic()
        self.commands.append((now, cmd))
        to = (rx.system_id, rx.component_id)
        name = COMMAND_NAMES.get(cmd.command, str(cmd.command))
        params = ", ".join(f"{p:g}" for p in cmd.params)
        self._record("command", f"received {name} ({params}) confirmation {cmd.confirmation} "
                                f"from {to[0]}/{to[1]}")
        cfg = self.config
        if cmd.target_system not in (0, cfg.system_id) or cmd.target_component not in (0, cfg.component_id):
            if self.flavour == "px4":
                self._ack(cmd.command, MAV_RESULT_FAILED, to)
            else:
                self._record("ack", f"no answer to {name}: addressed to "
                                    f"{cmd.target_system}/{cmd.target_component}")
            return
        policy = cfg.policies.get(cmd.command)
        if policy is not None:
            if cmd.confirmation < policy.from_retry:
                self._record("ack", f"no answer to {name}: policy answers from retry {policy.from_retry}")
                return
            if policy.answer == "ignore":
                self._record("ack", f"no answer to {name}: policy ignore")
                return
            if policy.answer == "in_progress":
                again = now + _IN_PROGRESS_EVERY_S / cfg.speed
                self._in_progress[cmd.command] = (to, again, self._generation)
                self._ack(cmd.command, MAV_RESULT_IN_PROGRESS, to)
                return
            if policy.answer != "accept":
                self._ack(cmd.command, _ANSWER_RESULT[policy.answer], to)
                return
        result = self._execute(cmd, to, now)
        if result is not None:
            self._ack(cmd.command, result, to)

    def _execute(self, cmd: CommandLong, to: tuple[int, int], now: float) -> int | None:
        """The flavour's answer to an accepted-by-policy command (None: answered already)."""
        p = cmd.params
        if cmd.command == MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(_as_int(p[0]), p[1])
        if cmd.command == MAV_CMD_REQUEST_MESSAGE:
            msg_id = _as_int(p[0])
            sample = self._heartbeat() if msg_id == MSG_ID_HEARTBEAT else self._last_sample.get(msg_id)
            if sample is None:
                return MAV_RESULT_FAILED
            self._ack(cmd.command, MAV_RESULT_ACCEPTED, to)
            self._send(sample)
            return None
        if cmd.command == MAV_CMD_DO_SET_MODE:
            return self._px4_set_mode(p) if self.flavour == "px4" else self._ardupilot_set_mode(p)
        if cmd.command == MAV_CMD_DO_GRIPPER:
            return self._gripper(_as_int(p[1]), to, now)
        if cmd.command == MAV_CMD_DO_SET_SERVO:
            if self.flavour == "px4":
                return MAV_RESULT_UNSUPPORTED
            ch, pwm = _as_int(p[0]), _as_int(p[1])
            if not (self._motors < ch <= 16 and 0 <= pwm <= 65535):
                return MAV_RESULT_FAILED
            self.servo_pwm[ch] = pwm
            self._record("state", f"servo {ch} → {pwm} µs")
            return MAV_RESULT_ACCEPTED
        if cmd.command == MAV_CMD_DO_REPOSITION:
            flags = _as_int(p[1])
            if self.flavour == "px4":
                if flags != 1:
                    return MAV_RESULT_UNSUPPORTED
                self._set_mode("AUTO.LOITER", "DO_REPOSITION")
                return MAV_RESULT_ACCEPTED
            if self.mode != "GUIDED" and not flags & 1:
                return MAV_RESULT_DENIED
            lat, lon = p[4], p[5]
            if not (math.isfinite(lat) and math.isfinite(lon)) or lat == 0.0 or lon == 0.0:
                return MAV_RESULT_DENIED
            self._set_mode("GUIDED", "DO_REPOSITION")
            return MAV_RESULT_ACCEPTED
        return MAV_RESULT_UNSUPPORTED

    def _set_interval(self, msg_id: int, interval: float) -> int:
        if msg_id not in self._sim_hz or not math.isfinite(interval):
            # ArduCopter denies a message it cannot send (measured on its SITL)
            return MAV_RESULT_DENIED if self.flavour == "ardupilot" else MAV_RESULT_FAILED
        if self.flavour == "px4":
            if interval < -1e-5:
                self._requested[msg_id] = -1
            elif interval > 1e-5:
                self._requested[msg_id] = max(1, round(interval))
            else:
                self._requested.pop(msg_id, None)
        else:
            us = int(interval)
            if us == 0:
                if DEFAULT_RATES_HZ["ardupilot"][msg_id] <= 0.0:
                    return MAV_RESULT_FAILED
                self._requested.pop(msg_id, None)
            elif us == -1:
                self._requested[msg_id] = -1
            else:
                self._requested[msg_id] = min(max(us, 1000), 60_000_000) // 1000 * 1000
        self._next_due.pop(msg_id, None)
        return MAV_RESULT_ACCEPTED

    def _px4_set_mode(self, p: tuple[float, ...]) -> int:
        base, main, sub = _as_int(p[0]) & 0xFF, _as_int(p[1]) & 0xFF, _as_int(p[2]) & 0xFF
        want: str | None = None
        if base & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            if main == PX4_MODES["AUTO.LOITER"][0]:
                if sub == 0:
                    want = "AUTO.MISSION"
                elif sub in _PX4_AUTO_SUB:
                    want = _PX4_AUTO_SUB[sub]
                else:
                    return MAV_RESULT_TEMPORARILY_REJECTED  # "Unsupported auto mode"
            else:
                want = _PX4_MAIN.get(main)
        elif base & _FLAG_AUTO:
            want = "AUTO.MISSION"
        elif base & _FLAG_MANUAL:
            want = "POSCTL" if base & _FLAG_GUIDED else "STABILIZED" if base & _FLAG_STABILIZE else "MANUAL"
        if want is None:
            return MAV_RESULT_ACCEPTED  # PX4 accepts a mode it does not know, and changes nothing
        if want == "OFFBOARD" and not self._offboard_signal(time.monotonic()):
            return MAV_RESULT_TEMPORARILY_REJECTED
        self._set_mode(want, "DO_SET_MODE")
        return MAV_RESULT_ACCEPTED

    def _ardupilot_set_mode(self, p: tuple[float, ...]) -> int:
        if not _as_int(p[0]) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return MAV_RESULT_DENIED  # as ArduCopter SITL answers
        number = _as_int(p[1])
        name = next((m for m, n in ARDUPILOT_MODES.items() if n == number), None)
        if name is None:
            return MAV_RESULT_FAILED
        self._set_mode(name, "DO_SET_MODE")
        return MAV_RESULT_ACCEPTED

    def _gripper(self, action: int, to: tuple[int, int], now: float) -> int | None:
        if self.config.gripper_fails:
            return MAV_RESULT_FAILED
        if self.flavour == "ardupilot":
            if action not in (0, 1):
                return MAV_RESULT_FAILED
            self.gripper = "open" if action == 0 else "closed"
            self._record("state", f"gripper {self.gripper}")
            # what ArduCopter's servo gripper says (measured on ArduCopter SITL): the first as it
            # starts, before the ACK; the second when its servo time is up (the fake: at once)
            moving, done = ("releasing", "released") if action == 0 else ("grabbing", "grabbed")
            self._send(StatusText(MAV_SEVERITY_INFO, f"Gripper load {moving}"))
            self._ack(MAV_CMD_DO_GRIPPER, MAV_RESULT_ACCEPTED, to)
            self._send(StatusText(MAV_SEVERITY_INFO, f"Gripper load {done}"))
            return None
        pending = self._gripper_pending
        if pending is not None:
            if pending[0] == action:
                return MAV_RESULT_TEMPORARILY_REJECTED
            self._gripper_pending = None
            self._ack(MAV_CMD_DO_GRIPPER, MAV_RESULT_CANCELLED, pending[1])
        elif (action == 0 and self.gripper == "open") or (action == 1 and self.gripper == "closed"):
            return MAV_RESULT_ACCEPTED  # there already (not while moving the other way)
        if action not in (0, 1):
            return MAV_RESULT_DENIED
        due = now + self.config.gripper_s / self.config.speed
        self._gripper_pending = (action, to, due, self._generation)
        self._ack(MAV_CMD_DO_GRIPPER, MAV_RESULT_IN_PROGRESS, to, progress=255)
        return None

    def _on_param(self, msg: ParamRequestList | ParamRequestRead | ParamSet) -> None:
        cfg = self.config
        if msg.target_system not in (0, cfg.system_id) or msg.target_component not in (0, cfg.component_id):
            return
        names = list(self.params)
        if isinstance(msg, ParamRequestList):
            self._record("command", f"PARAM_REQUEST_LIST: sending {len(names)} parameters")
            for i in range(len(names)):
                if i not in self.drop_params:
                    self._send(self._param_value(names, i))
        elif isinstance(msg, ParamRequestRead):
            i = msg.param_index if msg.param_index >= 0 else (
                names.index(msg.param_id) if msg.param_id in names else -1)
            if 0 <= i < len(names):
                self._send(self._param_value(names, i))
        elif msg.param_id in self.params:
            kind = self.params[msg.param_id][1]
            value = _param_wire(msg.param_value, kind, self.flavour, decode=True)
            self.params[msg.param_id] = (value, kind)
            self._record("state", f"parameter {msg.param_id} → {value:g}")
            self._send(replace(self._param_value(names, names.index(msg.param_id)), param_index=65535))

    def _param_value(self, names: list[str], i: int) -> ParamValue:
        value, kind = self.params[names[i]]
        return ParamValue(names[i], _param_wire(value, kind, self.flavour), kind, len(names), i)

    def _on_setpoint(self, sp: SetPositionTargetLocalNed) -> None:
        if sp.target_system not in (0, self.config.system_id):
            return
        now = time.monotonic()
        self.position_targets.append((now, sp))
        if self.flavour == "px4":
            self._offboard_setpoint = (now, sp)
            if self.mode == "OFFBOARD":
                self._target = sp
        elif self.mode == "GUIDED":
            self._target = sp

    def _offboard_signal(self, now: float) -> bool:
        sp = self._offboard_setpoint
        return sp is not None and now - sp[0] <= _OFFBOARD_LOSS_S

    # -- state ---------------------------------------------------------------------------------

    def _set_mode(self, name: str, why: str) -> None:
        if name != self.mode:
            self._record("state", f"mode {self.mode} → {name} ({why})")
        self.mode = name
        if name == "OFFBOARD" and self._offboard_setpoint is not None:
            self._target = self._offboard_setpoint[1]
        elif name != "GUIDED":
            self._target = None

    def _heartbeat(self) -> Heartbeat:
        flags = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _FLAG_STABILIZE
        if self.flavour == "px4":
            if self.mode in ("MANUAL", "ALTCTL", "POSCTL", "ACRO", "STABILIZED"):
                flags |= _FLAG_MANUAL
            if self.mode == "POSCTL" or self.mode.startswith("AUTO.") or self.mode == "OFFBOARD":
                flags |= _FLAG_GUIDED
            if self.mode.startswith("AUTO.") or self.mode == "OFFBOARD":
                flags |= _FLAG_AUTO
        elif self.mode in _ARDU_GUIDED_FLAG_MODES:
            flags |= _FLAG_GUIDED
        if self.armed:
            flags |= MAV_MODE_FLAG_SAFETY_ARMED
        autopilot = MAV_AUTOPILOT_PX4 if self.flavour == "px4" else MAV_AUTOPILOT_ARDUPILOTMEGA
        return Heartbeat(type=mav_type_for_motors(self._motors), autopilot=autopilot, base_mode=flags,
                         custom_mode=custom_mode(self.flavour, self.mode),
                         system_status=MAV_STATE_ACTIVE if self.armed else MAV_STATE_STANDBY)

    def _ack(self, command: int, result: int, to: tuple[int, int], progress: int = 0) -> None:
        ack = CommandAck(command, result, progress, 0, to[0], to[1])
        self.acks_sent.append((time.monotonic(), ack))
        self._send(ack)
        name = COMMAND_NAMES.get(command, str(command))
        self._record("ack", f"ack {name}: {RESULT_NAMES.get(result, str(result))} to {to[0]}/{to[1]}")

    def _record(self, kind: RecordKind, text: str) -> None:
        rec = Record(time.monotonic(), self.time_boot_ms(), kind, text)
        if self.journal.full():
            self.journal.get_nowait()
            self.journal_dropped += 1
        self.journal.put_nowait(rec)

    # -- clocks and rates ----------------------------------------------------------------------

    def _script_us(self) -> int:
        assert self._mono0 is not None
        return round((time.monotonic() - self._mono0) * self.config.speed * 1e6)

    def _monotonic(self, script_us: int) -> float:
        assert self._mono0 is not None
        return self._mono0 + script_us / 1e6 / self.config.speed

    def _boot_us(self, script_us: int) -> int:
        return max(0, script_us + self._boot_shift_us)

    def _interval_us(self, msg_id: int) -> int:
        if msg_id in self._requested:
            us = self._requested[msg_id]
        else:
            hz = DEFAULT_RATES_HZ[self.flavour][msg_id]
            us = round(1e6 / hz) if hz > 0.0 else -1
        return us if us < 0 else max(us, self._caps.get(msg_id, 0))

    def _check_stream(self, msg_id: int) -> None:
        if msg_id != MSG_ID_HEARTBEAT and msg_id not in self._sim_hz:
            raise ValueError(f"message id {msg_id!r}: expected a stream the fake sends: "
                             f"{', '.join(str(i) for i in (MSG_ID_HEARTBEAT, *self._sim_hz))}")


# -- pure helpers -----------------------------------------------------------------------------

_FRAME_CLASS = {4: 1, 6: 2, 8: 3, 3: 7}  # ArduPilot FRAME_CLASS by motor count


def fake_params(profile: Profile, flavour: Flavour,
                system_id: int) -> tuple[tuple[str, tuple[float, int]], ...]:
    """The fake's parameters, in index order: name → (value, MAV_PARAM_TYPE). The controller
    gains are the flavour's defaults (ArduCopter 4.6, PX4 1.15), not the profile's loop model;
    the system id, motor count and PWM range are the profile's."""
    motors, lo, hi = len(profile.motors.spin), profile.motors.pwm_min, profile.motors.pwm_max
    real, i8 = MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_INT8
    i16, i32 = MAV_PARAM_TYPE_INT16, MAV_PARAM_TYPE_INT32
    if flavour == "ardupilot":
        table: tuple[tuple[str, float, int], ...] = (
            ("SYSID_THISMAV", system_id, i16), ("FRAME_CLASS", _FRAME_CLASS.get(motors, 1), i8),
            ("MOT_PWM_MIN", lo, i16), ("MOT_PWM_MAX", hi, i16), ("PSC_POSZ_P", 1.0, real),
            ("PSC_VELZ_P", 5.0, real), ("PSC_ACCZ_P", 0.5, real), ("PSC_ACCZ_I", 1.0, real),
            ("ATC_ANG_YAW_P", 4.5, real), ("ATC_RAT_YAW_P", 0.2, real), ("ATC_RAT_YAW_I", 0.02, real))
    else:
        table = (
            ("MAV_SYS_ID", system_id, i32), ("CA_ROTOR_COUNT", motors, i32), ("PWM_MAIN_MIN1", lo, i32),
            ("PWM_MAIN_MAX1", hi, i32), ("MPC_Z_P", 1.0, real), ("MPC_Z_VEL_P_ACC", 4.0, real),
            ("MPC_Z_VEL_I_ACC", 2.0, real), ("MC_YAW_P", 2.8, real), ("MC_YAWRATE_P", 0.2, real),
            ("MC_YAWRATE_I", 0.1, real))
    return tuple((name, (float(value), kind)) for name, value, kind in table)


def _param_wire(value: float, kind: int, flavour: Flavour, *, decode: bool = False) -> float:
    """A parameter's float on the wire (or, ``decode``, its value from one): PX4 sends an
    integer's bytes in it, ArduPilot casts it."""
    if flavour != "px4" or kind == MAV_PARAM_TYPE_REAL32:
        return float(value)
    if decode:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(struct.unpack("<f", struct.pack("<i", round(value)))[0])


def _default_mode(flavour: Flavour, allowed: tuple[str, ...]) -> str:
    """The mode the vehicle hovers in: the profile's first allowed mode that is a hover mode of
    the flavour (:data:`HOVER_MODES`), else POSCTL (PX4) or LOITER (ArduPilot)."""
    return next((m for m in allowed if m in HOVER_MODES[flavour]), "POSCTL" if flavour == "px4" else "LOITER")


def _first_state(result: SimResult) -> tuple[tuple[float, float, float], float]:
    p = result.truth.pos_ned[0]
    return (float(p[0]), float(p[1]), float(p[2])), float(result.truth.euler[0, 2])


def _last_state(result: SimResult) -> tuple[tuple[float, float, float], float]:
    p = result.truth.pos_ned[-1]
    return (float(p[0]), float(p[1]), float(p[2])), float(result.truth.euler[-1, 2])


def _restamp(msg: Message, boot_us: int) -> Message:
    if isinstance(msg, HighresImu | ServoOutputRaw):
        return replace(msg, time_usec=boot_us)
    if isinstance(msg, Attitude | LocalPositionNed | PositionTargetLocalNed):
        return replace(msg, time_boot_ms=boot_us // 1000)
    return msg


def _apply_target(out: PositionTargetLocalNed, sp: SetPositionTargetLocalNed) -> PositionTargetLocalNed:
    """The reported target with a GUIDED / OFFBOARD setpoint's fields that are not masked out."""
    if sp.coordinate_frame != MAV_FRAME_LOCAL_NED:
        return out
    if not sp.type_mask & 0b111:
        out = replace(out, x=sp.x, y=sp.y, z=sp.z)
    if not sp.type_mask & 0b111000:
        out = replace(out, vx=sp.vx, vy=sp.vy, vz=sp.vz)
    return out


Array = NDArray[np.float64]


def _kinematic(profile: Profile, p0: tuple[float, float, float], p1: tuple[float, float, float], yaw0: float,
               yaw1: float, duration_s: float, rate_hz: float, *, flying: bool, seed: int,
               phase: Phase) -> _Segment:
    """A minimum-jerk move from ``p0`` to ``p1`` (NED) turning from ``yaw0`` to ``yaw1``, as
    telemetry at the profile's stream rates: the attitude tilts the thrust along ``a − g``, the
    IMU reads ``Rᵀ(a − g)`` = (0, 0, −|a − g|) plus noise. ``flying=False``: on the ground, motors
    at their minimum PWM."""
    n = max(2, round(duration_s * rate_hz))
    t = np.arange(n) / rate_hz
    tau = t / duration_s
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    sd = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration_s
    sdd = (60 * tau - 180 * tau**2 + 120 * tau**3) / duration_s**2
    d = np.asarray(p1) - np.asarray(p0)
    pos = np.asarray(p0)[None, :] + s[:, None] * d[None, :]
    vel = sd[:, None] * d[None, :]
    acc = sdd[:, None] * d[None, :]
    yaw = yaw0 + float(wrap_pi(yaw1 - yaw0)) * s
    f = acc - G_NED[None, :]  # specific force in NED
    fn = np.linalg.norm(f, axis=1)
    z_b = -f / fn[:, None]
    x_c = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(n)], axis=1)
    y_b = np.cross(z_b, x_c)
    y_b /= np.linalg.norm(y_b, axis=1)[:, None]
    x_b = np.cross(y_b, z_b)
    roll = np.arctan2(y_b[:, 2], z_b[:, 2])
    pitch = -np.arcsin(np.clip(x_b[:, 2], -1.0, 1.0))
    psi = np.arctan2(x_b[:, 1], x_b[:, 0])
    eul = np.unwrap(np.stack([roll, pitch, psi], axis=1), axis=0)
    de = np.gradient(eul, 1.0 / rate_hz, axis=0)
    cf, sf, ct, st = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    rates = np.stack([de[:, 0] - de[:, 2] * st,
                      de[:, 1] * cf + de[:, 2] * sf * ct,
                      -de[:, 1] * sf + de[:, 2] * cf * ct], axis=1)
    hover = VehicleConfig().hover_throttle
    cmd = hover * fn / GRAVITY if flying else np.zeros(n)
    lo, hi = profile.motors.pwm_min, profile.motors.pwm_max
    pwm = np.round(lo + np.clip(cmd, 0.0, 1.0) * (hi - lo))

    rng = np.random.default_rng(seed)
    noise = SensorConfig()
    acc_sigma = np.asarray(noise.acc_noise) if flying else np.full(3, 0.02)
    items: list[tuple[int, int, int, Message]] = []
    for name, msg_id in STREAM_IDS.items():
        hz = float(getattr(profile.streams, f"{name}_hz"))
        if hz <= 0.0:
            continue
        ts = np.arange(0.0, duration_s, 1.0 / hz)
        k = np.minimum(np.round(ts * rate_hz).astype(np.int64), n - 1)
        m = k.shape[0]
        stamps = np.round(ts * 1e6).astype(np.int64)
        msgs: list[Message]
        if msg_id == MSG_ID_ATTITUDE:
            e = np.stack([roll, pitch, psi], axis=1)[k] + rng.normal(0.0, noise.attitude_noise, (m, 3))
            w = rates[k] + rng.normal(0.0, noise.rate_noise, (m, 3))
            msgs = [Attitude(0, float(e[j, 0]), float(e[j, 1]), float(e[j, 2]), float(w[j, 0]),
                             float(w[j, 1]), float(w[j, 2])) for j in range(m)]
        elif msg_id == MSG_ID_LOCAL_POSITION_NED:
            q = pos[k] + rng.normal(0.0, noise.position_noise_m, (m, 3))
            v = vel[k] + rng.normal(0.0, noise.velocity_noise_m_s, (m, 3))
            msgs = [LocalPositionNed(0, float(q[j, 0]), float(q[j, 1]), float(q[j, 2]), float(v[j, 0]),
                                     float(v[j, 1]), float(v[j, 2])) for j in range(m)]
        elif msg_id == MSG_ID_HIGHRES_IMU:
            a = np.zeros((m, 3))
            a[:, 2] = -fn[k]
            a += rng.normal(0.0, 1.0, (m, 3)) * acc_sigma[None, :]
            w = rates[k] + rng.normal(0.0, noise.gyro_noise, (m, 3))
            msgs = [HighresImu(0, float(a[j, 0]), float(a[j, 1]), float(a[j, 2]), float(w[j, 0]),
                               float(w[j, 1]), float(w[j, 2])) for j in range(m)]
        elif msg_id == MSG_ID_SERVO_OUTPUT_RAW:
            msgs = [ServoOutputRaw(0, 0, tuple([int(pwm[kj])] * len(profile.motors.spin)
                                               + [0] * (16 - len(profile.motors.spin)))) for kj in k]
        else:
            msgs = [PositionTargetLocalNed(0, MAV_FRAME_LOCAL_NED, TARGET_TYPE_MASK, float(pos[kj, 0]),
                                           float(pos[kj, 1]), float(pos[kj, 2]), float(vel[kj, 0]),
                                           float(vel[kj, 1]), float(vel[kj, 2])) for kj in k]
        items.extend((int(us) + _LATENCY_US, msg_id, int(us), msg)
                     for us, msg in zip(stamps, msgs, strict=True))
    items.sort(key=lambda it: (it[0], it[1]))
    return _Segment(items, round(duration_s * 1e6), 0, phase)


def _as_int(x: float) -> int:
    """A command parameter as an integer (rounded; 0 when not finite)."""
    return round(x) if math.isfinite(x) else 0


def _check_range(name: str, value: object, lo: float, hi: float) -> None:
    if not (_is_real(value) and lo <= value <= hi):  # type: ignore[operator]
        raise ScenarioError(f"{name}={value!r}: expected {lo:g} to {hi:g} seconds")


def _is_real(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)
