"""The MAVLink messages the product uses, as our own frozen dataclasses.

Only :mod:`companion.link` converts between these and pymavlink; everything else (features,
the simulator, the pipeline) works with these. Field names and units are MAVLink's own:
metres, m/s, m/s², radians, rad/s, NED world frame, FRD body frame, specific force from the
accelerometer (about -9.81 m/s² on z at rest).
"""

from __future__ import annotations

from dataclasses import dataclass

# MAVLink message ids, for reference and for the link's stream requests.
MSG_ID_HEARTBEAT = 0
MSG_ID_ATTITUDE = 30
MSG_ID_LOCAL_POSITION_NED = 32
MSG_ID_SERVO_OUTPUT_RAW = 36
MSG_ID_POSITION_TARGET_LOCAL_NED = 85
MSG_ID_HIGHRES_IMU = 105
MSG_ID_SET_POSITION_TARGET_LOCAL_NED = 84
MSG_ID_COMMAND_LONG = 76
MSG_ID_COMMAND_ACK = 77
MSG_ID_STATUSTEXT = 253
MSG_ID_PARAM_REQUEST_READ = 20
MSG_ID_PARAM_REQUEST_LIST = 21
MSG_ID_PARAM_VALUE = 22
MSG_ID_PARAM_SET = 23
MSG_ID_PID_TUNING = 194  # ArduPilot's dialect (ardupilotmega.xml)

# MAV_RESULT (COMMAND_ACK.result)
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
MAV_RESULT_IN_PROGRESS = 5
MAV_RESULT_CANCELLED = 6

# MAV_CMD ids the product sends or answers
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_SET_SERVO = 183
MAV_CMD_DO_REPOSITION = 192
MAV_CMD_DO_GRIPPER = 211
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_SET_MESSAGE_INTERVAL = 511

# HEARTBEAT fields
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_GENERIC = 0
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191

# MAV_SEVERITY (STATUSTEXT.severity)
MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_ERROR = 3
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5
MAV_SEVERITY_INFO = 6

STATUSTEXT_MAX = 50
"""STATUSTEXT.text holds 50 characters."""
PARAM_ID_MAX = 16
"""A parameter name holds 16 ASCII characters (NUL-terminated only when shorter)."""
PARAM_INDEX_NONE = 65535
"""PARAM_VALUE.param_index of a value not sent as part of a list (an answer to PARAM_SET)."""

# MAV_PARAM_TYPE (PARAM_VALUE.param_type, PARAM_SET.param_type)
MAV_PARAM_TYPE_UINT8 = 1
MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_UINT16 = 3
MAV_PARAM_TYPE_INT16 = 4
MAV_PARAM_TYPE_UINT32 = 5
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """HEARTBEAT (0)."""

    type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int


@dataclass(frozen=True, slots=True)
class Attitude:
    """ATTITUDE (30): Euler angles of the FRD body in the NED frame."""

    time_boot_ms: int
    roll: float
    pitch: float
    yaw: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float


@dataclass(frozen=True, slots=True)
class LocalPositionNed:
    """LOCAL_POSITION_NED (32): position and velocity in the local NED frame."""

    time_boot_ms: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float


@dataclass(frozen=True, slots=True)
class ServoOutputRaw:
    """SERVO_OUTPUT_RAW (36): PWM outputs in microseconds, channels 1..16 (0 = unused)."""

    time_usec: int
    port: int
    servo: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class PositionTargetLocalNed:
    """POSITION_TARGET_LOCAL_NED (85): the setpoint the position controller tracks."""

    time_boot_ms: int
    coordinate_frame: int
    type_mask: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float


@dataclass(frozen=True, slots=True)
class HighresImu:
    """HIGHRES_IMU (105): specific force (m/s²) and angular rate (rad/s) in the FRD body."""

    time_usec: int
    xacc: float
    yacc: float
    zacc: float
    xgyro: float
    ygyro: float
    zgyro: float


@dataclass(frozen=True, slots=True)
class CommandLong:
    """COMMAND_LONG (76): a command with seven float parameters (MAVLink command protocol)."""

    target_system: int
    target_component: int
    command: int
    confirmation: int
    params: tuple[float, float, float, float, float, float, float]


@dataclass(frozen=True, slots=True)
class CommandAck:
    """COMMAND_ACK (77): the answer to a command (``result`` is a MAV_RESULT)."""

    command: int
    result: int
    progress: int = 0
    result_param2: int = 0
    target_system: int = 0
    target_component: int = 0


@dataclass(frozen=True, slots=True)
class StatusText:
    """STATUSTEXT (253): a line of text for the ground station (at most 50 characters)."""

    severity: int
    text: str


@dataclass(frozen=True, slots=True)
class SetPositionTargetLocalNed:
    """SET_POSITION_TARGET_LOCAL_NED (84): a position setpoint for GUIDED / OFFBOARD."""

    time_boot_ms: int
    target_system: int
    target_component: int
    coordinate_frame: int
    type_mask: int
    x: float
    y: float
    z: float
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    yaw: float = 0.0


@dataclass(frozen=True, slots=True)
class ParamValue:
    """PARAM_VALUE (22): one parameter, as the autopilot sends it (in a list, or alone).

    ``param_value`` is the wire float: ArduPilot casts integer parameters to it; PX4 puts an
    integer's bytes in it (see :meth:`companion.link.Link.fetch_params`)."""

    param_id: str
    param_value: float
    param_type: int
    param_count: int
    param_index: int


@dataclass(frozen=True, slots=True)
class ParamRequestList:
    """PARAM_REQUEST_LIST (21): ask for every parameter of a component."""

    target_system: int
    target_component: int


@dataclass(frozen=True, slots=True)
class ParamRequestRead:
    """PARAM_REQUEST_READ (20): ask for one parameter, by ``param_index`` (or by name when the
    index is -1)."""

    target_system: int
    target_component: int
    param_id: str
    param_index: int


@dataclass(frozen=True, slots=True)
class ParamSet:
    """PARAM_SET (23): set one parameter (answered with its PARAM_VALUE)."""

    target_system: int
    target_component: int
    param_id: str
    param_value: float
    param_type: int


# PID_TUNING.axis (ArduPilot's PID_TUNING_AXIS)
PID_TUNING_ROLL = 1
PID_TUNING_PITCH = 2
PID_TUNING_YAW = 3
PID_TUNING_ACCZ = 4


@dataclass(frozen=True, slots=True)
class PidTuning:
    """PID_TUNING (194, ArduPilot's dialect): one controller's terms as it ran, sent while
    GCS_PID_MASK has the axis' bit. The output is ``ff + p + i + d`` (the rate controllers'
    in the mixer's units; ACCZ's in throttle × 1000)."""

    axis: int
    desired: float
    achieved: float
    ff: float
    p: float
    i: float
    d: float


Telemetry = (
    Heartbeat
    | Attitude
    | LocalPositionNed
    | ServoOutputRaw
    | PositionTargetLocalNed
    | HighresImu
)
"""The messages an autopilot streams."""

Message = (Telemetry | CommandLong | CommandAck | StatusText | SetPositionTargetLocalNed | ParamValue
           | ParamRequestList | ParamRequestRead | ParamSet | PidTuning)


@dataclass(frozen=True, slots=True)
class Received:
    """One message as it came off the link, with the sender's ids."""

    system_id: int
    component_id: int
    message: Message
