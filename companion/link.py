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

import enum
import re
import struct
from dataclasses import dataclass
from typing import Any, assert_never

from pymavlink.dialects.v20 import common as mavlink2

from companion.messages import (
    MSG_ID_ATTITUDE,
    MSG_ID_COMMAND_ACK,
    MSG_ID_COMMAND_LONG,
    MSG_ID_HEARTBEAT,
    MSG_ID_HIGHRES_IMU,
    MSG_ID_LOCAL_POSITION_NED,
    MSG_ID_POSITION_TARGET_LOCAL_NED,
    MSG_ID_SERVO_OUTPUT_RAW,
    MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
    MSG_ID_STATUSTEXT,
    STATUSTEXT_MAX,
    Attitude,
    CommandAck,
    CommandLong,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    Message,
    PositionTargetLocalNed,
    Received,
    ServoOutputRaw,
    SetPositionTargetLocalNed,
    StatusText,
)

__all__ = [
    "MAGIC_V1",
    "MAGIC_V2",
    "MAX_FRAME_LEN",
    "SERVO_CHANNELS",
    "Encoder",
    "FrameDecoder",
    "Parser",
    "ParserStats",
    "Skipped",
    "encode",
    "frame_length",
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


def _check_id(name: str, value: int) -> None:
    if not 0 <= value <= 255:
        raise ValueError(f"{name}={value}: expected an integer in 0..255")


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
        case _:
            assert_never(message)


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

    def __init__(self, system_id: int, component_id: int) -> None:
        _check_id("system_id", system_id)
        _check_id("component_id", component_id)
        self._mav = mavlink2.MAVLink(file=None, srcSystem=system_id, srcComponent=component_id)
        self._seq = 0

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


class FrameDecoder:
    """Decodes one complete frame (exactly :func:`frame_length` bytes) into a message."""

    def __init__(self) -> None:
        self._mav = mavlink2.MAVLink(file=None)

    def decode(self, frame: bytes | bytearray) -> Received | Skipped:
        """The message in ``frame`` with its sender's ids, or why there is none. Never raises."""
        if len(frame) < 3 or (frame[0] == MAGIC_V2 and frame[2] & ~_IFLAG_SIGNED):
            return Skipped.CORRUPT
        try:
            msg = self._mav.decode(bytearray(frame))
        except (mavlink2.MAVError, struct.error):
            return Skipped.CORRUPT
        if msg.get_msgId() == mavlink2.MAVLINK_MSG_ID_UNKNOWN:
            return Skipped.UNKNOWN_ID
        message = _from_pymavlink(msg)
        if message is None:
            return Skipped.OTHER
        return Received(msg.get_srcSystem(), msg.get_srcComponent(), message)


@dataclass(frozen=True, slots=True)
class ParserStats:
    """What a :class:`Parser` has seen so far.

    ``frames`` counts every frame accepted (``messages + other + unknown_id``); ``corrupt``
    counts frames that failed the CRC check; ``garbage_bytes`` counts every byte that was not
    part of an accepted frame, the bytes of corrupt frames included.
    """

    frames: int = 0
    messages: int = 0
    other: int = 0
    unknown_id: int = 0
    corrupt: int = 0
    garbage_bytes: int = 0


class Parser:
    """Turns a MAVLink byte stream, fed in chunks of any size, into :class:`Received` messages.

    MAVLink 1 and 2 frames may be mixed. Garbage, corrupt and truncated frames and messages we
    do not model are skipped and counted in :attr:`stats`; :meth:`feed` never raises on bad
    input. A frame split across calls is kept until the rest arrives (at most
    :data:`MAX_FRAME_LEN` bytes are held back), unless a complete valid frame follows inside
    its declared length, which shows that its start byte was noise.

    Speed, measured on one core (Python 3.11, pymavlink 2.4.50 with fastcrc): 90,000 to
    105,000 messages/s for a stream of the six modelled messages fed 4 KiB at a time; about 60% of
    that time is ``MAVLink.decode`` (see ``test_parse_speed`` in tests/test_link_codec.py).
    """

    def __init__(self) -> None:
        self._decoder = FrameDecoder()
        self._buf = bytearray()
        self._offset = 0  # stream position of self._buf[0]
        self._corrupt_until = 0  # stream position where the last corrupt frame ended
        self._messages = 0
        self._other = 0
        self._unknown_id = 0
        self._corrupt = 0
        self._garbage = 0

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
        )

    @property
    def buffered(self) -> int:
        """Bytes held back, waiting for the rest of a frame."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Received]:
        """Add ``data`` to the stream and return the messages completed by it, in order."""
        buf = self._buf
        buf += data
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
            elif result is Skipped.OTHER:
                self._other += 1
            elif result is Skipped.UNKNOWN_ID and end == n:
                break  # trusted only if a start byte follows: decide when the next byte comes
            elif result is Skipped.UNKNOWN_ID and buf[end] in (MAGIC_V1, MAGIC_V2):
                self._unknown_id += 1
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

    def _valid_frame_after(self, buf: bytearray, pos: int) -> bool:
        """Whether a complete frame with a valid CRC starts at or after ``pos`` in ``buf``."""
        while (found := _START.search(buf, pos)) is not None:
            start = found.start()
            length = frame_length(buf, start)
            if length is not None and start + length <= len(buf):
                result = self._decoder.decode(buf[start : start + length])
                if isinstance(result, Received) or result is Skipped.OTHER:
                    return True
            pos = start + 1
        return False
