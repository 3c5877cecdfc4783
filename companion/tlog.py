"""Telemetry logs (``.tlog``) in the format MAVProxy and QGroundControl write.

A tlog is a plain sequence of records, each an 8-byte big-endian unsigned timestamp in
microseconds (UNIX epoch in real logs; any monotonic value is accepted) followed by one
MAVLink 1 or 2 frame. There is no file header.

Reading is robust: a record whose frame fails the CRC check is skipped, and reading resumes at
the next position where a timestamp, a start byte and a frame with a valid CRC line up (and
whose timestamp is within three days of the last good one, as in pymavlink's own reader, or
which is followed by another valid record). A truncated last record is counted, not raised.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, Literal

from companion.errors import TlogError
from companion.link import (
    MAGIC_V1,
    MAGIC_V2,
    Encoder,
    FrameDecoder,
    Skipped,
    frame_length,
)
from companion.messages import Message, Received

__all__ = [
    "TlogReader",
    "TlogRecord",
    "TlogStats",
    "TlogWriter",
    "read_tlog",
    "read_tlog_messages",
]

_STAMP = struct.Struct(">Q")
_STAMP_LEN = _STAMP.size
_MAX_STAMP = 2**64 - 1
_RESYNC_WINDOW_US = 3 * 24 * 3600 * 1_000_000
_START = re.compile(rb"[\xfd\xfe]")


@dataclass(frozen=True, slots=True)
class TlogRecord:
    """One message from a log, with the timestamp (µs) the logger gave it."""

    t_us: int
    received: Received


@dataclass(frozen=True, slots=True)
class TlogStats:
    """What reading a log found.

    ``records`` counts every valid record (``messages + other + unknown_id``); ``corrupt``
    counts the places where reading had to resynchronise; ``skipped_bytes`` the bytes passed
    over there; ``truncated`` is 1 when the log ends in the middle of a record.
    """

    records: int = 0
    messages: int = 0
    other: int = 0
    unknown_id: int = 0
    corrupt: int = 0
    skipped_bytes: int = 0
    truncated: int = 0


class TlogWriter:
    """Writes a tlog; a context manager that flushes and closes the file on exit.

    The file is created (or truncated) at once; its folder must exist. Each sender
    ``(system_id, component_id)`` gets its own sequence numbers.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._encoders: dict[tuple[int, int], Encoder] = {}
        try:
            self._file: BinaryIO | None = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        except OSError as exc:
            raise TlogError(self.path, f"cannot create the log: {exc.strerror or exc}") from exc

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def write(self, t_us: int, message: Message, *, system_id: int, component_id: int) -> None:
        """Append ``message`` as sent by ``(system_id, component_id)``, stamped ``t_us``.

        Raises ValueError, as :func:`companion.link.encode` does, for a message whose fields do
        not fit the wire.
        """
        key = (system_id, component_id)
        encoder = self._encoders.get(key)
        if encoder is None:
            encoder = self._encoders[key] = Encoder(system_id, component_id)
        self.write_raw(t_us, encoder.encode(message))

    def write_raw(self, t_us: int, frame: bytes) -> None:
        """Append one complete MAVLink 1 or 2 frame as it is, stamped ``t_us``."""
        if not 0 <= t_us <= _MAX_STAMP:
            raise TlogError(self.path, f"t_us={t_us}: expected an unsigned 64-bit microsecond count")
        if not frame or frame[0] not in (MAGIC_V1, MAGIC_V2) or frame_length(frame) != len(frame):
            raise TlogError(self.path, f"write_raw: {len(frame)} bytes are not one MAVLink frame")
        if self._file is None:
            raise TlogError(self.path, "write after close")
        try:
            self._file.write(_STAMP.pack(t_us))
            self._file.write(frame)
        except OSError as exc:
            raise TlogError(self.path, f"cannot write: {exc.strerror or exc}") from exc

    def flush(self) -> None:
        """Push what has been written so far to the operating system."""
        if self._file is None:
            raise TlogError(self.path, "flush after close")
        try:
            self._file.flush()
        except OSError as exc:
            raise TlogError(self.path, f"cannot write: {exc.strerror or exc}") from exc

    def close(self) -> None:
        """Flush and close the file. Closing twice is harmless."""
        if self._file is None:
            return
        file, self._file = self._file, None
        try:
            file.close()
        except OSError as exc:
            raise TlogError(self.path, f"cannot write: {exc.strerror or exc}") from exc


class TlogReader:
    """The records of one log, in file order; iterate it (more than once if you like).

    :attr:`stats` describes the last pass, complete or broken off. Made by :func:`read_tlog`.
    """

    def __init__(self, path: str | Path) -> None:
        """Read the whole file; raise TlogError if it is unreadable or not a tlog."""
        self.path = Path(path)
        try:
            self._data = self.path.read_bytes()
        except OSError as exc:
            raise TlogError(self.path, f"cannot read: {exc.strerror or exc}") from exc
        self._decoder = FrameDecoder()
        self._stats = TlogStats()
        if not self._data:
            raise TlogError(self.path, "empty file: not a tlog")
        if not isinstance(self._record_at(0), tuple) and self._resync(0, None) is None:
            raise TlogError(
                self.path, "no record (8-byte timestamp + MAVLink frame with a valid CRC): not a tlog"
            )

    @property
    def stats(self) -> TlogStats:
        """Counts from the last pass over the log (all zero before the first)."""
        return self._stats

    def __iter__(self) -> Iterator[TlogRecord]:
        data = self._data
        n = len(data)
        records = messages = other = unknown_id = corrupt = skipped = truncated = 0
        last_t: int | None = None
        pos = 0
        try:
            while pos < n:
                found = self._record_at(pos)
                if isinstance(found, tuple):
                    t_us, end, result = found
                    records += 1
                    last_t = t_us
                    pos = end
                    if isinstance(result, Received):
                        messages += 1
                        yield TlogRecord(t_us, result)
                    elif result is Skipped.OTHER:
                        other += 1
                    else:
                        unknown_id += 1
                    continue
                resumed = self._resync(pos + 1, last_t)
                if resumed is None:
                    if found == "truncated":
                        truncated = 1
                    else:
                        corrupt += 1
                    skipped += n - pos
                    break
                corrupt += 1
                skipped += resumed - pos
                pos = resumed
        finally:
            self._stats = TlogStats(records, messages, other, unknown_id, corrupt, skipped, truncated)

    def _record_at(self, pos: int) -> tuple[int, int, Received | Skipped] | Literal["truncated", "corrupt"]:
        """The record at ``pos`` as (t_us, end, decoded frame), or what is wrong with it."""
        data = self._data
        n = len(data)
        start = pos + _STAMP_LEN
        if start >= n:
            return "truncated"
        if data[start] not in (MAGIC_V1, MAGIC_V2):
            return "corrupt"
        length = frame_length(data, start)
        if length is None or start + length > n:
            return "truncated"
        end = start + length
        result = self._decoder.decode(data[start:end])
        if result is Skipped.CORRUPT:
            return "corrupt"
        if result is Skipped.UNKNOWN_ID and not (
            end == n or (end + _STAMP_LEN < n and data[end + _STAMP_LEN] in (MAGIC_V1, MAGIC_V2))
        ):
            return "corrupt"  # an unknown id has no CRC to check: trust it only where a record follows
        return _STAMP.unpack_from(data, pos)[0], end, result

    def _resync(self, pos: int, last_t: int | None) -> int | None:
        """The first position at or after ``pos`` where a plausible record starts.

        Plausible: a frame with a valid CRC (an unknown id will not do) after 8 bytes, whose
        timestamp is within three days of ``last_t`` or which is followed by another record.
        (Without the second test a raw MAVLink capture, which has no timestamps, would pass for
        a tlog: each frame's last 8 bytes look like the next frame's timestamp.)
        """
        data = self._data
        search_from = pos + _STAMP_LEN
        while (found_start := _START.search(data, search_from)) is not None:
            start = found_start.start()
            search_from = start + 1
            found = self._record_at(start - _STAMP_LEN)
            if not isinstance(found, tuple) or found[2] is Skipped.UNKNOWN_ID:
                continue
            t_us, end, _ = found
            if last_t is not None and abs(t_us - last_t) <= _RESYNC_WINDOW_US:
                return start - _STAMP_LEN
            if isinstance(self._record_at(end), tuple):
                return start - _STAMP_LEN
        return None


def read_tlog(path: str | Path) -> TlogReader:
    """Open the tlog at ``path`` for reading (the whole file is read at once).

    Raises TlogError when the file is missing or unreadable, or holds no MAVLink record at
    all (it is not a tlog).
    """
    return TlogReader(path)


def read_tlog_messages(path: str | Path) -> list[TlogRecord]:
    """Every message record of the tlog at ``path``, in file order (see :func:`read_tlog`)."""
    return list(read_tlog(path))
