"""The MAVLink codec in companion.link: encode, Encoder, Parser."""

from __future__ import annotations

import asyncio
import contextlib
import random
import struct
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2
from samples import SAMPLES, assert_same

from companion import link
from companion.errors import ParamsIncomplete
from companion.messages import (
    MAV_PARAM_TYPE_REAL32,
    MSG_ID_PARAM_REQUEST_LIST,
    MSG_ID_PARAM_REQUEST_READ,
    MSG_ID_PARAM_SET,
    MSG_ID_PARAM_VALUE,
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
from companion.profile import load_profile
from companion.sim.serve import FakeAutopilot, ServeConfig
from companion.tlog import TlogWriter, read_tlog_messages
from companion.transport import open_transport

ROOT = Path(__file__).resolve().parent.parent


def stream(messages: list[Message], system_id: int = 1, component_id: int = 1) -> list[bytes]:
    encoder = link.Encoder(system_id, component_id)
    return [encoder.encode(m) for m in messages]


def parse_all(data: bytes) -> tuple[list[Received], link.ParserStats]:
    parser = link.Parser()
    out = parser.feed(data)
    return out, parser.stats


def v1_frame(
    msg_id: int, crc_extra: int, payload: bytes, *, seq: int = 0, sys: int = 1, comp: int = 1
) -> bytes:
    """A MAVLink 1 frame built by hand, as a MAVLink 1 autopilot sends it (no extensions)."""
    body = bytes([len(payload), seq, sys, comp, msg_id]) + payload
    crc = mavlink2.x25crc(body + bytes([crc_extra])).crc
    return bytes([link.MAGIC_V1]) + body + struct.pack("<H", crc)


def v2_frame_unknown_id(msg_id: int, payload: bytes, *, seq: int = 0) -> bytes:
    """A well-formed MAVLink 2 frame of a message id no dialect here knows (CRC extra 0)."""
    body = bytes([len(payload), 0, 0, seq, 1, 1]) + msg_id.to_bytes(3, "little") + payload
    crc = mavlink2.x25crc(body + b"\x00").crc
    return bytes([link.MAGIC_V2]) + body + struct.pack("<H", crc)


# --- encode / Encoder -----------------------------------------------------------------------


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: type(m).__name__)
def test_every_message_type_round_trips(message: Message) -> None:
    frame = link.encode(message, system_id=42, component_id=191, seq=7)
    out, stats = parse_all(frame)
    assert len(out) == 1
    assert (out[0].system_id, out[0].component_id) == (42, 191)
    assert_same(message, out[0].message)
    assert stats == link.ParserStats(frames=1, messages=1)


def test_encode_writes_a_mavlink2_header_with_ids_and_seq() -> None:
    frame = link.encode(SAMPLES[1], system_id=42, component_id=191, seq=200)
    assert frame[0] == link.MAGIC_V2
    assert (frame[4], frame[5], frame[6]) == (200, 42, 191)
    assert int.from_bytes(frame[7:10], "little") == 30
    assert link.frame_length(frame) == len(frame)


float32s = st.floats(width=32, allow_nan=False, allow_infinity=False)
u8, u16, u32 = (st.integers(0, 2**k - 1) for k in (8, 16, 32))
any_message = st.one_of(
    st.builds(Heartbeat, u8, u8, u8, u32, u8),
    st.builds(Attitude, u32, float32s, float32s, float32s, float32s, float32s, float32s),
    st.builds(LocalPositionNed, u32, float32s, float32s, float32s, float32s, float32s, float32s),
    st.builds(ServoOutputRaw, u32, u8, st.lists(u16, max_size=16).map(tuple)),
    st.builds(PositionTargetLocalNed, u32, u8, u16, *[float32s] * 6),
    st.builds(HighresImu, st.integers(0, 2**64 - 1), *[float32s] * 6),
)


@settings(max_examples=300, deadline=None)
@given(any_message, u8, u8, u8)
def test_float32_values_round_trip_exactly(message: Message, sys: int, comp: int, seq: int) -> None:
    out, _ = parse_all(link.encode(message, system_id=sys, component_id=comp, seq=seq))
    if isinstance(message, ServoOutputRaw):
        message = ServoOutputRaw(
            message.time_usec, message.port, message.servo + (0,) * (16 - len(message.servo))
        )
    assert out == [Received(sys, comp, message)]


def test_servo_output_pads_to_16_channels_and_keeps_the_extension_channels() -> None:
    (got,), _ = parse_all(link.encode(ServoOutputRaw(1, 2, (1500,) * 4), system_id=1, component_id=1, seq=0))
    assert got.message == ServoOutputRaw(1, 2, (1500,) * 4 + (0,) * 12)
    servo = tuple(range(1001, 1017))
    (got,), _ = parse_all(link.encode(ServoOutputRaw(1, 2, servo), system_id=1, component_id=1, seq=0))
    assert got.message == ServoOutputRaw(1, 2, servo)


def test_encode_fills_the_fields_we_do_not_model() -> None:
    mav = mavlink2.MAVLink(None)
    imu = mav.decode(bytearray(link.encode(SAMPLES[5], system_id=1, component_id=1, seq=0)))
    assert imu.fields_updated == 0b11_1111  # x/y/z acc and x/y/z gyro
    assert (imu.xmag, imu.ymag, imu.zmag, imu.abs_pressure, imu.diff_pressure) == (0, 0, 0, 0, 0)
    assert (imu.pressure_alt, imu.temperature) == (0, 0)
    target = mav.decode(bytearray(link.encode(SAMPLES[4], system_id=1, component_id=1, seq=0)))
    assert (target.afx, target.afy, target.afz, target.yaw, target.yaw_rate) == (0, 0, 0, 0, 0)
    heartbeat = mav.decode(bytearray(link.encode(SAMPLES[0], system_id=1, component_id=1, seq=0)))
    assert heartbeat.mavlink_version == 3


def test_encode_rejects_what_does_not_fit_the_wire() -> None:
    with pytest.raises(ValueError, match="at most 16"):
        link.encode(ServoOutputRaw(0, 0, (1500,) * 17), system_id=1, component_id=1, seq=0)
    with pytest.raises(ValueError, match="does not fit"):
        link.encode(ServoOutputRaw(2**32, 0, ()), system_id=1, component_id=1, seq=0)
    with pytest.raises(ValueError, match="seq=256"):
        link.encode(SAMPLES[0], system_id=1, component_id=1, seq=256)
    with pytest.raises(ValueError, match="system_id=-1"):
        link.Encoder(-1, 1)


def test_encoder_numbers_frames_mod_256() -> None:
    encoder = link.Encoder(1, 1)
    seqs = [encoder.encode(SAMPLES[0])[4] for _ in range(258)]
    assert seqs == [*range(256), 0, 1]
    assert encoder.seq == 2


# --- Parser: chunking -------------------------------------------------------------------------


def test_frames_split_byte_by_byte_are_reassembled() -> None:
    data = b"".join(stream(SAMPLES * 3))
    parser = link.Parser()
    out = [r for i in range(len(data)) for r in parser.feed(data[i : i + 1])]
    assert len(out) == len(SAMPLES) * 3
    for want, got in zip(SAMPLES * 3, out, strict=True):
        assert_same(want, got.message)
    assert parser.stats == link.ParserStats(frames=18, messages=18)
    assert parser.buffered == 0


def test_random_chunks_give_the_same_messages_as_one_feed() -> None:
    data = b"".join(stream(SAMPLES * 20))
    whole, _ = parse_all(data)
    rng = random.Random(1)
    parser = link.Parser()
    out: list[Received] = []
    pos = 0
    while pos < len(data):
        size = rng.randint(0, 100)
        out += parser.feed(data[pos : pos + size])
        pos += size
    assert out == whole
    assert len(whole) == len(SAMPLES) * 20


def test_datagrams_of_one_frame_each_parse_as_the_same_bytes_fed_at_once() -> None:
    # A UDP autopilot sends one frame a datagram, which the parser takes without searching
    # them: the messages, counts, sequence and tap must be what the general loop gives.
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    other = mavlink2.MAVLink_sys_status_message(*([0] * 13)).pack(mav)
    frames = stream(SAMPLES * 4)
    corrupt = bytearray(frames[3])
    corrupt[-1] ^= 0xFF
    datagrams = [*frames[:3], bytes(corrupt), other, v2_frame_unknown_id(0x012345, b"\x01\x02"),
                 *frames[4:9], frames[8], frames[12], b"\x00garbage", frames[9] + frames[10], *frames[11:]]
    whole, apart = link.Parser(), link.Parser()
    whole.frames, apart.frames = [], []
    want = whole.feed(b"".join(datagrams))
    got = [r for d in datagrams for r in apart.feed(d)]
    assert got == want
    assert apart.stats == whole.stats
    assert apart.frames == whole.frames
    assert apart.stats.duplicates and apart.stats.lost and apart.stats.corrupt == 1  # all three seen
    assert apart.stats.other == 1 and apart.stats.unknown_id == 1


def test_messages_from_several_senders_keep_their_ids() -> None:
    data = b"".join(a + b for a, b in zip(stream(SAMPLES, 1, 1), stream(SAMPLES, 255, 190), strict=True))
    out, _ = parse_all(data)
    assert [(r.system_id, r.component_id) for r in out] == [(1, 1), (255, 190)] * len(SAMPLES)


# --- Parser: bad input ----------------------------------------------------------------------------


def test_mavlink1_frames_mixed_with_mavlink2_are_parsed() -> None:
    mav = mavlink2.MAVLink(None, srcSystem=3, srcComponent=4)
    attitude = SAMPLES[1]
    assert isinstance(attitude, Attitude)
    v1_attitude = mavlink2.MAVLink_attitude_message(
        attitude.time_boot_ms, attitude.roll, attitude.pitch, attitude.yaw,
        attitude.rollspeed, attitude.pitchspeed, attitude.yawspeed,
    ).pack(mav, force_mavlink1=True)  # fmt: skip
    assert v1_attitude[0] == link.MAGIC_V1
    # SERVO_OUTPUT_RAW as a MAVLink 1 sender has it: 8 channels, no extension fields.
    servo_payload = struct.pack("<I8HB", 99, *range(1100, 1900, 100), 1)
    v1_servo = v1_frame(36, mavlink2.MAVLink_servo_output_raw_message.crc_extra, servo_payload, sys=3, comp=4)
    v2 = stream(SAMPLES[:2])
    out, stats = parse_all(v2[0] + v1_attitude + v2[1] + v1_servo)
    assert [type(r.message) for r in out] == [Heartbeat, Attitude, Attitude, ServoOutputRaw]
    assert_same(attitude, out[1].message)
    assert (out[1].system_id, out[1].component_id) == (3, 4)
    assert out[3].message == ServoOutputRaw(99, 1, (*range(1100, 1900, 100), *(0,) * 8))
    assert stats.corrupt == stats.garbage_bytes == 0


def test_garbage_between_frames_is_skipped_and_counted() -> None:
    frames = stream(SAMPLES)
    garbage = [b"\x00\x01hello", bytes(range(256)), b"\xfe", b"\xfd\xfd\xfd", b""]
    data = b"".join(g + f for g, f in zip([*garbage, b""], frames, strict=True))
    out, stats = parse_all(data)
    assert [r.message for r in out] == [r.message for r in parse_all(b"".join(frames))[0]]
    assert stats.garbage_bytes == sum(map(len, garbage))
    assert stats.messages == len(SAMPLES)


@pytest.mark.parametrize(
    "where", [1, 2, 4, 5, 12, -1], ids=["len", "incompat", "seq", "sysid", "payload", "crc"]
)
def test_one_corrupt_frame_loses_only_itself(where: int) -> None:
    frames = stream(SAMPLES)
    bad = bytearray(frames[2])
    bad[where] ^= 0xA5
    data = b"".join(frames[:2]) + bytes(bad) + b"".join(frames[3:])
    out, stats = parse_all(data)
    assert [r.message for r in out] == [r.message for r in parse_all(b"".join(frames[:2] + frames[3:]))[0]]
    assert stats.corrupt == 1
    assert stats.garbage_bytes == len(bad)


def test_length_byte_corrupted_upwards_does_not_swallow_the_next_frame() -> None:
    # pymavlink's own parse_buffer loses the frame after this one (it consumes 40 + 100 bytes).
    frames = stream(SAMPLES[1:2] * 4)
    bad = bytearray(frames[0])
    bad[1] += 100
    out, stats = parse_all(bytes(bad) + b"".join(frames[1:]))
    assert len(out) == 3
    assert stats.corrupt == 1


def test_start_byte_with_an_unknown_id_in_garbage_does_not_swallow_the_next_frame() -> None:
    # 0xFD, length 20, flags 0, then an id no dialect knows: pymavlink accepts it uncheckable.
    garbage = bytes([0xFD, 20, 0, 0, 0, 1, 1, 0x11, 0x22, 0x33]) + b"\x00" * 5
    frames = stream(SAMPLES)
    out, stats = parse_all(garbage + b"".join(frames))
    assert len(out) == len(SAMPLES)
    assert stats.garbage_bytes == len(garbage)


def test_unknown_message_ids_are_skipped_and_counted() -> None:
    frames = stream(SAMPLES)
    unknown = v2_frame_unknown_id(0x012345, b"\x01\x02\x03\x04")
    out, stats = parse_all(frames[0] + unknown + b"".join(frames[1:]))
    assert len(out) == len(SAMPLES)
    assert stats.unknown_id == 1
    assert stats.frames == len(SAMPLES) + 1
    assert stats.garbage_bytes == 0


def test_messages_we_do_not_model_are_counted_as_other() -> None:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    status = mavlink2.MAVLink_sys_status_message(*([0] * 13)).pack(mav)
    clock = mavlink2.MAVLink_system_time_message(1_700_000_000_000_000, 1234).pack(mav)
    frames = stream(SAMPLES[:2])
    out, stats = parse_all(status + frames[0] + clock + frames[1])
    assert [type(r.message) for r in out] == [Heartbeat, Attitude]
    assert (stats.other, stats.frames, stats.messages) == (2, 4, 2)


def test_command_protocol_messages_round_trip() -> None:
    sent = [CommandLong(1, 1, 511, 2, (105.0, 4000.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
            CommandAck(511, 5, progress=40, target_system=7, target_component=191),
            StatusText(6, "handover: ready"),
            SetPositionTargetLocalNed(1234, 1, 1, 1, 0b110111111000, 1.5, -2.0, -3.25, yaw=0.5)]
    data = b"".join(link.encode(m, system_id=7, component_id=191, seq=i) for i, m in enumerate(sent))
    out, _ = parse_all(data)
    assert [r.message for r in out] == sent


def test_statustext_longer_than_50_bytes_is_cut_not_refused() -> None:
    out, _ = parse_all(link.encode(StatusText(4, "x" * 80), system_id=1, component_id=1, seq=0))
    assert out[0].message == StatusText(4, "x" * 50)


def test_signed_mavlink2_frames_are_parsed() -> None:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.signing.secret_key = bytes(range(32))
    mav.signing.sign_outgoing = True
    signed = mavlink2.MAVLink_attitude_message(1, 0.5, 0.25, 0.125, 0, 0, 0).pack(mav)
    assert signed[2] & 0x01
    out, stats = parse_all(signed + stream(SAMPLES[:1])[0])
    assert [r.message for r in out] == [Attitude(1, 0.5, 0.25, 0.125, 0, 0, 0), SAMPLES[0]]
    assert stats.garbage_bytes == 0


def test_truncated_frames_are_skipped_and_a_truncated_tail_waits() -> None:
    frames = stream(SAMPLES)
    data = frames[0] + frames[1][:15] + b"".join(frames[2:]) + frames[1][:20]
    parser = link.Parser()
    out = parser.feed(data)
    assert [r.message for r in out] == [r.message for r in parse_all(frames[0] + b"".join(frames[2:]))[0]]
    assert parser.stats.corrupt == 1
    assert parser.buffered == 20


def test_every_single_byte_corruption_loses_at_most_one_message() -> None:
    frames = stream(SAMPLES * 2)
    data = b"".join(frames)
    clean = [r.message for r in parse_all(data)[0]]
    for pos in range(len(data)):
        for flip in (0x01, 0x80, 0xFF):
            bad = bytearray(data)
            bad[pos] ^= flip
            got = [r.message for r in parse_all(bytes(bad))[0]]
            # The survivors are the clean messages minus at most one (a flipped float in the
            # payload gives a CRC failure, never a wrong value).
            assert len(got) >= len(clean) - 1, (pos, flip)
            it = iter(clean)
            assert all(m in it for m in got), (pos, flip)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=2000), st.integers(1, 64))
def test_arbitrary_bytes_never_raise(data: bytes, chunk: int) -> None:
    parser = link.Parser()
    for i in range(0, len(data), chunk):
        parser.feed(data[i : i + chunk])
    stats = parser.stats
    assert stats.garbage_bytes + parser.buffered <= len(data)


def test_parse_speed(capsys: pytest.CaptureFixture[str]) -> None:
    """Not a benchmark gate: prints messages/s so a regression is visible with ``-s``."""
    data = b"".join(stream(SAMPLES * 5000))
    parser = link.Parser()
    start = time.perf_counter()
    count = 0
    for i in range(0, len(data), 4096):
        count += len(parser.feed(data[i : i + 4096]))
    elapsed = time.perf_counter() - start
    assert count == len(SAMPLES) * 5000
    with capsys.disabled():
        print(f"\nParser: {count / elapsed:,.0f} messages/s ({count} messages, 4 KiB chunks)")


# --- the fast decode path -------------------------------------------------------------------


def _v1(frame: bytes) -> bytes:
    """The same message as a MAVLink 1 frame (id < 256): the payload at its full wire size."""
    msg_id = frame[7]
    cls = mavlink2.mavlink_map[msg_id]
    payload = (frame[10:-2] + bytes(cls.unpacker.size))[:cls.unpacker.size]
    return v1_frame(msg_id, cls.crc_extra, payload, seq=frame[4], sys=frame[5], comp=frame[6])


@settings(max_examples=400, deadline=None)
@given(st.one_of(any_message, st.builds(CommandAck, u16, u8, u8, st.integers(-2**31, 2**31 - 1), u8, u8),
                 st.builds(Heartbeat, u8, u8, u8, u32, u8)),
       u8, u8, st.integers(0, 3), st.integers(0, 80), st.integers(0, 255))
def test_fast_decode_equals_pymavlink(message: Message, sys: int, comp: int, how: int, where: int,
                                      byte: int) -> None:
    """The telemetry messages skip pymavlink's decode; whatever the frame (MAVLink 1 or 2, a
    corrupt byte anywhere, a second IMU, a truncated payload), the fast path gives what
    pymavlink gives, message or reason."""
    frame = bytearray(link.encode(message, system_id=sys, component_id=comp, seq=7))
    if how == 1 and frame[7] < 256 and not frame[8] and not frame[9]:
        frame = bytearray(_v1(bytes(frame)))
    elif how == 2:
        frame[where % len(frame)] = byte
    elif how == 3 and frame[1] > 1:  # declared length and payload cut: a truncated send
        cut = 1 + where % (frame[1] - 1)
        frame = frame[:10 + frame[1] - cut] + frame[-2:]
        frame[1] -= cut
    fast, slow = link.FrameDecoder(), link.FrameDecoder(fast=False)
    assert fast.decode(bytes(frame)) == slow.decode(bytes(frame))


def test_fast_decode_drops_a_second_imu_as_pymavlink_path_does() -> None:
    imu = mavlink2.MAVLink_highres_imu_message(5, 1, 2, 3, 4, 5, 6, 0, 0, 0, 0, 0, 0, 0, 63, id=1)
    frame = bytes(imu.pack(mavlink2.MAVLink(file=None, srcSystem=1, srcComponent=1)))
    assert link.FrameDecoder().decode(frame) is link.Skipped.OTHER
    assert link.FrameDecoder(fast=False).decode(frame) is link.Skipped.OTHER


# --- the parameter protocol -----------------------------------------------------------------


PARAMS = [ParamValue("PSC_POSZ_P", 1.0, MAV_PARAM_TYPE_REAL32, 1234, 0),
          ParamValue("ATC_ANG_YAW_P", 4.5, MAV_PARAM_TYPE_REAL32, 1234, 1233),
          ParamValue("SIXTEEN_CHARS_ID", -0.25, MAV_PARAM_TYPE_REAL32, 3, 2),  # no NUL on the wire
          ParamRequestList(1, 1),
          ParamRequestRead(1, 1, "", 17),
          ParamRequestRead(1, 0, "PSC_VELZ_P", -1),
          ParamSet(1, 1, "MOT_PWM_MIN", 1000.0, 4)]


@pytest.mark.parametrize("message", PARAMS, ids=lambda m: f"{type(m).__name__}-{getattr(m, 'param_id', '')}")
def test_parameter_messages_round_trip_through_the_parser(message: Message) -> None:
    frame = link.encode(message, system_id=1, component_id=1, seq=3)
    assert int.from_bytes(frame[7:10], "little") == {
        ParamValue: MSG_ID_PARAM_VALUE, ParamRequestList: MSG_ID_PARAM_REQUEST_LIST,
        ParamRequestRead: MSG_ID_PARAM_REQUEST_READ, ParamSet: MSG_ID_PARAM_SET}[type(message)]
    out = link.Parser().feed(frame)
    assert out == [Received(1, 1, message)]
    name = getattr(out[0].message, "param_id", "")
    assert isinstance(name, str) and "\x00" not in name
    # pymavlink's own decode (the slow path) agrees with the fast one
    assert link.FrameDecoder(fast=False).decode(frame) == link.FrameDecoder().decode(frame)


def test_a_parameter_name_that_does_not_fit_is_refused() -> None:
    for bad in ("SEVENTEEN_CHARS_X", "PSC_PÖSZ_P", "A\x00B"):
        with pytest.raises(ValueError, match="param_id"):
            link.encode(ParamSet(1, 1, bad, 1.0, MAV_PARAM_TYPE_REAL32), system_id=1, component_id=1, seq=0)


def test_param_value_is_read_back_from_a_tlog(tmp_path: Path) -> None:
    path = tmp_path / "params.tlog"
    with TlogWriter(path) as w:
        w.write(1_000, Heartbeat(2, 3, 0, 4, 4), system_id=1, component_id=1)
        w.write(2_000, ParamValue("PSC_POSZ_P", 1.0, MAV_PARAM_TYPE_REAL32, 2, 0), system_id=1,
                component_id=1)
        w.write(3_000, ParamValue("ATC_ANG_YAW_P", 4.5, MAV_PARAM_TYPE_REAL32, 2, 1), system_id=1,
                component_id=1)
    params = [r for r in read_tlog_messages(path) if isinstance(r.received.message, ParamValue)]
    assert [(r.t_us, r.received.message) for r in params] == [
        (2_000, ParamValue("PSC_POSZ_P", 1.0, MAV_PARAM_TYPE_REAL32, 2, 0)),
        (3_000, ParamValue("ATC_ANG_YAW_P", 4.5, MAV_PARAM_TYPE_REAL32, 2, 1))]


@contextlib.asynccontextmanager
async def _fake_and_link(profile: str, **config: Any) -> AsyncIterator[tuple[FakeAutopilot, link.Link]]:
    """The fake autopilot serving TCP (as ArduPilot SITL does) and a Link connected to it."""
    server = await open_transport("tcpin:127.0.0.1:0")
    port = server.local_address[1]  # type: ignore[attr-defined]
    fake = FakeAutopilot(ServeConfig(profile=load_profile(ROOT / "airframes" / profile),
                                     duration_s=30.0, **config), server)
    task = asyncio.create_task(fake.run())
    try:
        async with link.Link(link.LinkConfig(f"tcp:127.0.0.1:{port}")) as lk:
            while lk.target is None:
                await asyncio.sleep(0.02)
            yield fake, lk
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await server.close()


@pytest.mark.parametrize("profile", ["f550-hexa.yaml", "qdrone-base.yaml"])  # ArduPilot, PX4
def test_fetch_params_gets_every_parameter_of_the_fake_over_a_socket(profile: str) -> None:
    async def main() -> tuple[dict[str, float], dict[str, tuple[float, int]], float]:
        async with _fake_and_link(profile) as (fake, lk):
            t0 = time.monotonic()
            got = await lk.fetch_params(timeout_s=10.0)
            return got, fake.params, time.monotonic() - t0

    got, expected, took = asyncio.run(main())
    assert got == {name: value for name, (value, _) in expected.items()}
    assert len(got) >= 10 and took < 2.0  # whole at once: no quiet wait
    # PX4's integers come bytewise in the float: decoded to their value
    assert got.get("MOT_PWM_MIN", got.get("PWM_MAIN_MIN1")) == 1000.0


def test_fetch_params_asks_again_by_index_for_what_the_list_lost() -> None:
    async def main() -> tuple[dict[str, float], list[int]]:
        async with _fake_and_link("f550-hexa.yaml") as (fake, lk):
            fake.drop_params = {0, 3, 10}
            got = await lk.fetch_params(timeout_s=10.0, quiet_s=0.3)
            return got, [i for i in range(len(fake.params)) if i in fake.drop_params]

    got, dropped = asyncio.run(main())
    assert dropped == [0, 3, 10] and {"SYSID_THISMAV", "MOT_PWM_MAX", "ATC_RAT_YAW_I"} <= set(got)


def test_fetch_params_says_how_many_are_missing_when_they_never_come() -> None:
    async def main() -> ParamsIncomplete:
        async with _fake_and_link("f550-hexa.yaml") as (fake, lk):
            fake.drop_params = {2, 5}
            names = list(fake.params)
            fake.params = {n: fake.params[n] for n in names}
            # the re-requests by index go unanswered too: the fake's indexes 2 and 5 vanish
            original = fake._param_value

            def lossy(names: list[str], i: int) -> ParamValue:
                return original(names, 0) if i in (2, 5) else original(names, i)

            fake._param_value = lossy  # type: ignore[method-assign]
            with pytest.raises(ParamsIncomplete) as err:
                await lk.fetch_params(timeout_s=10.0, rounds=2, quiet_s=0.2)
            return err.value

    err = asyncio.run(main())
    assert (err.missing, err.count) == (2, 11) and "2 of 11 parameters missing" in str(err)


def test_fetch_params_times_out_naming_no_answer() -> None:
    async def main() -> ParamsIncomplete:
        async with _fake_and_link("f550-hexa.yaml") as (fake, lk):
            fake.drop_params = set(range(len(fake.params)))
            fake.params = {}  # nothing to answer a read by index either
            with pytest.raises(ParamsIncomplete) as err:
                await lk.fetch_params(timeout_s=1.0, quiet_s=0.2)
            return err.value

    err = asyncio.run(main())
    assert err.count is None and "no PARAM_VALUE" in str(err)


def test_the_fake_answers_param_set_with_the_new_value_outside_the_list() -> None:
    async def main() -> tuple[ParamValue, float]:
        async with _fake_and_link("qdrone-base.yaml") as (fake, lk):  # PX4: an integer, bytewise
            assert lk.target is not None
            bytewise = struct.unpack("<f", struct.pack("<i", 1075))[0]
            await lk.send(ParamSet(*lk.target, "PWM_MAIN_MIN1", bytewise, fake.params["PWM_MAIN_MIN1"][1]))
            async with asyncio.timeout(3.0):
                async for _, rx in lk.messages():
                    if isinstance(rx.message, ParamValue):
                        return rx.message, fake.params["PWM_MAIN_MIN1"][0]
        raise AssertionError("no PARAM_VALUE")

    echo, stored = asyncio.run(main())
    assert (echo.param_id, echo.param_index, stored) == ("PWM_MAIN_MIN1", 65535, 1075.0)


def test_pid_tuning_from_ardupilots_dialect_is_decoded_as_pymavlink_packs_it() -> None:
    # PID_TUNING (194) is ArduPilot's, not common's: decoded on the fast path from
    # ardupilotmega's own struct and CRC extra; its 2 extension fields are dropped
    from pymavlink.dialects.v20 import ardupilotmega

    mav = ardupilotmega.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = ardupilotmega.MAVLink_pid_tuning_message(3, 0.5, 0.25, 0.125, -0.0625, 0.03125, 2.0,
                                                     7.0, 1.0).pack(mav)
    [rx] = link.Parser().feed(frame)
    assert rx.message == PidTuning(3, 0.5, 0.25, 0.125, -0.0625, 0.03125, 2.0)
    assert link.Parser().feed(link.encode(rx.message, system_id=1, component_id=1, seq=0))[0] == rx
    broken = bytearray(frame)
    broken[12] ^= 0xFF  # a payload byte: the CRC no longer holds
    assert link.Parser().feed(bytes(broken)) == []
