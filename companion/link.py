"""The MAVLink edge of the program: the only module that imports pymavlink.

The codec comes first: :func:`encode` and :class:`Encoder` turn our dataclasses from
:mod:`companion.messages` into MAVLink 2 frames; :class:`Parser` turns a byte stream (any
chunking, MAVLink 1 and 2 mixed, with line noise) back into :class:`~companion.messages.Received`
envelopes. :func:`frame_length` and :class:`FrameDecoder` are the two steps the parser is built
from; :mod:`companion.tlog` uses them to read telemetry logs.

Why we frame the stream ourselves instead of calling ``MAVLink.parse_buffer``: pymavlink's
parser consumes a corrupt frame's whole declared length, so a flipped length byte swallows the
valid frame after it, and it accepts a start byte followed by an unknown message id without any
check (it cannot know that id's CRC), which swallows up to 280 bytes of what follows. Here a
corrupt frame costs only its start byte (the scan resumes one byte later), and an unknown-id
frame is skipped whole only when the next byte is a start byte. ``MAVLink.decode`` still does
the CRC check and the unpacking.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import operator
import re
import struct
from collections import deque
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, assert_never

from pymavlink.dialects.v20 import ardupilotmega
from pymavlink.dialects.v20 import common as mavlink2

from companion.errors import LinkError, ParamsIncomplete, TransportClosed
from companion.messages import (
    MAV_AUTOPILOT_INVALID,
    MAV_AUTOPILOT_PX4,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_COMP_ID_ONBOARD_COMPUTER,
    MAV_PARAM_TYPE_INT8,
    MAV_PARAM_TYPE_INT16,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_UINT8,
    MAV_PARAM_TYPE_UINT16,
    MAV_PARAM_TYPE_UINT32,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_CANCELLED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_IN_PROGRESS,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    MAV_STATE_ACTIVE,
    MAV_TYPE_GCS,
    MAV_TYPE_ONBOARD_CONTROLLER,
    MSG_ID_ATTITUDE,
    MSG_ID_COMMAND_ACK,
    MSG_ID_COMMAND_LONG,
    MSG_ID_HEARTBEAT,
    MSG_ID_HIGHRES_IMU,
    MSG_ID_LOCAL_POSITION_NED,
    MSG_ID_PARAM_REQUEST_LIST,
    MSG_ID_PARAM_REQUEST_READ,
    MSG_ID_PARAM_SET,
    MSG_ID_PARAM_VALUE,
    MSG_ID_PID_TUNING,
    MSG_ID_POSITION_TARGET_LOCAL_NED,
    MSG_ID_SERVO_OUTPUT_RAW,
    MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
    MSG_ID_STATUSTEXT,
    PARAM_ID_MAX,
    STATUSTEXT_MAX,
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
    PidTuning,
    PositionTargetLocalNed,
    Received,
    ServoOutputRaw,
    SetPositionTargetLocalNed,
    StatusText,
)
from companion.transport import Datagram, Transport, UdpTransport, open_transport

__all__ = [
    "LATE_FRAMES",
    "MAGIC_V1",
    "MAGIC_V2",
    "MAX_FRAME_LEN",
    "SERVO_CHANNELS",
    "CommandOutcome",
    "CommandResult",
    "Encoder",
    "FrameDecoder",
    "Link",
    "LinkConfig",
    "LinkNotice",
    "Parser",
    "ParserStats",
    "Skipped",
    "StreamHealth",
    "StreamRequest",
    "encode",
    "frame_length",
    "load_signing_key",
    "msg_id_of",
]

# ---------------------------------------------------------------------------------------------
# Codec
# ---------------------------------------------------------------------------------------------

MAGIC_V1 = 0xFE
"""Start byte of a MAVLink 1 frame."""
MAGIC_V2 = 0xFD
"""Start byte of a MAVLink 2 frame."""

_HEADER_V1 = 6  # magic, len, seq, sysid, compid, msgid
_HEADER_V2 = 10  # magic, len, incompat, compat, seq, sysid, compid, msgid (3 bytes)
_CHECKSUM = 2
_SIGNATURE = 13
_IFLAG_SIGNED = 0x01
MAX_FRAME_LEN = _HEADER_V2 + 255 + _CHECKSUM + _SIGNATURE
"""The longest frame MAVLink allows (a signed MAVLink 2 frame with a 255-byte payload)."""

SERVO_CHANNELS = 16
"""SERVO_OUTPUT_RAW carries 16 channels; 9..16 are MAVLink 2 extension fields."""

_MAVLINK_VERSION = 3  # HEARTBEAT.mavlink_version: always 3 on the wire

_IMU_ACC_GYRO_UPDATED = (
    mavlink2.HIGHRES_IMU_UPDATED_XACC
    | mavlink2.HIGHRES_IMU_UPDATED_YACC
    | mavlink2.HIGHRES_IMU_UPDATED_ZACC
    | mavlink2.HIGHRES_IMU_UPDATED_XGYRO
    | mavlink2.HIGHRES_IMU_UPDATED_YGYRO
    | mavlink2.HIGHRES_IMU_UPDATED_ZGYRO
)

_START = re.compile(rb"[\xfd\xfe]")
_MAGICS = (MAGIC_V1, MAGIC_V2)
LATE_FRAMES = 16
"""A frame this many sequence numbers behind its sender's newest, or fewer, is counted as out of
order; further behind, as a jump forward (frames lost)."""
_MAX_SEQUENCED_SENDERS = 64
DEGRADED = {"lost": 0.05, "garbled": 0.01, "disordered": 0.05}
"""When the link reports itself ``degraded``, over :attr:`LinkConfig.quality_window_s`: the
fraction of the frames sent that were lost, the fraction of the bytes received that were not
part of a valid frame (corrupt frames and garbage), and the fraction of the frames that came
twice or out of order."""
SLOW_FRACTION = 0.4
"""A stream with no floor of its own (:attr:`StreamRequest.min_hz`) is *slow* below this fraction
of the rate asked for: asked for again (the request or its ACK may have been lost; MAVLink's ACK
does not say which stream it answers). Loss of 30 % still passes, and so does an autopilot that
sends a stream at half the ask (the fake's SERVO_OUTPUT_RAW at its 50 Hz for the 100 identify
asks): at exactly half, a busy machine's jitter measured it under 0.5 and the link asked again
every few seconds, once just after a pilot had taken the vehicle back from an excitation."""
RECOVER_FACTOR = 1.1
"""A slow stream with a floor of its own (:attr:`StreamRequest.min_hz`: the service's required
streams) is slow until it is measured at this factor times its floor (never above 95 % of the
rate asked for): a rate wavering about the floor does not flip the service in and out of ready."""
CLOCK_STEP_MAX_S = 1.0
"""Rates are measured on the autopilot's clock (each message's own ``time_boot_ms`` or
``time_usec``) over the consecutive messages whose stamps step forward by at most this: a
stamp going back (a reboot, a wrap) or jumping (a clock switched to GPS time) starts again."""
_QUALITY_MIN_FRAMES = 50  # fewer frames in a window than this: too few to judge


def _check_id(name: str, value: int) -> None:
    if not 0 <= value <= 255:
        raise ValueError(f"{name}={value}: expected an integer in 0..255")


def _stamp_s(m: object) -> float | None:
    """A message's own time on the autopilot's clock, in seconds (None: it has none)."""
    ms = getattr(m, "time_boot_ms", None)
    if ms is not None:
        return float(ms) / 1e3
    us = getattr(m, "time_usec", None)
    return None if us is None else float(us) / 1e6


def _rate_of(window: deque[tuple[float, float | None]], span_s: float) -> float:
    """The rate of the messages in ``window`` (``(arrival, stamp)``, the last ``span_s`` of
    arrivals): over the run of stamps at its end that step forward by 0 to
    :data:`CLOCK_STEP_MAX_S`, (n − 1) / their stamps' span, when that run holds 3 or more;
    else the arrivals counted over ``span_s`` (unstamped messages, a fresh reboot)."""
    n = len(window)
    if n >= 3:
        last = window[-1][1]
        i, t = n - 1, last
        while i > 0 and t is not None:
            prev = window[i - 1][1]
            if prev is None or not 0.0 <= t - prev <= CLOCK_STEP_MAX_S:
                break
            i, t = i - 1, prev
        if last is not None and t is not None and n - i >= 3 and last > t:
            return (n - i - 1) / (last - t)
    return n / span_s


def _to_pymavlink(message: Message) -> Any:
    """The pymavlink message object for one of our dataclasses."""
    match message:
        case Heartbeat():
            return mavlink2.MAVLink_heartbeat_message(
                type=message.type,
                autopilot=message.autopilot,
                base_mode=message.base_mode,
                custom_mode=message.custom_mode,
                system_status=message.system_status,
                mavlink_version=_MAVLINK_VERSION,
            )
        case Attitude():
            return mavlink2.MAVLink_attitude_message(
                time_boot_ms=message.time_boot_ms,
                roll=message.roll,
                pitch=message.pitch,
                yaw=message.yaw,
                rollspeed=message.rollspeed,
                pitchspeed=message.pitchspeed,
                yawspeed=message.yawspeed,
            )
        case LocalPositionNed():
            return mavlink2.MAVLink_local_position_ned_message(
                time_boot_ms=message.time_boot_ms,
                x=message.x,
                y=message.y,
                z=message.z,
                vx=message.vx,
                vy=message.vy,
                vz=message.vz,
            )
        case ServoOutputRaw():
            if len(message.servo) > SERVO_CHANNELS:
                raise ValueError(
                    f"SERVO_OUTPUT_RAW.servo has {len(message.servo)} values: "
                    f"expected at most {SERVO_CHANNELS}"
                )
            servo = tuple(message.servo) + (0,) * (SERVO_CHANNELS - len(message.servo))
            return mavlink2.MAVLink_servo_output_raw_message(message.time_usec, message.port, *servo)
        case PositionTargetLocalNed():
            return mavlink2.MAVLink_position_target_local_ned_message(
                time_boot_ms=message.time_boot_ms,
                coordinate_frame=message.coordinate_frame,
                type_mask=message.type_mask,
                x=message.x,
                y=message.y,
                z=message.z,
                vx=message.vx,
                vy=message.vy,
                vz=message.vz,
                afx=0.0,
                afy=0.0,
                afz=0.0,
                yaw=0.0,
                yaw_rate=0.0,
            )
        case HighresImu():
            return mavlink2.MAVLink_highres_imu_message(
                time_usec=message.time_usec,
                xacc=message.xacc,
                yacc=message.yacc,
                zacc=message.zacc,
                xgyro=message.xgyro,
                ygyro=message.ygyro,
                zgyro=message.zgyro,
                xmag=0.0,
                ymag=0.0,
                zmag=0.0,
                abs_pressure=0.0,
                diff_pressure=0.0,
                pressure_alt=0.0,
                temperature=0.0,
                fields_updated=_IMU_ACC_GYRO_UPDATED,
            )
        case CommandLong():
            return mavlink2.MAVLink_command_long_message(
                message.target_system, message.target_component, message.command,
                message.confirmation, *message.params)
        case CommandAck():
            return mavlink2.MAVLink_command_ack_message(
                message.command, message.result, message.progress, message.result_param2,
                message.target_system, message.target_component)
        case StatusText():
            text = message.text.encode("utf-8", "replace")[:STATUSTEXT_MAX]
            return mavlink2.MAVLink_statustext_message(message.severity, text, 0, 0)
        case SetPositionTargetLocalNed():
            return mavlink2.MAVLink_set_position_target_local_ned_message(
                message.time_boot_ms, message.target_system, message.target_component,
                message.coordinate_frame, message.type_mask, message.x, message.y, message.z,
                message.vx, message.vy, message.vz, 0.0, 0.0, 0.0, message.yaw, 0.0)
        case ParamValue():
            return mavlink2.MAVLink_param_value_message(
                _param_id(message.param_id), message.param_value, message.param_type,
                message.param_count, message.param_index)
        case ParamRequestList():
            return mavlink2.MAVLink_param_request_list_message(message.target_system,
                                                               message.target_component)
        case ParamRequestRead():
            return mavlink2.MAVLink_param_request_read_message(
                message.target_system, message.target_component, _param_id(message.param_id),
                message.param_index)
        case ParamSet():
            return mavlink2.MAVLink_param_set_message(
                message.target_system, message.target_component, _param_id(message.param_id),
                message.param_value, message.param_type)
        case PidTuning():
            return ardupilotmega.MAVLink_pid_tuning_message(
                message.axis, message.desired, message.achieved, message.ff, message.p,
                message.i, message.d, 0.0, 0.0)
        case _:
            assert_never(message)


def _param_id(name: str) -> bytes:
    """A parameter name on the wire: up to 16 ASCII characters (ValueError otherwise)."""
    try:
        raw = name.encode("ascii")
    except UnicodeEncodeError:
        raise ValueError(f"param_id {name!r}: expected ASCII characters") from None
    if len(raw) > PARAM_ID_MAX or b"\x00" in raw:
        raise ValueError(f"param_id {name!r}: expected at most {PARAM_ID_MAX} characters, no NUL")
    return raw


def _param_name(raw: bytes | str) -> str:
    """A parameter name off the wire: up to its first NUL, as pymavlink decodes it."""
    if isinstance(raw, str):
        return raw.split("\x00", 1)[0]
    return raw.split(b"\x00", 1)[0].decode("ascii", errors="replace")


def _from_pymavlink(msg: Any) -> Message | None:
    """Our dataclass for a decoded pymavlink message, or None for a message we do not model."""
    msg_id = msg.get_msgId()
    if msg_id == MSG_ID_HIGHRES_IMU:
        if getattr(msg, "id", 0):  # a second or third IMU: only the primary one is a stream
            return None
        return HighresImu(msg.time_usec, msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro)
    if msg_id == MSG_ID_ATTITUDE:
        return Attitude(
            msg.time_boot_ms, msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed
        )
    if msg_id == MSG_ID_LOCAL_POSITION_NED:
        return LocalPositionNed(msg.time_boot_ms, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
    if msg_id == MSG_ID_SERVO_OUTPUT_RAW:
        servo = tuple(getattr(msg, f"servo{i}_raw") for i in range(1, SERVO_CHANNELS + 1))
        return ServoOutputRaw(msg.time_usec, msg.port, servo)
    if msg_id == MSG_ID_POSITION_TARGET_LOCAL_NED:
        return PositionTargetLocalNed(
            msg.time_boot_ms,
            msg.coordinate_frame,
            msg.type_mask,
            msg.x,
            msg.y,
            msg.z,
            msg.vx,
            msg.vy,
            msg.vz,
        )
    if msg_id == MSG_ID_HEARTBEAT:
        return Heartbeat(msg.type, msg.autopilot, msg.base_mode, msg.custom_mode, msg.system_status)
    if msg_id == MSG_ID_COMMAND_LONG:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        return CommandLong(msg.target_system, msg.target_component, msg.command, msg.confirmation,
                           params)
    if msg_id == MSG_ID_COMMAND_ACK:
        return CommandAck(msg.command, msg.result, getattr(msg, "progress", 0) or 0,
                          getattr(msg, "result_param2", 0) or 0, getattr(msg, "target_system", 0) or 0,
                          getattr(msg, "target_component", 0) or 0)
    if msg_id == MSG_ID_STATUSTEXT:
        raw = msg.text
        text = raw.decode("utf-8", "replace") if isinstance(raw, bytes | bytearray) else str(raw)
        return StatusText(msg.severity, text.split("\x00", 1)[0])
    if msg_id == MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
        return SetPositionTargetLocalNed(msg.time_boot_ms, msg.target_system, msg.target_component,
                                         msg.coordinate_frame, msg.type_mask, msg.x, msg.y, msg.z,
                                         msg.vx, msg.vy, msg.vz, msg.yaw)
    if msg_id == MSG_ID_PID_TUNING:
        return PidTuning(msg.axis, msg.desired, msg.achieved, msg.FF, msg.P, msg.I, msg.D)
    if msg_id == MSG_ID_PARAM_VALUE:
        return ParamValue(_param_name(msg.param_id), msg.param_value, msg.param_type, msg.param_count,
                          msg.param_index)
    if msg_id == MSG_ID_PARAM_REQUEST_LIST:
        return ParamRequestList(msg.target_system, msg.target_component)
    if msg_id == MSG_ID_PARAM_REQUEST_READ:
        return ParamRequestRead(msg.target_system, msg.target_component, _param_name(msg.param_id),
                                msg.param_index)
    if msg_id == MSG_ID_PARAM_SET:
        return ParamSet(msg.target_system, msg.target_component, _param_name(msg.param_id),
                        msg.param_value, msg.param_type)
    return None


def _pack(mav: Any, message: Message, seq: int) -> bytes:
    mav.seq = seq
    try:
        return bytes(_to_pymavlink(message).pack(mav))
    except struct.error as exc:
        raise ValueError(f"cannot encode {message!r}: a field does not fit its wire type ({exc})") from exc


def encode(message: Message, *, system_id: int, component_id: int, seq: int) -> bytes:
    """One MAVLink 2 frame carrying ``message``, sent as ``(system_id, component_id)``.

    ``seq`` is the frame's sequence number (0..255). SERVO_OUTPUT_RAW takes up to 16 servo
    values (the rest are sent as 0); the fields we do not model (HIGHRES_IMU's magnetometer,
    pressures and temperature, POSITION_TARGET_LOCAL_NED's accelerations and yaw) are sent as 0,
    and HIGHRES_IMU's ``fields_updated`` marks the accelerometer and gyro fields.

    Raises ValueError when an id is outside 0..255 or a field does not fit its wire type.
    """
    _check_id("system_id", system_id)
    _check_id("component_id", component_id)
    _check_id("seq", seq)
    mav = mavlink2.MAVLink(file=None, srcSystem=system_id, srcComponent=component_id)
    return _pack(mav, message, seq)


class Encoder:
    """Encodes messages from one sender, numbering its frames 0, 1, ..., 255, 0, ...

    MAVLink keeps one sequence counter per (system, component); use one Encoder per sender.
    """

    def __init__(self, system_id: int, component_id: int, *, signing_key: bytes | None = None,
                 link_id: int = 0) -> None:
        _check_id("system_id", system_id)
        _check_id("component_id", component_id)
        self._mav = mavlink2.MAVLink(file=None, srcSystem=system_id, srcComponent=component_id)
        self._seq = 0
        if signing_key is not None:
            _setup_signing(self._mav, signing_key)
            self._mav.signing.sign_outgoing = True
            self._mav.signing.link_id = link_id

    @property
    def system_id(self) -> int:
        """The sender's system id."""
        return int(self._mav.srcSystem)

    @property
    def component_id(self) -> int:
        """The sender's component id."""
        return int(self._mav.srcComponent)

    @property
    def seq(self) -> int:
        """The sequence number the next frame will carry."""
        return self._seq

    def encode(self, message: Message) -> bytes:
        """One MAVLink 2 frame carrying ``message``, with the next sequence number."""
        frame = _pack(self._mav, message, self._seq)
        self._seq = (self._seq + 1) % 256
        return frame


def frame_length(buf: bytes | bytearray, start: int = 0) -> int | None:
    """Total length in bytes of the frame whose start byte is ``buf[start]``.

    None when ``buf`` does not yet hold enough of the header to tell. ``buf[start]`` must be
    :data:`MAGIC_V1` or :data:`MAGIC_V2`; the length is what the header declares, so a corrupt
    header gives a wrong length that the CRC check then rejects.
    """
    if len(buf) - start < 3:
        return None
    payload = buf[start + 1]
    if buf[start] == MAGIC_V2:
        signature = _SIGNATURE if buf[start + 2] & _IFLAG_SIGNED else 0
        return _HEADER_V2 + payload + _CHECKSUM + signature
    return _HEADER_V1 + payload + _CHECKSUM


class Skipped(enum.Enum):
    """Why :meth:`FrameDecoder.decode` gave no message for a frame."""

    OTHER = "other"
    """A valid frame of a message we do not model (COMMAND_ACK, STATUSTEXT, ...)."""
    UNKNOWN_ID = "unknown_id"
    """A message id not in the common dialect: its CRC cannot be checked."""
    CORRUPT = "corrupt"
    """Failed the CRC check, or a header that no sender writes."""
    UNSIGNED = "unsigned"
    """Signing is on and the frame is unsigned, signed with another key, or replayed."""


_SIGNING_EPOCH_S = 1420070400  # 2015-01-01T00:00:00Z: the MAVLink signing timestamp's epoch


def _setup_signing(mav: Any, key: bytes) -> None:
    if len(key) != 32:
        raise ValueError(f"signing key of {len(key)} bytes; expected 32")
    import time

    mav.signing.secret_key = bytearray(key)
    # the protocol's timestamp is wall-clock time in 10 µs units (MAVLink signing spec)
    mav.signing.timestamp = max(1, int((time.time() - _SIGNING_EPOCH_S) * 100_000))


def load_signing_key(path: str) -> bytes:
    """The 32-byte MAVLink 2 signing key in a key file: 64 hex digits, or a passphrase (its
    SHA-256, as MAVProxy's ``signing setup`` makes it); :class:`LinkError` naming the file."""
    import hashlib
    from pathlib import Path

    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise LinkError(f"signing key file {path}: {exc.strerror or exc}") from exc
    text = raw.strip()
    if not text:
        raise LinkError(f"signing key file {path}: empty; expected 64 hex digits or a passphrase")
    if len(raw) == 32 and not text.isascii():
        return raw
    if re.fullmatch(rb"[0-9a-fA-F]{64}", text):
        return bytes.fromhex(text.decode())
    return hashlib.sha256(text).digest()


def _fast(msg_id: int, names: Sequence[str], make: Any, dialect: Any = mavlink2) -> tuple[Any, bytes, Any]:
    """(struct, CRC extra as one byte, tuple → message) for one message, from pymavlink's own tables: its
    struct (wire order, zero-padded extensions) and the wire index of each named field."""
    cls = dialect.mavlink_map[msg_id]
    assert sum(cls.lengths) == len(cls.lengths), f"message {msg_id} has arrays"
    pick = operator.itemgetter(*(cls.orders[cls.fieldnames.index(n)] for n in names))
    return cls.unpacker, bytes((cls.crc_extra,)), lambda t: make(pick(t))


def _imu(v: tuple[Any, ...]) -> Message | None:
    if v[7]:  # a second or third IMU (id > 0): only the primary one is a stream
        return None
    return HighresImu(v[0], v[1], v[2], v[3], v[4], v[5], v[6])


_FAST: dict[int, tuple[Any, bytes, Any]] = {
    MSG_ID_HEARTBEAT: _fast(MSG_ID_HEARTBEAT, (
        "type", "autopilot", "base_mode", "custom_mode", "system_status"), lambda v: Heartbeat(*v)),
    MSG_ID_ATTITUDE: _fast(MSG_ID_ATTITUDE, (
        "time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"),
        lambda v: Attitude(*v)),
    MSG_ID_LOCAL_POSITION_NED: _fast(MSG_ID_LOCAL_POSITION_NED, (
        "time_boot_ms", "x", "y", "z", "vx", "vy", "vz"), lambda v: LocalPositionNed(*v)),
    MSG_ID_HIGHRES_IMU: _fast(MSG_ID_HIGHRES_IMU, (
        "time_usec", "xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro", "id"), _imu),
    MSG_ID_SERVO_OUTPUT_RAW: _fast(MSG_ID_SERVO_OUTPUT_RAW, (
        "time_usec", "port", *(f"servo{i}_raw" for i in range(1, SERVO_CHANNELS + 1))),
        lambda v: ServoOutputRaw(v[0], v[1], v[2:])),
    MSG_ID_POSITION_TARGET_LOCAL_NED: _fast(MSG_ID_POSITION_TARGET_LOCAL_NED, (
        "time_boot_ms", "coordinate_frame", "type_mask", "x", "y", "z", "vx", "vy", "vz"),
        lambda v: PositionTargetLocalNed(*v)),
    MSG_ID_COMMAND_ACK: _fast(MSG_ID_COMMAND_ACK, (
        "command", "result", "progress", "result_param2", "target_system", "target_component"),
        lambda v: CommandAck(*v)),
    MSG_ID_PARAM_VALUE: _fast(MSG_ID_PARAM_VALUE, (
        "param_id", "param_value", "param_type", "param_count", "param_index"),
        lambda v: ParamValue(_param_name(v[0]), v[1], v[2], v[3], v[4])),
    # ArduPilot's dialect, decoded here only (not by the common dialect's MAVLink.decode, so a
    # signed PID_TUNING counts as unknown): what `companion identify` reads the controllers' output from
    MSG_ID_PID_TUNING: _fast(MSG_ID_PID_TUNING, ("axis", "desired", "achieved", "FF", "P", "I", "D"),
                             lambda v: PidTuning(*v), ardupilotmega),
}
"""The telemetry stream messages (and COMMAND_ACK, and PARAM_VALUE: a parameter list comes
as a burst of a thousand or more), decoded without pymavlink's message objects:
the same CRC, the same struct and field order (from pymavlink's tables), the same zero-padding
of a truncated MAVLink 2 payload (``test_fast_decode_equals_pymavlink``)."""
_CRC = mavlink2.mcrf4xx


def _frame_msg_id(frame: bytes | bytearray) -> int | None:
    """The message id in a frame's header (None when the frame is too short for one)."""
    if frame[0] == MAGIC_V2 and len(frame) >= _HEADER_V2:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    if frame[0] == MAGIC_V1 and len(frame) >= _HEADER_V1:
        return frame[5]
    return None


class FrameDecoder:
    """Decodes one complete frame (exactly :func:`frame_length` bytes) into a message.

    With a ``signing_key``, only MAVLink 2 frames signed with that key (and a timestamp newer
    than the sender's last) are accepted; every other frame is :attr:`Skipped.UNSIGNED`.
    """

    def __init__(self, *, signing_key: bytes | None = None, fast: bool = True) -> None:
        self._mav = mavlink2.MAVLink(file=None)
        if signing_key is not None:
            _setup_signing(self._mav, signing_key)
        # ArduPilot's dialect, for its unsigned PID_TUNING only (the fast path's twin)
        self._apm = ardupilotmega.MAVLink(file=None)
        # the fast path checks no signature: with a key, every frame goes through pymavlink
        self._fast = fast and signing_key is None and _CRC is not None

    def decode(self, frame: bytes | bytearray) -> Received | Skipped:
        """The message in ``frame`` with its sender's ids, or why there is none. Never raises."""
        if len(frame) < 3 or (frame[0] == MAGIC_V2 and frame[2] & ~_IFLAG_SIGNED):
            return Skipped.CORRUPT
        if self._fast:
            got = self._decode_fast(frame)
            if got is not None:
                return got
        signing = self._mav.signing
        stream = None
        if signing.secret_key is not None and frame[0] == MAGIC_V2 and frame[2] & _IFLAG_SIGNED \
                and len(frame) >= _HEADER_V2 + _CHECKSUM + _SIGNATURE:
            stream = (frame[-13], frame[5], frame[6])  # (link id, system, component)
            before = signing.stream_timestamps.get(stream)
        mav = self._mav
        if stream is None and _frame_msg_id(frame) == MSG_ID_PID_TUNING \
                and not (frame[0] == MAGIC_V2 and frame[2] & _IFLAG_SIGNED):
            mav = self._apm
        try:
            msg = mav.decode(bytearray(frame))
        except (mavlink2.MAVError, ardupilotmega.MAVError) as exc:
            if stream is not None:
                # pymavlink moves the stream's timestamp before it checks the signature: a forged
                # frame with a future timestamp would then lock the real sender out. Undo it.
                if before is None:
                    signing.stream_timestamps.pop(stream, None)
                else:
                    signing.stream_timestamps[stream] = before
            return Skipped.UNSIGNED if "signature" in str(exc) else Skipped.CORRUPT
        except struct.error:
            return Skipped.CORRUPT
        if msg.get_msgId() == mavlink2.MAVLINK_MSG_ID_UNKNOWN:
            return Skipped.UNKNOWN_ID
        message = _from_pymavlink(msg)
        if message is None:
            return Skipped.OTHER
        return Received(msg.get_srcSystem(), msg.get_srcComponent(), message)

    @staticmethod
    def _decode_fast(frame: bytes | bytearray) -> Received | Skipped | None:
        """:meth:`decode` for an unsigned frame of a :data:`_FAST` message; None: not one."""
        if frame[0] == MAGIC_V2:
            if frame[2] or len(frame) < _HEADER_V2 + _CHECKSUM:
                return None  # signed: pymavlink (it strips or checks the signature)
            hl, msg_id, src = _HEADER_V2, frame[7] | frame[8] << 8 | frame[9] << 16, frame[5:7]
        elif frame[0] == MAGIC_V1 and len(frame) >= _HEADER_V1 + _CHECKSUM:
            hl, msg_id, src = _HEADER_V1, frame[5], frame[3:5]
        else:
            return None
        spec = _FAST.get(msg_id)
        if spec is None:
            return None
        unpacker, extra, make = spec
        end = len(frame) - _CHECKSUM
        if frame[1] != end - hl:
            return Skipped.CORRUPT
        if _CRC(extra, _CRC(frame[1:end], 0xFFFF)) != frame[end] | frame[end + 1] << 8:
            return Skipped.CORRUPT
        size = unpacker.size
        if end - hl >= size:
            values = unpacker.unpack_from(frame, hl)
        else:  # MAVLink 2 drops trailing zeros
            values = unpacker.unpack(bytes(frame[hl:end]) + bytes(size - (end - hl)))
        message = make(values)
        if message is None:
            return Skipped.OTHER
        return Received(src[0], src[1], message)


@dataclass(frozen=True, slots=True)
class ParserStats:
    """What a :class:`Parser` has seen so far.

    ``frames`` counts every frame accepted (``messages + other + unknown_id``); ``corrupt``
    counts frames that failed the CRC check; ``garbage_bytes`` counts every byte that was not
    part of an accepted frame, the bytes of corrupt frames included. ``lost``,
    ``duplicates`` and ``out_of_order`` are estimated from each sender's sequence numbers
    (checked frames only): a gap counts as lost, the same number twice in a row as a
    duplicate, a number up to :data:`LATE_FRAMES` behind the newest as out of order (and no
    longer lost). A gap of more than 255 frames is seen modulo 256; a sender that restarts its
    numbering (a reboot) may count one gap.
    """

    frames: int = 0
    messages: int = 0
    other: int = 0
    unknown_id: int = 0
    corrupt: int = 0
    garbage_bytes: int = 0
    unsigned: int = 0
    lost: int = 0
    duplicates: int = 0
    out_of_order: int = 0


class Parser:
    """Turns a MAVLink byte stream, fed in chunks of any size, into :class:`Received` messages.

    MAVLink 1 and 2 frames may be mixed. Garbage, corrupt and truncated frames and messages we
    do not model are skipped and counted in :attr:`stats`; :meth:`feed` never raises on bad
    input. A frame split across calls is kept until the rest arrives (at most
    :data:`MAX_FRAME_LEN` bytes are held back), unless a complete valid frame follows inside
    its declared length, which shows that its start byte was noise.

    Speed, measured on one core (Python 3.11, pymavlink 2.4.50 with fastcrc): about 180,000
    messages/s for a stream of the six modelled messages fed 4 KiB at a time, with the telemetry
    messages decoded by :data:`_FAST`; 90,000 to 105,000 through ``MAVLink.decode`` alone (see
    ``test_parse_speed`` in tests/test_link_codec.py).
    """

    def __init__(self, *, signing_key: bytes | None = None) -> None:
        self._decoder = FrameDecoder(signing_key=signing_key)
        # the look-ahead for a valid frame checks CRCs only: a signature is checked once, when
        # the frame is decoded (a second check would see a replayed timestamp)
        self._probe = FrameDecoder() if signing_key is not None else self._decoder
        self._unsigned = 0
        self._buf = bytearray()
        self._offset = 0  # stream position of self._buf[0]
        self._corrupt_until = 0  # stream position where the last corrupt frame ended
        self._messages = 0
        self._other = 0
        self._unknown_id = 0
        self._corrupt = 0
        self._garbage = 0
        self._fed = 0
        self._last_seq: dict[tuple[int, int], int] = {}  # sender → newest sequence number
        self._lost = 0
        self._duplicates = 0
        self._out_of_order = 0
        #: set to a list to collect the bytes of every accepted frame (``companion record``)
        self.frames: list[bytes] | None = None
        # a datagram that is one whole frame skips the search (decoding it twice, where it is
        # not a message, is harmless only without signing: a signature check moves its clock)
        self._whole_frames = signing_key is None

    @property
    def stats(self) -> ParserStats:
        """Counts since the parser was created."""
        return ParserStats(
            frames=self._messages + self._other + self._unknown_id,
            messages=self._messages,
            other=self._other,
            unknown_id=self._unknown_id,
            corrupt=self._corrupt,
            garbage_bytes=self._garbage,
            unsigned=self._unsigned,
            lost=self._lost,
            duplicates=self._duplicates,
            out_of_order=self._out_of_order,
        )

    @property
    def buffered(self) -> int:
        """Bytes held back, waiting for the rest of a frame."""
        return len(self._buf)

    @property
    def bytes_fed(self) -> int:
        """Bytes fed so far (what :attr:`ParserStats.garbage_bytes` is a part of)."""
        return self._fed

    def feed(self, data: bytes | bytearray | memoryview, *, sequence: bool = True) -> list[Received]:
        """Add ``data`` to the stream and return the messages completed by it, in order.

        ``sequence=False``: leave these frames out of the sequence counts (``lost``,
        ``duplicates``, ``out_of_order``): bytes from someone who may claim a sender's ids."""
        buf = self._buf
        if not buf and self._whole_frames:
            got = self._one_frame(data, sequence)
            if got is not None:
                return got
        buf += data
        self._fed += len(data)
        n = len(buf)
        out: list[Received] = []
        pos = 0
        while True:
            found = _START.search(buf, pos)
            if found is None:
                self._garbage += n - pos
                pos = n
                break
            self._garbage += found.start() - pos
            pos = found.start()
            length = frame_length(buf, pos)
            if length is None or pos + length > n:
                if self._valid_frame_after(buf, pos + 1):
                    # A complete valid frame inside this one's declared span: this start byte
                    # is noise (or its length byte is corrupt), so do not hold the frame back.
                    self._garbage += 1
                    pos += 1
                    continue
                break  # wait for the rest of the frame
            end = pos + length
            result = self._decoder.decode(buf[pos:end])
            if isinstance(result, Received):
                out.append(result)
                self._messages += 1
                if sequence:
                    self._sequence(buf, pos)
                if self.frames is not None:
                    self.frames.append(bytes(buf[pos:end]))
            elif result is Skipped.OTHER:
                self._other += 1
                if sequence:
                    self._sequence(buf, pos)
                if self.frames is not None:
                    self.frames.append(bytes(buf[pos:end]))
            elif result is Skipped.UNSIGNED:
                self._unsigned += 1
                self._garbage += end - pos
            elif result is Skipped.UNKNOWN_ID and end == n:
                break  # trusted only if a start byte follows: decide when the next byte comes
            elif result is Skipped.UNKNOWN_ID and buf[end] in (MAGIC_V1, MAGIC_V2):
                self._unknown_id += 1
                if self.frames is not None:
                    self.frames.append(bytes(buf[pos:end]))
            else:
                # Corrupt, or an unknown id followed by garbage. Resume one byte later, and count
                # a corrupt frame once, not again for each start byte inside it.
                if result is Skipped.CORRUPT and self._offset + pos >= self._corrupt_until:
                    self._corrupt += 1
                    self._corrupt_until = self._offset + end
                self._garbage += 1
                pos += 1
                continue
            self._corrupt_until = 0
            pos = end
        del buf[:pos]
        self._offset += pos
        return out

    def _one_frame(self, data: bytes | bytearray | memoryview, sequence: bool) -> list[Received] | None:
        """:meth:`feed` for ``data`` that is exactly one frame of a message, with nothing held
        back (a UDP datagram from an autopilot: one frame each); None: anything else, which
        the general loop then handles. The same counts, sequence and tap as the loop."""
        n = len(data)
        if n < _HEADER_V1 + _CHECKSUM or data[0] not in _MAGICS:
            return None
        frame = data if isinstance(data, bytes) else bytes(data)
        if frame_length(frame, 0) != n:
            return None
        result = self._decoder.decode(frame)
        if isinstance(result, Received):
            self._messages += 1
            out = [result]
        elif result is Skipped.OTHER:
            self._other += 1
            out = []
        else:
            return None  # corrupt, unknown or unsigned: counted (and decoded again) by the loop
        self._fed += n
        self._corrupt_until = 0
        if sequence:
            self._sequence(frame, 0)
        if self.frames is not None:
            self.frames.append(frame)
        self._offset += n
        return out

    def _sequence(self, buf: bytes | bytearray, pos: int) -> None:
        """Count a gap, a duplicate or a late frame in the sequence of the frame at ``pos``."""
        if buf[pos] == MAGIC_V2:
            seq, key = buf[pos + 4], (buf[pos + 5], buf[pos + 6])
        else:
            seq, key = buf[pos + 2], (buf[pos + 3], buf[pos + 4])
        last = self._last_seq.get(key)
        if last is None:
            if len(self._last_seq) < _MAX_SEQUENCED_SENDERS:
                self._last_seq[key] = seq
            return
        behind = (last - seq) % 256
        if behind == 0:
            self._duplicates += 1
        elif behind <= LATE_FRAMES:
            self._out_of_order += 1
            if self._lost:
                self._lost -= 1  # counted as lost when the frame after it came first
        else:
            self._lost += (seq - last - 1) % 256
            self._last_seq[key] = seq

    def _valid_frame_after(self, buf: bytearray, pos: int) -> bool:
        """Whether a complete frame with a valid CRC starts at or after ``pos`` in ``buf``."""
        while (found := _START.search(buf, pos)) is not None:
            start = found.start()
            length = frame_length(buf, start)
            if length is not None and start + length <= len(buf):
                result = self._probe.decode(buf[start : start + length])
                if isinstance(result, Received) or result is Skipped.OTHER:
                    return True
            pos = start + 1
        return False


# ---------------------------------------------------------------------------------------------
# The live link: identity, binding, streams, the command protocol
# ---------------------------------------------------------------------------------------------


MIN_DEFER_S = 0.003
"""A deferral of reads shorter than this is not worth its two system calls and timer."""
MAX_DEFER_S = 0.1
"""The longest :meth:`Link.defer_reads` lets the socket fill (100 ms: some 55 datagrams at
250/50/250 Hz, well inside the receive buffer)."""


class CommandResult(enum.Enum):
    """How a command ended: the autopilot's MAV_RESULT, or why there was none."""

    ACCEPTED = "accepted"
    TEMPORARILY_REJECTED = "temporarily_rejected"
    DENIED = "denied"
    UNSUPPORTED = "unsupported"
    FAILED = "failed"
    CANCELLED = "cancelled"
    IN_PROGRESS = "in_progress"  # still IN_PROGRESS when the wait ran out
    TIMED_OUT = "timed_out"  # no COMMAND_ACK after every retry
    NOT_BOUND = "not_bound"  # no autopilot to send it to yet

    @property
    def ok(self) -> bool:
        return self is CommandResult.ACCEPTED


_MAV_RESULTS = {
    MAV_RESULT_ACCEPTED: CommandResult.ACCEPTED,
    MAV_RESULT_TEMPORARILY_REJECTED: CommandResult.TEMPORARILY_REJECTED,
    MAV_RESULT_DENIED: CommandResult.DENIED,
    MAV_RESULT_UNSUPPORTED: CommandResult.UNSUPPORTED,
    MAV_RESULT_FAILED: CommandResult.FAILED,
    MAV_RESULT_CANCELLED: CommandResult.CANCELLED,
}


@dataclass(frozen=True, slots=True)
class CommandOutcome:
    """A command's end: the result, how many times it was sent, and how long it took."""

    command: int
    result: CommandResult
    attempts: int
    elapsed_s: float
    progress: int = 0  # the last IN_PROGRESS percentage (0 when none)
    result_param2: int = 0

    @property
    def ok(self) -> bool:
        return self.result.ok

    def describe(self) -> dict[str, object]:
        """JSON-ready, for the event log."""
        return {"command": self.command, "result": self.result.value, "attempts": self.attempts,
                "elapsed_s": round(self.elapsed_s, 4), "progress": self.progress}


@dataclass(frozen=True, slots=True)
class StreamRequest:
    """A stream the link asks for: a message id and the rate; ``required`` streams are reported
    when they never come, optional ones once, as not available."""

    msg_id: int
    name: str
    rate_hz: float
    required: bool = True
    min_hz: float | None = None  # the least rate the consumer can use; None: SLOW_FRACTION of rate_hz

    @property
    def floor_hz(self) -> float:
        """Under this measured rate the stream is slow (asked for again; a required one blocks
        a release)."""
        return self.min_hz if self.min_hz is not None else SLOW_FRACTION * self.rate_hz

    @property
    def recover_hz(self) -> float:
        """A slow stream is no longer slow at this measured rate: :data:`RECOVER_FACTOR` of a
        floor of its own (``min_hz``); the floor itself otherwise (no hysteresis: an autopilot
        that caps a stream near the floor would be asked again for ever)."""
        if self.min_hz is None:
            return self.floor_hz
        return min(RECOVER_FACTOR * self.floor_hz, max(self.floor_hz, 0.95 * self.rate_hz))


@dataclass(frozen=True, slots=True)
class LinkConfig:
    """The link's settings (validated at construction)."""

    connection: str
    system_id: int = 1
    component_id: int = MAV_COMP_ID_ONBOARD_COMPUTER
    target_system: int | None = None  # None: bind to the first autopilot heartbeat
    target_component: int | None = None
    streams: tuple[StreamRequest, ...] = ()
    heartbeat_s: float = 1.0
    command_timeout_s: float = 1.0  # per attempt
    command_retries: int = 3  # resends after the first attempt
    in_progress_timeout_s: float = 5.0  # how long to wait on IN_PROGRESS before giving up
    stream_check_s: float = 1.0
    stream_grace_s: float = 3.0  # after a request, before the rate is judged
    stream_missing_s: float = 5.0  # a required stream silent this long is reported
    lost_after_s: float = 2.0  # no message from the autopilot this long: link lost
    quality_window_s: float = 5.0  # frames lost, garbled, duplicated or reordered, judged over this
    queue: int = 20000  # received messages waiting for the consumer
    signing_key: bytes | None = field(default=None, repr=False)  # MAVLink 2 signing: sign, reject unsigned

    def __post_init__(self) -> None:
        _check_id("system_id", self.system_id)
        _check_id("component_id", self.component_id)
        for name in ("target_system", "target_component"):
            v = getattr(self, name)
            if v is not None:
                _check_id(name, v)
        for name in ("heartbeat_s", "command_timeout_s", "in_progress_timeout_s", "stream_check_s",
                     "stream_grace_s", "stream_missing_s", "lost_after_s", "quality_window_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v > 0 and v < 3600):
                raise ValueError(f"{name}={v!r}: expected seconds in (0, 3600)")
        if not 0 <= self.command_retries <= 20:
            raise ValueError(f"command_retries={self.command_retries}: expected 0..20")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError(f"signing_key of {len(self.signing_key)} bytes: expected 32")


@dataclass(frozen=True, slots=True)
class LinkNotice:
    """Something the link noticed: ``kind`` is one of ``bound``, ``lost``, ``restored``,
    ``stream_missing``, ``stream_restored``, ``stream_unavailable``, ``rate_requested``,
    ``transport_closed``, ``transport_reopened``, ``other_sender``, ``degraded`` (frames lost,
    garbled, duplicated or out of order beyond :data:`DEGRADED`, with the figures) and
    ``clean`` (below half of each for a whole ``quality_window_s`` again)."""

    kind: str
    detail: dict[str, object]


@dataclass
class StreamHealth:
    """What the link measures of one stream."""

    request: StreamRequest
    rate_hz: float = 0.0  # measured over the last window, on the autopilot's clock where stamped
    slow: bool = True  # under its floor (and not yet back above RECOVER_FACTOR of it)
    last_mono: float | None = None  # monotonic time of the last message
    requests: int = 0  # SET_MESSAGE_INTERVAL sent
    requested_mono: float | None = None
    missing: bool = False
    count: int = 0


class Link:
    """One MAVLink link to one autopilot, as an async context manager.

    Entering opens the transport (or takes the one given: a :func:`~companion.transport.pipe`
    end in tests, the fake autopilot's socket...) and starts one background task running a
    TaskGroup: the reader (bytes → :class:`Parser` → binding → the message queue and the
    pending commands), the 1 Hz HEARTBEAT as an onboard controller, and the stream watcher
    (asks for each stream with MAV_CMD_SET_MESSAGE_INTERVAL, measures the rate it gets, asks
    again when it falls away, reports a stream that never comes). Leaving cancels it and
    closes the transport.

    Consumers read :meth:`messages` (the bound autopilot's messages, in arrival order, with
    the monotonic arrival time) and :attr:`notices`; they send with :meth:`command` (the
    MAVLink command protocol) and :meth:`send`. A consumer that must see each message as soon
    as it arrives gives a :meth:`listen` callback instead of reading :meth:`messages`: over UDP
    the datagrams are then parsed and handed to it in the event loop's read callback, with no
    task switch in between (what the service's detection path does).
    """

    def __init__(self, config: LinkConfig, transport: Transport | None = None) -> None:
        self.config = config
        self._transport = transport
        self._own_transport = transport is None
        self._encoder = Encoder(config.system_id, config.component_id, signing_key=config.signing_key)
        self.parser = Parser(signing_key=config.signing_key)
        self._queue: asyncio.Queue[tuple[float, Received]] = asyncio.Queue(config.queue)
        self.notices: asyncio.Queue[LinkNotice] = asyncio.Queue(1000)
        self.dropped = 0  # messages dropped because the consumer fell behind
        self.notices_dropped = 0
        self.ignored = 0  # messages from other senders
        self.unbound = 0  # messages before an autopilot heartbeat bound the link
        self.target: tuple[int, int] | None = (
            (config.target_system, config.target_component if config.target_component is not None else 1)
            if config.target_system is not None else None)
        self._bind_component_open = config.target_component is None
        self.heartbeat: Heartbeat | None = None
        self.heartbeat_mono: float | None = None
        self.last_rx_mono: float | None = None
        self.connected = False  # messages from the autopilot within lost_after_s
        self.streams = {s.msg_id: StreamHealth(s) for s in config.streams}
        self._pending: dict[int, asyncio.Future[CommandAck]] = {}
        self._locks: dict[int, asyncio.Lock] = {}
        self._task: asyncio.Task[None] | None = None
        # each stream's messages over the last rate_span_s (the measured rate): (arrival on the
        # monotonic clock, the message's own stamp in seconds on the autopilot's clock or None)
        self._window: dict[int, deque[tuple[float, float | None]]] = {
            s.msg_id: deque() for s in config.streams}
        self._other_senders: set[tuple[int, int, object]] = set()  # (system, component, address)
        self._peer: object = None  # UDP: the bound autopilot's address (None: not known yet, or lost)
        self.tap: list[bytes] | None = None
        #: set to a list to collect every frame sent (the same list as :attr:`tap`: one record
        #: of both ways, in order)
        self.tap_sent: list[bytes] | None = None
        self._param_fetch: _ParamFetch | None = None
        self._param_lock = asyncio.Lock()
        self._listener: Callable[[list[tuple[float, Received]]], None] | None = None
        self._batch: list[tuple[float, Received]] = []
        self._sink_error: asyncio.Future[None] | None = None
        self._failure_raised = False  # join() has raised the link's failure
        self._backoff = 0.5  # seconds before reopening a closed transport (doubles, to 10 s)
        self._wake = asyncio.Event()
        self.sent = 0
        self.send_failures = 0
        self.degraded = False  # see DEGRADED
        # (mono, parser stats, bytes fed, datagrams the kernel dropped at our socket or None)
        self._quality: deque[tuple[float, ParserStats, int, int | None]] = deque()

    # -- lifecycle --------------------------------------------------------------------------

    async def __aenter__(self) -> Link:
        if self._transport is None:
            self._transport = await open_transport(self.config.connection)
        self._task = asyncio.create_task(self._run(), name=f"link {self.config.connection}")
        return self

    async def __aexit__(self, exc_type: object, *exc: object) -> None:
        try:
            if self._task is not None:
                self._task.cancel()
                try:
                    await self._task
                except asyncio.CancelledError:
                    pass
                except Exception:
                    # the link failed: raise it here unless join() raised it already or the
                    # block is leaving with an exception of its own (that one goes on)
                    if not self._failure_raised and exc_type is None:
                        raise
        finally:
            if self._transport is not None and self._own_transport:
                await self._transport.close()
            for fut in self._pending.values():
                if not fut.done():
                    fut.cancel()

    @property
    def transport(self) -> Transport:
        assert self._transport is not None, "use the Link inside `async with`"
        return self._transport

    def listen(self, callback: Callable[[list[tuple[float, Received]]], None] | None) -> None:
        """Hand the bound autopilot's messages to ``callback`` instead of the :meth:`messages`
        queue: ``(monotonic arrival, message)`` pairs, in arrival order, one call per read
        (every datagram waiting, or one stream read). It runs in the event loop and must not
        block; what it raises stops the link (:meth:`join` raises it). ``None``: the queue again.
        """
        self._listener = callback

    async def join(self) -> None:
        """Wait until the link's background work ends (it does not, until the link is left or
        fails); raise what made it fail: a listener's exception, a transport that closed."""
        assert self._task is not None, "use the Link inside `async with`"
        await asyncio.wait({self._task})
        exc = self._task.exception() if not self._task.cancelled() else None
        while isinstance(exc, BaseExceptionGroup) and len(exc.exceptions) == 1:
            exc = exc.exceptions[0]
        if exc is not None:
            self._failure_raised = True
            raise exc

    async def _run(self) -> None:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._reader(), name="link reader")
            tg.create_task(self._heartbeats(), name="link heartbeat")
            tg.create_task(self._watch(), name="link streams")

    # -- receiving --------------------------------------------------------------------------

    async def messages(self) -> AsyncIterator[tuple[float, Received]]:
        """The bound autopilot's messages, ``(monotonic arrival, message)``, forever."""
        while True:
            yield await self._queue.get()

    @property
    def queued(self) -> int:
        """Messages received and not yet taken by the consumer."""
        return self._queue.qsize()

    def pending_messages(self) -> list[tuple[float, Received]]:
        """Every message waiting in the queue, without waiting (may be empty)."""
        out = []
        while not self._queue.empty():
            out.append(self._queue.get_nowait())
        return out

    async def _reader(self) -> None:
        while True:
            transport = self.transport
            try:
                if isinstance(transport, UdpTransport):
                    await self._read_datagrams(transport)
                else:
                    await self._read_stream(transport)
            except TransportClosed as exc:
                if not self._own_transport:
                    raise
                self._notice("transport_closed", {"reason": str(exc)})
                self.connected = False
                await self._reopen(self._backoff)
                self._backoff = min(self._backoff * 2, 10.0)

    async def _read_stream(self, transport: Transport) -> None:
        """Read chunks until the transport closes (TransportClosed), one task wake-up each."""
        loop = asyncio.get_running_loop()
        while True:
            data = await transport.recv()
            self._backoff = 0.5  # bytes came: the next reconnection starts from a short wait
            now = loop.time()
            self._ingest(now, data, getattr(transport, "last_from", None))
            self._flush()

    async def _read_datagrams(self, transport: UdpTransport) -> None:
        """Take the transport's datagrams in its read callback (:meth:`_datagrams`) until it
        closes or the listener raises."""
        loop = asyncio.get_running_loop()
        self._sink_error = loop.create_future()
        transport.sink = self._datagrams
        self._datagrams(transport.take_queued())
        closed = asyncio.ensure_future(transport.wait_closed())
        try:
            await asyncio.wait({self._sink_error, closed}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            transport.sink = None
            closed.cancel()
        if self._sink_error.done():
            self._sink_error.result()  # the listener's exception
        raise TransportClosed(f"{transport.description}: closed")

    def _datagrams(self, batch: list[Datagram]) -> None:
        err = self._sink_error
        if err is None or err.done():
            return
        try:
            now = asyncio.get_running_loop().time()
            for data, src in batch:
                self._ingest(now, data, src)
            self._flush()
        except Exception as exc:  # raised in the loop's callback: hand it to _read_datagrams
            err.set_exception(exc)

    def _ingest(self, now: float, data: bytes, src: object) -> None:
        """One datagram or stream read from ``src`` (None where the transport has no addresses)."""
        if self.tap is not None:
            self.parser.frames = self.tap
        # UDP: once bound, only the bound autopilot's address is the autopilot. Without this,
        # anyone sending to our port as its system/component was taken for it (and, pinned
        # to, got our commands); with MAVLink 2 signing they are dropped anyway.
        foreign = self._peer is not None and src is not None and src != self._peer
        bound = False
        for rx in self.parser.feed(data, sequence=not foreign):
            if foreign:
                self._ignore((rx.system_id, rx.component_id), src)
            else:
                bound |= self._received(now, rx)
        if bound and self._peer is None and src is not None:
            self._peer = src
            # answer the bound autopilot's address only, not whoever sent a datagram last
            pin = getattr(self.transport, "pin", None)
            if pin is not None:
                pin(src)

    def _flush(self) -> None:
        if self._batch and self._listener is not None:
            batch, self._batch = self._batch, []
            self._listener(batch)

    async def _reopen(self, wait_s: float) -> None:
        with contextlib.suppress(TransportClosed, LinkError):
            await self.transport.close()
        while True:
            await asyncio.sleep(wait_s)
            try:
                self._transport = await open_transport(self.config.connection)
            except LinkError as exc:
                wait_s = min(wait_s * 2, 10.0)
                self._notice("transport_closed", {"reason": str(exc), "retry_s": wait_s})
                continue
            self._notice("transport_reopened", {"connection": self.config.connection})
            return

    def _received(self, now: float, rx: Received) -> bool:
        """Handle one message; True when it came from the bound autopilot."""
        m = rx.message
        if not self._accepts(rx):
            return False
        self.last_rx_mono = now
        if not self.connected:
            self.connected = True
            self._wake.set()  # ask for the streams now, not at the next check
            detail: dict[str, object] = {"system_id": rx.system_id, "component_id": rx.component_id}
            granted = getattr(self.transport, "receive_buffer", 0)
            if granted:  # a UDP socket: what the kernel gave (net.core.rmem_max caps it)
                detail["receive_buffer"] = granted
            self._notice("restored" if self.heartbeat is not None else "bound", detail)
        if isinstance(m, Heartbeat):
            self.heartbeat, self.heartbeat_mono = m, now
        elif isinstance(m, CommandAck):
            ours = m.target_system in (0, self.config.system_id) and \
                m.target_component in (0, self.config.component_id)
            fut = self._pending.get(m.command)
            if ours and fut is not None and not fut.done():
                fut.set_result(m)
            return True
        elif isinstance(m, ParamValue) and self._param_fetch is not None:
            self._param_fetch.add(m)
        msg_id = _MSG_IDS.get(type(m))
        if msg_id is not None and msg_id in self.streams:
            h = self.streams[msg_id]
            h.last_mono = now
            h.count += 1
            self._window[msg_id].append((now, _stamp_s(m)))
        if self._listener is not None:
            self._batch.append((now, rx))
            return True
        if self._queue.full():
            self._queue.get_nowait()  # the oldest goes: the consumer has fallen behind
            self.dropped += 1
        self._queue.put_nowait((now, rx))
        return True

    def _accepts(self, rx: Received) -> bool:
        key = (rx.system_id, rx.component_id)
        if self.target is None:
            m = rx.message
            if isinstance(m, Heartbeat) and m.autopilot != MAV_AUTOPILOT_INVALID and m.type not in (
                    MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER):
                self.target = key
                self._bind_component_open = False
                return True
            self.unbound += 1
            return False
        if self._bind_component_open and rx.system_id == self.target[0] and isinstance(
                rx.message, Heartbeat) and rx.message.autopilot != MAV_AUTOPILOT_INVALID:
            self.target = key  # a configured system id, the component taken from its heartbeat
            self._bind_component_open = False
        if key == self.target:
            return True
        self._ignore(key)
        return False

    def _ignore(self, key: tuple[int, int], address: object = None) -> None:
        """Count a message from someone else: another system or component, or (``address``) a
        datagram from another address than the bound autopilot's, whatever ids it claims."""
        self.ignored += 1
        seen = (*key, address)
        if self.target is not None and seen not in self._other_senders and len(self._other_senders) < 64:
            self._other_senders.add(seen)
            where = {} if address is None else {"address": _address(address)}
            self._notice("other_sender", {"system_id": key[0], "component_id": key[1], **where})

    def _notice(self, kind: str, detail: dict[str, object]) -> None:
        try:
            self.notices.put_nowait(LinkNotice(kind, detail))
        except asyncio.QueueFull:
            self.notices_dropped += 1

    # -- sending ----------------------------------------------------------------------------

    async def send(self, message: Message) -> bool:
        """Send one message as our component; False (and counted) when the transport failed."""
        frame = self._encoder.encode(message)
        try:
            await self.transport.send(frame)
        except (TransportClosed, OSError):
            self.send_failures += 1
            return False
        self.sent += 1
        if self.tap_sent is not None:
            self.tap_sent.append(frame)
        return True

    async def _heartbeats(self) -> None:
        hb = Heartbeat(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE)
        loop = asyncio.get_running_loop()
        while True:
            await self.send(hb)
            now = loop.time()
            if self.connected and self.last_rx_mono is not None and \
                    now - self.last_rx_mono > self.config.lost_after_s:
                self.connected = False
                self._peer = None  # the autopilot may come back from another address (a restart)
                self._notice("lost", {"silent_s": round(now - self.last_rx_mono, 3)})
            self._judge_quality(now)  # here, not in _watch: a stream request may hold that up
            await asyncio.sleep(min(self.config.heartbeat_s, self.config.lost_after_s / 4))

    def defer_reads(self, until: float) -> bool:
        """Let the socket fill until the loop time ``until`` (at most :data:`MAX_DEFER_S`
        ahead; not at all for less than :data:`MIN_DEFER_S`), for a listener that needs
        nothing before then: see :meth:`UdpTransport.defer_reads`. Refused (False) while a
        command waits for its ACK, and on a transport that is not UDP. :meth:`command`
        reads the socket again at once."""
        defer = getattr(self.transport, "defer_reads", None)
        if defer is None or self._pending:
            return False
        now = asyncio.get_running_loop().time()
        if until - now < MIN_DEFER_S:
            return False
        defer(min(until, now + MAX_DEFER_S))
        return True

    def resume_reads(self) -> None:
        resume = getattr(self.transport, "resume_reads", None)
        if resume is not None:
            resume()

    async def command(self, command: int, params: Sequence[float] = (), *,
                      timeout_s: float | None = None, retries: int | None = None,
                      within_s: float | None = None,
                      in_progress_s: float | None = None) -> CommandOutcome:
        """Send COMMAND_LONG to the bound autopilot and wait for its COMMAND_ACK.

        Each attempt waits ``timeout_s`` (default: the config's) for the ACK; without one the
        command is sent again with ``confirmation`` incremented, ``retries`` times at most. An
        ACK with MAV_RESULT_IN_PROGRESS stops the resending and extends the wait, up to the
        config's ``in_progress_timeout_s`` (``in_progress_s`` for this call; the result is then
        IN_PROGRESS, and the caller may send the command again: the final ACK can be the frame
        that was lost). One command id is outstanding at a time (MAVLink
        keys ACKs by command id): a second call with the same id waits for the first.
        ``within_s`` caps the whole exchange (no resend, no wait after it). Never raises for
        what the autopilot does; the result says what happened.
        """
        cfg = self.config
        timeout = cfg.command_timeout_s if timeout_s is None else timeout_s
        tries = cfg.command_retries if retries is None else retries
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"command {command}: {len(params)} params; expected at most 7")
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        if self.target is None:
            return CommandOutcome(command, CommandResult.NOT_BOUND, 0, 0.0)
        self.resume_reads()  # its ACK must be read as soon as it comes
        lock = self._locks.setdefault(command, asyncio.Lock())
        async with lock:
            attempts, progress, heard_progress = 0, 0, False
            for confirmation in range(tries + 1):
                fut: asyncio.Future[CommandAck] = loop.create_future()
                self._pending[command] = fut
                try:
                    await self.send(CommandLong(self.target[0], self.target[1], command,
                                                confirmation % 256, p))
                    attempts += 1
                    deadline = loop.time() + timeout
                    if within_s is not None:
                        deadline = min(deadline, t0 + within_s)
                    while True:
                        try:
                            async with asyncio.timeout_at(deadline):
                                ack = await fut
                        except TimeoutError:
                            break
                        if ack.result == MAV_RESULT_IN_PROGRESS:
                            # the autopilot has it: stop resending, wait for the final ACK
                            heard_progress, progress = True, ack.progress
                            deadline = t0 + (cfg.in_progress_timeout_s if in_progress_s is None
                                             else in_progress_s)
                            if within_s is not None:
                                deadline = min(deadline, t0 + within_s)
                            fut = loop.create_future()
                            self._pending[command] = fut
                            continue
                        result = _MAV_RESULTS.get(ack.result, CommandResult.FAILED)
                        return CommandOutcome(command, result, attempts, loop.time() - t0,
                                              ack.progress, ack.result_param2)
                finally:
                    self._pending.pop(command, None)
                if heard_progress:
                    return CommandOutcome(command, CommandResult.IN_PROGRESS, attempts,
                                          loop.time() - t0, progress)
                if within_s is not None and loop.time() - t0 >= within_s:
                    break
            return CommandOutcome(command, CommandResult.TIMED_OUT, attempts, loop.time() - t0)

    # -- parameters -------------------------------------------------------------------------

    async def fetch_params(self, *, timeout_s: float = 30.0, rounds: int = 3,
                           quiet_s: float = 1.0) -> dict[str, float]:
        """Every parameter of the bound autopilot, name → value (MAVLink parameter protocol).

        Sends PARAM_REQUEST_LIST and collects PARAM_VALUE by index until all ``param_count``
        have come. When they stop coming for ``quiet_s`` with indexes missing, the missing ones
        are asked for by index with PARAM_REQUEST_READ (a few at a time), ``rounds`` times at
        most; when nothing came at all, the list is asked for again. The PARAM_VALUEs also go
        to :meth:`messages` (and :attr:`tap`) as any message does. Integer parameters of PX4,
        which sends their bytes in the float, are decoded to their value.

        Raises :class:`~companion.errors.ParamsIncomplete` (how many are missing) when the list
        is not whole after ``rounds`` or ``timeout_s``, :class:`LinkError` when not bound.
        """
        if self.target is None:
            raise LinkError("fetch_params: no autopilot bound yet")
        if not 0 <= rounds <= 20:
            raise ValueError(f"rounds={rounds}: expected 0..20")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        async with self._param_lock:
            fetch = self._param_fetch = _ParamFetch()
            try:
                async with asyncio.timeout_at(deadline):
                    await self._collect_params(fetch, rounds, quiet_s)
            except TimeoutError:
                pass
            finally:
                self._param_fetch = None
        missing = fetch.missing()
        if fetch.count is None or missing:
            raise ParamsIncomplete(None if fetch.count is None else len(missing), fetch.count, timeout_s)
        hb = self.heartbeat
        bytewise = hb is not None and hb.autopilot == MAV_AUTOPILOT_PX4
        return {p.param_id: _param_number(p, bytewise) for p in fetch.values.values()}

    async def _collect_params(self, fetch: _ParamFetch, rounds: int, quiet_s: float) -> None:
        """Ask and wait until ``fetch`` is whole or the re-requests are spent (returns)."""
        assert self.target is not None
        system, component = self.target
        await self.send(ParamRequestList(system, component))
        round_ = 0
        while True:
            await fetch.quiet(quiet_s)
            if fetch.whole():
                return
            if round_ >= rounds:
                return
            round_ += 1
            if fetch.count is None:
                await self.send(ParamRequestList(system, component))
                continue
            missing = fetch.missing()
            for i in range(0, len(missing), _PARAM_READS_AT_ONCE):
                for index in missing[i:i + _PARAM_READS_AT_ONCE]:
                    await self.send(ParamRequestRead(system, component, "", index))
                await fetch.quiet(_PARAM_READ_WAIT_S)  # an autopilot queues a few requests only

    # -- streams ----------------------------------------------------------------------------

    async def request_stream(self, s: StreamRequest) -> CommandOutcome:
        """Ask for one stream at its rate (MAV_CMD_SET_MESSAGE_INTERVAL, interval in µs)."""
        h = self.streams.setdefault(s.msg_id, StreamHealth(s))
        self._window.setdefault(s.msg_id, deque())
        h.requests += 1
        h.requested_mono = asyncio.get_running_loop().time()
        interval = 1e6 / s.rate_hz if s.rate_hz > 0 else -1.0
        out = await self.command(MAV_CMD_SET_MESSAGE_INTERVAL, (float(s.msg_id), interval))
        self._notice("rate_requested", {"stream": s.name, "rate_hz": s.rate_hz, **out.describe()})
        return out

    @property
    def rate_span_s(self) -> float:
        """The window over which a stream's rate is measured: at least 2 s."""
        return max(2.0, 2 * self.config.stream_check_s)

    def rate_hz(self, msg_id: int) -> float:
        """A stream's rate now, from its messages that arrived over the last :attr:`rate_span_s`
        (0 for a stream not asked for): on the autopilot's clock where they carry a stamp
        (:func:`_rate_of`), so an autopilot whose simulation runs slower than the wall clock
        (a lockstep SITL on a busy machine) is measured at the rate it sends in its own time.
        Kept in its :class:`StreamHealth` with the hysteresis of ``slow``."""
        w = self._window.get(msg_id)
        if w is None:
            return 0.0
        span = self.rate_span_s
        old = asyncio.get_running_loop().time() - span
        while w and w[0][0] < old:
            w.popleft()
        rate = _rate_of(w, span)
        h = self.streams[msg_id]
        h.rate_hz = rate
        r = h.request
        h.slow = rate < (r.recover_hz if h.slow else r.floor_hz)
        return rate

    def slow_streams(self) -> list[StreamHealth]:
        """The required streams under their floor (:attr:`StreamRequest.floor_hz`), measured
        now, with hysteresis (:data:`RECOVER_FACTOR`): the link asks for them again; the
        service releases nothing meanwhile."""
        out = []
        for msg_id, h in self.streams.items():
            if h.request.required and h.request.rate_hz > 0:
                self.rate_hz(msg_id)
                if h.slow:
                    out.append(h)
        return out

    async def _watch(self) -> None:
        cfg = self.config
        loop = asyncio.get_running_loop()
        while True:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(cfg.stream_check_s):
                    await self._wake.wait()
            self._wake.clear()
            now = loop.time()
            for msg_id in self.streams:
                self.rate_hz(msg_id)
            if self.target is None or not self.connected:
                continue
            asks = []
            for msg_id, h in self.streams.items():
                s = h.request
                judged = h.requested_mono is not None and now - h.requested_mono > cfg.stream_grace_s
                if h.requested_mono is None or (judged and h.slow):
                    asks.append(s)
                silent = h.last_mono is None or now - h.last_mono > cfg.stream_missing_s
                if judged and silent and not h.missing and h.requests >= 2:
                    h.missing = True
                    self._notice("stream_missing" if s.required else "stream_unavailable",
                                 {"stream": s.name, "msg_id": msg_id, "requests": h.requests})
                elif h.missing and not silent:
                    h.missing = False
                    self._notice("stream_restored", {"stream": s.name, "rate_hz": round(h.rate_hz, 1)})
            for s in asks:
                if not s.required and self.streams[s.msg_id].missing and \
                        self.streams[s.msg_id].requests >= 3:
                    continue  # an optional stream the autopilot does not have: stop asking
                await self.request_stream(s)


    def _judge_quality(self, now: float) -> None:
        """Notice ``degraded`` when, over the last ``quality_window_s``, a fraction in
        :data:`DEGRADED` is reached; ``clean`` when each is below half of it again."""
        stats, fed = self.parser.stats, self.parser.bytes_fed
        drops_of = getattr(self.transport, "kernel_drops", None)
        drops = drops_of() if drops_of is not None else None
        window = self._quality
        window.append((now, stats, fed, drops))
        while len(window) > 1 and window[1][0] <= now - self.config.quality_window_s:
            window.popleft()
        t0, then, fed0, drops0 = window[0]
        frames = stats.frames - then.frames
        lost = stats.lost - then.lost
        garbage = stats.garbage_bytes - then.garbage_bytes
        disordered = stats.duplicates - then.duplicates + stats.out_of_order - then.out_of_order
        if frames + lost < _QUALITY_MIN_FRAMES:
            return  # silent, or too little to judge: the link's lost/restored say the rest
        fractions = {"lost": lost / (frames + lost), "garbled": garbage / max(1, fed - fed0),
                     "disordered": disordered / max(1, frames)}
        worst = max(fractions[k] / DEGRADED[k] for k in DEGRADED)
        bad = worst >= (0.5 if self.degraded else 1.0)  # clean again only below half of each limit
        if bad == self.degraded:
            return
        self.degraded = not self.degraded
        figures = self._figures(now - t0, stats, then, fractions)
        if drops is not None and drops0 is not None:
            # of the frames lost, those the kernel dropped here: the service read too slowly
            figures["kernel_dropped"] = drops - drops0
        self._notice("degraded" if self.degraded else "clean", figures)

    @staticmethod
    def _figures(span_s: float, stats: ParserStats, then: ParserStats,
                 fractions: dict[str, float]) -> dict[str, object]:
        counts = ("corrupt", "garbage_bytes", "unknown_id", "duplicates", "out_of_order")
        return {"window_s": round(span_s, 1), "frames": stats.frames - then.frames,
                **{f"{k}_pct": round(100 * v, 1) for k, v in fractions.items()},
                **{k: getattr(stats, k) - getattr(then, k) for k in counts}}


_PARAM_READS_AT_ONCE = 8
_PARAM_READ_WAIT_S = 0.1
_BYTEWISE = {MAV_PARAM_TYPE_UINT8: "<B", MAV_PARAM_TYPE_INT8: "<b", MAV_PARAM_TYPE_UINT16: "<H",
             MAV_PARAM_TYPE_INT16: "<h", MAV_PARAM_TYPE_UINT32: "<I", MAV_PARAM_TYPE_INT32: "<i"}


class _ParamFetch:
    """The PARAM_VALUEs of one :meth:`Link.fetch_params`, by index."""

    def __init__(self) -> None:
        self.count: int | None = None
        self.values: dict[int, ParamValue] = {}
        self._arrived = asyncio.Event()

    def add(self, p: ParamValue) -> None:
        if p.param_count <= 0 or not 0 <= p.param_index < p.param_count:
            return  # a value sent alone (index 65535: an answer to someone's PARAM_SET)
        self.count = p.param_count
        self.values[p.param_index] = p
        self._arrived.set()

    def missing(self) -> list[int]:
        if self.count is None:
            return []
        return [i for i in range(self.count) if i not in self.values]

    def whole(self) -> bool:
        return self.count is not None and len(self.values) >= self.count and not self.missing()

    async def quiet(self, quiet_s: float) -> None:
        """Return once no new value has come for ``quiet_s``, or the list is whole."""
        while not self.whole():
            self._arrived.clear()
            try:
                async with asyncio.timeout(quiet_s):
                    await self._arrived.wait()
            except TimeoutError:
                return


def _param_number(p: ParamValue, bytewise: bool) -> float:
    """A parameter's value: the wire float32 as the shortest decimal that is the same float32
    (0.2, not 0.20000000298, as ground stations show it), or (``bytewise``: PX4) the integer
    in its bytes."""
    raw = struct.pack("<f", p.param_value)
    fmt = _BYTEWISE.get(p.param_type) if bytewise else None
    if fmt is not None:
        return float(struct.unpack_from(fmt, raw)[0])
    for digits in range(6, 10):
        short = float(f"{p.param_value:.{digits}g}")
        if struct.pack("<f", short) == raw:
            return short
    return float(p.param_value)


def _address(addr: object) -> str:
    if isinstance(addr, tuple) and len(addr) >= 2:
        return f"{addr[0]}:{addr[1]}"
    return str(addr)


def msg_id_of(message: Message) -> int | None:
    """The MAVLink message id of one of the streamed telemetry messages (None for others)."""
    return _MSG_IDS.get(type(message))


_MSG_IDS: dict[type, int] = {
    Attitude: MSG_ID_ATTITUDE,
    LocalPositionNed: MSG_ID_LOCAL_POSITION_NED,
    HighresImu: MSG_ID_HIGHRES_IMU,
    ServoOutputRaw: MSG_ID_SERVO_OUTPUT_RAW,
    PositionTargetLocalNed: MSG_ID_POSITION_TARGET_LOCAL_NED,
    Heartbeat: MSG_ID_HEARTBEAT,
}
