"""Telemetry logs: companion.tlog's writer and robust reader, and pymavlink reading our files."""

from __future__ import annotations

import struct
import time
from dataclasses import fields
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2
from samples import SAMPLES, assert_same

from companion import link
from companion.errors import TlogError
from companion.messages import (
    Attitude,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    PositionTargetLocalNed,
    Received,
    ServoOutputRaw,
)
from companion.tlog import TlogRecord, TlogStats, TlogWriter, read_tlog, read_tlog_messages

T0 = 1_700_000_000_000_000  # UNIX µs, as MAVProxy writes them



def record_offsets(data: bytes) -> list[int]:
    """Byte offsets of the records of a clean log."""
    offsets, pos = [], 0
    while pos < len(data):
        offsets.append(pos)
        length = link.frame_length(data, pos + 8)
        assert length is not None
        pos += 8 + length
    return offsets


@pytest.fixture
def log(tmp_path: Path) -> Path:
    """A clean log of 5 × every sample (30 records)."""
    path = tmp_path / "flight.tlog"
    with TlogWriter(path) as writer:
        for i, message in enumerate(SAMPLES * 5):
            writer.write(T0 + 10_000 * i, message, system_id=1, component_id=1)
    return path


# --- writing and reading ------------------------------------------------------------------


def test_every_message_type_round_trips_with_its_timestamp_and_sender(tmp_path: Path) -> None:
    path = tmp_path / "a.tlog"
    with TlogWriter(path) as writer:
        for i, message in enumerate(SAMPLES):
            writer.write(T0 + i, message, system_id=1 + i, component_id=190)
    reader = read_tlog(path)
    records = list(reader)
    assert [r.t_us for r in records] == [T0 + i for i in range(len(SAMPLES))]
    assert [(r.received.system_id, r.received.component_id) for r in records] == [
        (1 + i, 190) for i in range(len(SAMPLES))
    ]
    for want, got in zip(SAMPLES, records, strict=True):
        if isinstance(want, ServoOutputRaw):
            want = ServoOutputRaw(want.time_usec, want.port, want.servo + (0,) * (16 - len(want.servo)))
        assert_same(want, got.received.message)
    assert reader.stats == TlogStats(records=6, messages=6)


def test_records_are_an_8_byte_big_endian_timestamp_and_a_frame(tmp_path: Path) -> None:
    path = tmp_path / "a.tlog"
    with TlogWriter(path) as writer:
        writer.write(0x0102030405060708, SAMPLES[0], system_id=1, component_id=1)
    data = path.read_bytes()
    assert data[:8] == bytes(range(1, 9))
    assert data[8:] == link.encode(SAMPLES[0], system_id=1, component_id=1, seq=0)


def test_each_sender_has_its_own_sequence_numbers(tmp_path: Path) -> None:
    path = tmp_path / "a.tlog"
    with TlogWriter(path) as writer:
        for i in range(3):
            writer.write(T0 + i, SAMPLES[0], system_id=1, component_id=1)
            writer.write(T0 + i, SAMPLES[0], system_id=2, component_id=1)
    data = path.read_bytes()
    seqs = [(data[pos + 8 + 5], data[pos + 8 + 4]) for pos in record_offsets(data)]
    assert seqs == [(1, 0), (2, 0), (1, 1), (2, 1), (1, 2), (2, 2)]


def test_read_tlog_messages_and_iterating_twice(log: Path) -> None:
    records = read_tlog_messages(log)
    assert len(records) == 30
    assert all(isinstance(r, TlogRecord) for r in records)
    reader = read_tlog(log)
    assert list(reader) == list(reader) == records
    assert reader.stats.records == 30


def test_write_raw_keeps_a_mavlink1_frame_and_reading_parses_it(tmp_path: Path) -> None:
    mav = mavlink2.MAVLink(None, srcSystem=7, srcComponent=8)
    v1 = mavlink2.MAVLink_attitude_message(5, 0.5, 0.25, 0.125, 0, 0, 0).pack(mav, force_mavlink1=True)
    path = tmp_path / "a.tlog"
    with TlogWriter(path) as writer:
        writer.write(T0, SAMPLES[0], system_id=1, component_id=1)
        writer.write_raw(T0 + 1, v1)
        writer.write(T0 + 2, SAMPLES[0], system_id=1, component_id=1)
    records = read_tlog_messages(path)
    assert records[1] == TlogRecord(T0 + 1, Received(7, 8, Attitude(5, 0.5, 0.25, 0.125, 0, 0, 0)))
    assert len(records) == 3


def test_unknown_ids_and_unmodelled_messages_are_counted_and_skipped(tmp_path: Path) -> None:
    body = bytes([2, 0, 0, 0, 1, 1]) + (0x012345).to_bytes(3, "little") + b"\x01\x02"
    unknown = b"\xfd" + body + struct.pack("<H", mavlink2.x25crc(body + b"\x00").crc)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    text = mavlink2.MAVLink_sys_status_message(*([0] * 13)).pack(mav)  # a message we do not model
    path = tmp_path / "a.tlog"
    with TlogWriter(path) as writer:
        writer.write(T0, SAMPLES[0], system_id=1, component_id=1)
        writer.write_raw(T0 + 1, unknown)
        writer.write_raw(T0 + 2, text)
        writer.write(T0 + 3, SAMPLES[1], system_id=1, component_id=1)
    reader = read_tlog(path)
    assert [r.t_us for r in reader] == [T0, T0 + 3]
    assert reader.stats == TlogStats(records=4, messages=2, other=1, unknown_id=1)


# --- robust reading --------------------------------------------------------------------------


@pytest.mark.parametrize("where", [8, 9, 12, 20, -1], ids=["start", "len", "seq", "payload", "crc"])
def test_a_corrupted_byte_loses_only_its_record(log: Path, where: int) -> None:
    clean = list(read_tlog(log))
    data = bytearray(log.read_bytes())
    offsets = record_offsets(bytes(data))
    victim = 13
    start, end = offsets[victim], offsets[victim + 1]
    data[start + where if where >= 0 else end + where] ^= 0x5A
    log.write_bytes(bytes(data))
    reader = read_tlog(log)
    assert list(reader) == clean[:victim] + clean[victim + 1 :]
    assert reader.stats.corrupt == 1
    assert reader.stats.records == 29
    assert reader.stats.skipped_bytes == end - start


def test_garbage_between_records_is_skipped(log: Path) -> None:
    data = log.read_bytes()
    offsets = record_offsets(data)
    garbage = b"\xfd\xfe\x00 noise \xfe\x10" + bytes(range(256))
    log.write_bytes(data[: offsets[10]] + garbage + data[offsets[10] :])
    reader = read_tlog(log)
    assert [r.t_us for r in reader] == [T0 + 10_000 * i for i in range(30)]
    assert reader.stats.corrupt == 1
    assert reader.stats.skipped_bytes == len(garbage)


def test_garbage_at_the_start_is_skipped(log: Path) -> None:
    log.write_bytes(b"\x00" * 13 + log.read_bytes())
    reader = read_tlog(log)
    assert len(list(reader)) == 30
    assert (reader.stats.corrupt, reader.stats.skipped_bytes) == (1, 13)


@pytest.mark.parametrize("cut", [1, 5, 8, 9, 12, 30])
def test_a_truncated_last_record_is_counted(log: Path, cut: int) -> None:
    data = log.read_bytes()
    last = record_offsets(data)[-1]
    log.write_bytes(data[: last + cut])
    reader = read_tlog(log)
    assert len(list(reader)) == 29
    assert reader.stats.truncated == 1
    assert reader.stats.corrupt == 0
    assert reader.stats.skipped_bytes == cut


def test_every_single_byte_corruption_loses_at_most_one_record(tmp_path: Path) -> None:
    path = tmp_path / "a.tlog"
    with TlogWriter(path) as writer:
        for i, message in enumerate(SAMPLES * 2):
            writer.write(T0 + 10_000 * i, message, system_id=1, component_id=1)
    data = path.read_bytes()
    clean = list(read_tlog(path))
    for pos in range(len(data)):
        for flip in (0x01, 0x80, 0xFF):
            bad = bytearray(data)
            bad[pos] ^= flip
            path.write_bytes(bytes(bad))
            got = [r.received for r in read_tlog(path)]
            assert len(got) >= len(clean) - 1, (pos, flip)
            it = iter([r.received for r in clean])
            assert all(r in it for r in got), (pos, flip)


# --- errors ------------------------------------------------------------------------------------


def test_a_missing_file_is_a_tlog_error(tmp_path: Path) -> None:
    with pytest.raises(TlogError, match=r"nope\.tlog: cannot read"):
        read_tlog(tmp_path / "nope.tlog")
    with pytest.raises(TlogError, match="cannot read"):
        read_tlog(tmp_path)


@pytest.mark.parametrize(
    "content",
    [b"", b"timestamp,roll,pitch\n0,0.1,0.2\n" * 50, bytes(range(256)) * 8],
    ids=["empty", "csv", "bytes"],
)
def test_a_file_that_is_not_a_tlog_is_a_tlog_error(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "x.tlog"
    path.write_bytes(content)
    with pytest.raises(TlogError, match="not a tlog") as info:
        read_tlog(path)
    assert info.value.path == str(path)


def test_a_raw_mavlink_capture_without_timestamps_is_not_a_tlog(tmp_path: Path) -> None:
    path = tmp_path / "capture.bin"
    path.write_bytes(b"".join(map(link.Encoder(1, 1).encode, SAMPLES * 5)))
    with pytest.raises(TlogError, match="not a tlog"):
        read_tlog(path)


def test_an_unwritable_path_is_a_tlog_error_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "no" / "such" / "folder" / "a.tlog"
    with pytest.raises(TlogError) as info:
        TlogWriter(path)
    assert info.value.path == str(path)
    assert not path.parent.exists()


def test_writer_rejects_bad_records(tmp_path: Path) -> None:
    writer = TlogWriter(tmp_path / "a.tlog")
    with pytest.raises(TlogError, match="t_us=-1"):
        writer.write(-1, SAMPLES[0], system_id=1, component_id=1)
    with pytest.raises(TlogError, match="not one MAVLink frame"):
        writer.write_raw(T0, b"hello")
    frame = link.encode(SAMPLES[0], system_id=1, component_id=1, seq=0)
    with pytest.raises(TlogError, match="not one MAVLink frame"):
        writer.write_raw(T0, frame + frame)
    writer.close()
    writer.close()
    with pytest.raises(TlogError, match="write after close"):
        writer.write_raw(T0, frame)


# --- interoperability -------------------------------------------------------------------------


def test_pymavlink_reads_our_log_as_a_tlog(log: Path) -> None:
    from pymavlink import mavutil  # imported here: mavutil sets global state when imported

    ours = list(read_tlog(log))
    connection = mavutil.mavlink_connection(str(log))
    try:
        theirs = []
        while (msg := connection.recv_match()) is not None:
            theirs.append(msg)
    finally:
        connection.close()
    assert len(theirs) == len(ours) == 30
    for mine, msg in zip(ours, theirs, strict=True):
        assert round(msg._timestamp * 1e6) == mine.t_us
        assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1)
        message = mine.received.message
        assert (
            msg.get_type()
            == {
                Heartbeat: "HEARTBEAT",
                Attitude: "ATTITUDE",
                LocalPositionNed: "LOCAL_POSITION_NED",
                ServoOutputRaw: "SERVO_OUTPUT_RAW",
                PositionTargetLocalNed: "POSITION_TARGET_LOCAL_NED",
                HighresImu: "HIGHRES_IMU",
            }[type(message)]
        )
        for f in fields(message):
            if f.name == "servo":
                assert isinstance(message, ServoOutputRaw)
                assert tuple(getattr(msg, f"servo{i + 1}_raw") for i in range(16)) == message.servo
            else:
                assert getattr(msg, f.name) == getattr(message, f.name), f.name


def test_read_speed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Not a benchmark gate: prints records/s so a regression is visible with ``-s``."""
    path = tmp_path / "big.tlog"
    with TlogWriter(path) as writer:
        for i, message in enumerate(SAMPLES * 3000):
            writer.write(T0 + 1000 * i, message, system_id=1, component_id=1)
    start = time.perf_counter()
    count = sum(1 for _ in read_tlog(path))
    elapsed = time.perf_counter() - start
    assert count == len(SAMPLES) * 3000
    with capsys.disabled():
        print(f"\nread_tlog: {count / elapsed:,.0f} records/s ({count} records)")
