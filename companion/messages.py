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


Message = (
    Heartbeat
    | Attitude
    | LocalPositionNed
    | ServoOutputRaw
    | PositionTargetLocalNed
    | HighresImu
)


@dataclass(frozen=True, slots=True)
class Received:
    """One message as it came off the link, with the sender's ids."""

    system_id: int
    component_id: int
    message: Message
