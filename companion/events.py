"""The append-only event log: one JSON object per line, on disk before :meth:`EventLog.write` returns.

A record, as written and as returned by :meth:`EventLog.write`::

    {"seq": 17, "utc": "2026-12-14T03:40:01.123456Z", "mono_s": 1234.567891, "vehicle": "f550",
     "kind": "detection", "severity": "notice", "time_boot_ms": 812345, "detail": {"p": 0.93}}

``seq`` counts from 1 and continues across restarts and rotations; ``utc`` is the companion's
wall clock, a label for people reading the log (never used to time anything); ``mono_s`` is
``time.monotonic()``; ``time_boot_ms`` is the autopilot's clock or ``null``. The caller's
``detail`` is nested under ``"detail"``, so it can never overwrite the fixed keys.

Files: ``events.jsonl`` is written; when the next line would take it past ``max_bytes`` it
becomes ``events.1.jsonl``, the older backups move up one (``events.2.jsonl`` ...) and the one
past ``backups`` is deleted. A line is never split between files.

Crash safety: every line is written with one ``write(2)`` on an ``O_APPEND`` descriptor, then
``fsync``. A process killed mid-write (``kill -9``, power loss) can leave only the last line
torn: on open, whatever follows the last complete JSON line is moved to ``events.jsonl.torn``
(raw bytes, one fragment per line) and a ``"log"`` event reports it, so every line of every
``events*.jsonl`` file parses.

The log's own events have ``kind == "log"`` and severity ``"warning"``; ``detail.problem`` is
``"torn_tail"`` (found on opening: ``torn_bytes``, ``torn_file``), ``"recovered"`` (written first
after a run of failed writes: ``failed_writes``, ``last_error``, ``file_replaced``) or
``"file_replaced"`` (``events.jsonl`` was deleted or replaced under the open log, which starts it
again). With the gaps in ``seq`` (a record handed out but not written keeps its number), a reader
of the log sees where events are missing and why.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import enum
import errno
import json
import logging
import math
import os
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from companion.errors import ConfigError

__all__ = ["SEVERITIES", "Event", "EventLog", "jsonable", "read_events", "to_json"]

log = logging.getLogger(__name__)

SEVERITIES = ("debug", "info", "notice", "warning", "error", "critical")
"""The severities an :class:`Event` may carry, least to most severe (STATUSTEXT's names)."""

CURRENT = "events.jsonl"
TORN = "events.jsonl.torn"
_BACKUP = re.compile(r"events\.(\d+)\.jsonl")
_TAIL_WINDOW = 1 << 20  # bytes read from the end of a file to find its last complete line
_PROBE_BYTES = 4096
_MAX_TORN = 256 * 1024  # more than this after the last record: not our file, left alone


@dataclass(frozen=True, slots=True)
class Event:
    """Something that happened, to be logged and published.

    ``kind`` names what ("state", "detection", "command", "ack", "health", "link", "error",
    "started", "stopped", ...); ``detail`` holds its facts (JSON-ready values; others are
    converted by :func:`jsonable`); ``time_boot_ms`` is the autopilot's clock when the event
    has one; ``severity`` is one of :data:`SEVERITIES`.
    """

    kind: str
    detail: Mapping[str, Any]
    time_boot_ms: int | None = None
    severity: str = "info"

    def __post_init__(self) -> None:
        if not self.kind:
            raise ValueError("Event.kind must not be empty")
        if self.severity not in SEVERITIES:
            raise ValueError(f"Event.severity {self.severity!r}: expected one of {', '.join(SEVERITIES)}")


def jsonable(value: Any) -> Any:
    """Return ``value`` as plain JSON data: NaN and infinities become ``None``, numpy scalars and
    arrays become numbers and lists, paths and enums their string or value, mapping keys strings;
    anything else unknown becomes its ``str()``. Never raises."""
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(key): jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [jsonable(item) for item in value]
    if isinstance(value, enum.Enum):
        return jsonable(value.value)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, bytes):
        return value.hex()
    if isinstance(value, datetime.datetime | datetime.date):
        return value.isoformat()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return jsonable({field.name: getattr(value, field.name) for field in dataclasses.fields(value)})
    tolist = getattr(value, "tolist", None)  # numpy scalars and arrays, without importing numpy
    if callable(tolist):
        try:
            converted = tolist()
        except Exception:
            return str(value)
        if converted is not value and not callable(getattr(converted, "tolist", None)):
            return jsonable(converted)
    try:
        return str(value)
    except Exception:
        return f"<{type(value).__name__}>"


def to_json(value: Any) -> str:
    """One compact line of strictly valid JSON for ``value`` (see :func:`jsonable`)."""
    return json.dumps(jsonable(value), separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def _utc_now() -> str:
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _is_record(line: bytes) -> dict[str, Any] | None:
    """The record on ``line`` (bytes ending in a newline), or None if it is not one."""
    if not line.endswith(b"\n"):
        return None
    try:
        value = json.loads(line)
    except ValueError:
        return None
    if isinstance(value, dict) and isinstance(value.get("seq"), int):
        return value
    return None


def _last_record(fd: int, size: int) -> tuple[int, dict[str, Any] | None]:
    """Find the last complete record of an open file of ``size`` bytes.

    Returns ``(good_size, record)``: the file's first ``good_size`` bytes end with that record's
    newline (``(0, None)`` when the file holds no record). Only the last ``_TAIL_WINDOW`` bytes
    are read: the lines before them were complete when later lines were appended.
    """
    start = max(0, size - _TAIL_WINDOW)
    data = os.pread(fd, size - start, start)
    if start > 0:
        first = data.find(b"\n")
        if first < 0:
            return start, None
        start += first + 1
        data = data[first + 1 :]
    end = data.rfind(b"\n")  # the newline that ends the last complete line
    while end >= 0:
        begin = data.rfind(b"\n", 0, end) + 1
        record = _is_record(data[begin : end + 1])
        if record is not None:
            return start + end + 1, record
        end = begin - 1
    return start, None


def _last_state(fd: int, size: int) -> str | None:
    """The ``to`` of the last ``state`` record in the last ``_TAIL_WINDOW`` bytes of a file."""
    start = max(0, size - _TAIL_WINDOW)
    for line in reversed(os.pread(fd, size - start, start).split(b"\n")):
        if b'"state"' not in line:
            continue
        record = _is_record(line + b"\n")
        if record is not None and record.get("kind") == "state":
            to = record.get("detail", {}).get("to") if isinstance(record.get("detail"), dict) else None
            return to if isinstance(to, str) else None
    return None


def _backup_name(index: int) -> str:
    return f"events.{index}.jsonl"


def _backups(directory: Path) -> list[tuple[int, Path]]:
    """The rotated files present, newest (lowest index) first."""
    found: list[tuple[int, Path]] = []
    try:
        names = os.listdir(directory)
    except OSError:
        return found
    for name in names:
        match = _BACKUP.fullmatch(name)
        if match:
            found.append((int(match.group(1)), directory / name))
    return sorted(found)


def _fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        if written <= 0:
            raise OSError(errno.EIO, "write wrote nothing")
        view = view[written:]


def _describe(exc: OSError) -> str:
    reason = exc.strerror or str(exc)
    where = exc.filename if exc.filename is not None else ""
    return f"{where}: {reason}" if where else reason


class EventLog:
    """The append-only, size-rotated JSONL event log in one folder (see the module docstring).

    Construction creates the folder if needed, repairs a torn last line, continues ``seq`` and
    proves the folder writable with a real write; it raises :class:`ConfigError` naming the
    folder and the operating system's reason when any of that fails.

    While running, :meth:`write` never raises for an ``OSError`` (disk full, folder removed or
    replaced, permissions): it returns the record anyway, sets ``healthy`` to False, counts
    ``failures`` (events whose record did not reach the disk), keeps ``last_error`` (the last
    problem seen; it stays after recovery) and tries again, reopening the file (and recreating
    the folder), on the next write. ``rotation_failures`` counts rotations that failed; the log
    then keeps growing the current file.

    Not thread-safe; :meth:`write` blocks for one ``fsync``.
    """

    def __init__(
        self, directory: str | Path, *, vehicle: str, max_bytes: int = 10_000_000, backups: int = 10
    ) -> None:
        if not isinstance(vehicle, str) or not vehicle:
            raise ConfigError(f"event log: vehicle name must be a non-empty string, got {vehicle!r}")
        if max_bytes < 1024:
            raise ConfigError(f"event log: max_bytes must be at least 1024, got {max_bytes}")
        if backups < 0:
            raise ConfigError(f"event log: backups must be 0 or more, got {backups}")
        self.directory = Path(directory)
        self.path = self.directory / CURRENT
        self.torn_path = self.directory / TORN
        self.vehicle = vehicle
        self.max_bytes = max_bytes
        self.backups = backups
        self.healthy = True
        self.failures = 0
        self.rotation_failures = 0
        self.last_error: str | None = None
        self.torn_bytes = 0
        self.previous: dict[str, Any] | None = None
        """The last record of the previous run, as found at open (None for a new log)."""
        self.previous_state: str | None = None
        """The state the previous run was last in (its last ``state`` record's ``to``), if the
        end of the log holds one."""
        """Bytes moved out of ``events.jsonl`` into ``events.jsonl.torn`` since construction."""
        self._pending_torn = 0
        self._replaced = False
        self._fd: int | None = None
        self._ino: tuple[int, int] | None = None
        self._size = 0
        self._seq = 0
        self._failed_since_ok = 0
        self._closed = False
        try:
            self._open()
            self._seq = self._last_seq()
            self._probe()
        except OSError as exc:
            self._drop_fd()
            raise ConfigError(f"event log folder {self.directory}: {_describe(exc)}") from exc
        if self._pending_torn:
            self._report_problems()

    @property
    def seq(self) -> int:
        """The ``seq`` of the last record handed out (0 before the first)."""
        return self._seq

    def write(self, event: Event) -> dict[str, Any]:
        """Append ``event`` as one line, flushed and fsynced before returning; return the record.

        ``healthy`` tells whether this record reached the disk. Never raises ``OSError``.
        """
        if self._closed:
            raise RuntimeError(f"event log {self.path} is closed")
        try:
            self._ensure_open()
        except OSError as exc:
            self._failed(exc)
            return self._record(event)
        if self._failed_since_ok or self._pending_torn or self._replaced:
            self._report_problems()
        record = self._record(event)
        self._append(record)
        return record

    def close(self) -> None:
        """Close the file. Further writes raise RuntimeError."""
        self._closed = True
        self._drop_fd()

    def __enter__(self) -> EventLog:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------------

    def _record(self, event: Event) -> dict[str, Any]:
        self._seq += 1
        return {
            "seq": self._seq,
            "utc": _utc_now(),
            "mono_s": round(time.monotonic(), 6),
            "vehicle": self.vehicle,
            "kind": event.kind,
            "severity": event.severity,
            "time_boot_ms": jsonable(event.time_boot_ms),
            "detail": jsonable(event.detail),
        }

    def _report_problems(self) -> None:
        """Write the log's own records for a torn tail found and for writes lost since the last
        good one, once the file can be written again."""
        if self._pending_torn:
            detail = {
                "problem": "torn_tail",
                "torn_bytes": self._pending_torn,
                "torn_file": str(self.torn_path),
            }
            if not self._append(self._record(Event("log", detail, severity="warning")), counted=False):
                return
            self._pending_torn = 0
        if self._failed_since_ok or self._replaced:
            detail = {"problem": "file_replaced"}
            if self._failed_since_ok:
                detail = {
                    "problem": "recovered",
                    "failed_writes": self._failed_since_ok,
                    "last_error": self.last_error,
                    "file_replaced": self._replaced,
                }
            if self._append(self._record(Event("log", detail, severity="warning")), counted=False):
                self._failed_since_ok = 0
                self._replaced = False

    def _append(self, record: dict[str, Any], *, counted: bool = True) -> bool:
        """Write one record; on OSError return False (and count it, if ``counted``: the log's
        own records are not)."""
        line = (to_json(record) + "\n").encode()
        try:
            self._ensure_open()
            if self._size > 0 and self._size + len(line) > self.max_bytes:
                self._rotate()
            assert self._fd is not None
            _write_all(self._fd, line)
            os.fsync(self._fd)
        except OSError as exc:
            self._failed(exc, counted=counted)
            return False
        self._size += len(line)
        self.healthy = True
        return True

    def _failed(self, exc: OSError, *, counted: bool = True) -> None:
        self.last_error = _describe(exc) if exc.filename is not None else f"{self.path}: {_describe(exc)}"
        if self.healthy:
            log.error("event log: cannot write: %s", self.last_error)
        self.healthy = False
        if counted:
            self.failures += 1
            self._failed_since_ok += 1
        if self._fd is not None:
            # take back a partly written line, so that no later line starts in its middle
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self._size)
        self._drop_fd()  # the next write reopens, and repairs a torn tail left behind

    def _drop_fd(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            with contextlib.suppress(OSError):
                os.close(fd)

    def _ensure_open(self) -> None:
        """Reopen when the file is closed or the path no longer names it (folder removed,
        file replaced)."""
        if self._fd is not None:
            try:
                st = os.stat(self.path)
            except OSError:
                st = None
            if st is not None and (st.st_dev, st.st_ino) == self._ino:
                return
            self._replaced = True
            log.warning("event log: %s was removed or replaced while open; starting it again", self.path)
            self._drop_fd()
        self._open()

    def _open(self) -> None:
        """Open ``events.jsonl`` for appending, creating the folder; move a torn tail to the
        torn file (counted in ``_pending_torn`` until a record reports it)."""
        created_dir = not self.directory.is_dir()
        self.directory.mkdir(parents=True, exist_ok=True)
        created = not self.path.exists()
        fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            st = os.fstat(fd)
            size = st.st_size
            good, _ = _last_record(fd, size) if size else (0, None)
            torn = size - good
            if torn > _MAX_TORN:
                raise OSError(
                    errno.EINVAL,
                    f"not an event log: its last {torn} bytes hold no complete record",
                    str(self.path),
                )
            if torn:
                fragment = os.pread(fd, torn, good)
                self._save_torn(fragment)
                os.ftruncate(fd, good)
                os.fsync(fd)
                self.torn_bytes += torn
                self._pending_torn += torn
                log.warning(
                    "event log: moved a torn last line (%d bytes) of %s to %s",
                    torn,
                    self.path,
                    self.torn_path,
                )
            if created or created_dir:
                _fsync_directory(self.directory)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        self._ino = (st.st_dev, st.st_ino)
        self._size = good

    def _save_torn(self, fragment: bytes) -> None:
        fd = os.open(self.torn_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            _write_all(fd, fragment.rstrip(b"\n").replace(b"\n", b"\\n") + b"\n")
            os.fsync(fd)
        finally:
            os.close(fd)

    def _last_seq(self) -> int:
        assert self._fd is not None
        _, record = _last_record(self._fd, self._size)
        if record is not None:
            self.previous = record
            self.previous_state = _last_state(self._fd, self._size)
            return int(record["seq"])
        for _, path in _backups(self.directory):
            fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
            try:
                _, record = _last_record(fd, os.fstat(fd).st_size)
            finally:
                os.close(fd)
            if record is not None:
                self.previous = record
                return int(record["seq"])
        return 0

    def _probe(self) -> None:
        """Prove the folder takes data (a read-only or full file system fails here)."""
        probe = self.directory / ".events-probe"
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
        try:
            _write_all(fd, b"\0" * _PROBE_BYTES)
            os.fsync(fd)
        finally:
            os.close(fd)
            with contextlib.suppress(OSError):
                os.unlink(probe)

    def _rotate(self) -> None:
        """events.jsonl -> events.1.jsonl -> ... -> events.<backups>.jsonl, the oldest deleted.

        On failure the current file stays open and keeps growing; the failure is counted."""
        assert self._fd is not None
        try:
            for index, path in _backups(self.directory):
                if index >= self.backups:
                    os.unlink(path)  # events.<backups>.jsonl is replaced below; beyond it, removed
            for index in range(self.backups - 1, 0, -1):
                source = self.directory / _backup_name(index)
                if source.exists():
                    os.replace(source, self.directory / _backup_name(index + 1))
            if self.backups > 0:
                os.replace(self.path, self.directory / _backup_name(1))
            else:
                os.unlink(self.path)
        except OSError as exc:
            self.rotation_failures += 1
            self.last_error = f"rotation failed: {_describe(exc)}"
            log.warning("event log: %s", self.last_error)
            return
        self._drop_fd()
        self._open()  # fsyncs the folder (the renames too); an OSError here fails this write


def read_events(directory: str | Path) -> list[dict[str, Any]]:
    """All records of the event log in ``directory``, oldest first, across the rotated files.

    Raises ValueError naming the file and line of a line that is not a JSON object.
    """
    directory = Path(directory)
    paths = [path for _, path in reversed(_backups(directory))]
    if (directory / CURRENT).exists():
        paths.append(directory / CURRENT)
    records: list[dict[str, Any]] = []
    for path in paths:
        with path.open("rb") as file:
            for number, line in enumerate(file, start=1):
                try:
                    value = json.loads(line)
                except ValueError as exc:
                    raise ValueError(f"{path}:{number}: not JSON: {exc}") from exc
                if not isinstance(value, dict):
                    raise ValueError(f"{path}:{number}: not a JSON object")
                records.append(value)
    return records
