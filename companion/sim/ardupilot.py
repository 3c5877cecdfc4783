"""A real ArduCopter SITL, as a process flown over MAVLink as a GCS: for the SITL tests
(``tests/sitl``), the benches and ``companion demo --sitl``.

:func:`find_launcher` finds the launcher (``$ARDUPILOT_SITL``, else
``../shared/sitl/arducopter-sitl`` beside this checkout, see its README).
:class:`ArduCopterSitl` starts it, connects to SERIAL0 (``tcp:127.0.0.1:5760 + 10 N``) as a GCS
(system 255), reads every message in a background thread and flies the vehicle: streams,
parameters, modes, arming, takeoff, GUIDED position and yaw targets, and SITL's own
disturbances (``SIM_SHOVE_*``, ``SIM_TWIST_*``, ``SIM_WIND_*``). The product connects to
SERIAL1 (:attr:`ArduCopterSitl.companion_connection`); ArduPilot routes between the two.

Data timing is the autopilot's clock (the latest ``time_boot_ms`` received), so the tests hold
at any ``--speedup`` and on a slow machine; ``time.monotonic()`` only bounds the waits. Every
wait is bounded and raises :class:`SitlError` with the latest STATUSTEXTs and the tail of SITL's
log. The process is stopped (SIGTERM, then SIGKILL) when the context exits, whatever happened,
and where ``setpriv`` exists it also dies with the process that started it.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import select
import shutil
import signal
import socket
import struct
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, TypeVar

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega

from companion.sim.launcher import locate

__all__ = [
    "COPTER_MODES",
    "DEFAULT_STREAMS",
    "ArduCopterSitl",
    "SitlError",
    "SitlTimeout",
    "find_launcher",
    "free_instance",
    "person_pull",
]

DEFAULT_LAUNCHER = Path(__file__).resolve().parents[2].parent / "shared" / "sitl" / "arducopter-sitl"
"""Where a checkout of this project finds the SITL it is developed against (``../shared``)."""


def person_pull(peak_m_s2: float, duration_s: float, ramp_s: float = 0.4) -> Callable[[float], float]:
    """A person pulling the payload down, as :meth:`ArduCopterSitl.shove`'s profile
    (``SIM_SHOVE_Z``, m/s², body z down): up over ``ramp_s``, held at ``peak_m_s2``, let go over
    ``ramp_s``; the force is the acceleration times the frame's mass."""

    def f(t: float) -> float:
        return peak_m_s2 * max(0.0, min(1.0, t / ramp_s, (duration_s - t) / ramp_s))

    return f


def free_instance(limit: int = 20) -> int:
    """The lowest instance number whose ports are free (:meth:`ArduCopterSitl.ports_free`)."""
    for n in range(limit):
        if ArduCopterSitl.ports_free(n):
            return n
    raise SitlError(f"no free SITL instance among 0..{limit - 1}: are other SITLs running?")


def find_launcher() -> tuple[Path | None, str]:
    """The ArduCopter SITL launcher (``$ARDUPILOT_SITL`` when set, else
    :data:`DEFAULT_LAUNCHER`), or None and one line saying what is missing."""
    return locate("ARDUPILOT_SITL", DEFAULT_LAUNCHER, "ArduCopter SITL")


T = TypeVar("T")

GCS_PORT = 5760  # SERIAL0; instance N adds 10 N
COMPANION_PORT = 5762  # SERIAL1
SERIAL2_PORT = 5763
PORT_STEP = 10

# ArduCopter's custom_mode numbers (ArduCopter/mode.h, the same as pymavlink's mode_mapping_acm)
COPTER_MODES: dict[str, int] = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
    "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "FLIP": 14, "AUTOTUNE": 15, "POSHOLD": 16,
    "BRAKE": 17, "THROW": 18, "AVOID_ADSB": 19, "GUIDED_NOGPS": 20, "SMART_RTL": 21,
    "FLOWHOLD": 22, "FOLLOW": 23, "ZIGZAG": 24, "SYSTEMID": 25, "AUTOROTATE": 26,
    "AUTO_RTL": 27, "TURTLE": 28,
}  # fmt: skip

# message id -> Hz asked for by request_streams() without arguments
DEFAULT_STREAMS: dict[int, float] = {
    30: 250.0,  # ATTITUDE
    32: 100.0,  # LOCAL_POSITION_NED
    105: 250.0,  # HIGHRES_IMU
    36: 100.0,  # SERVO_OUTPUT_RAW
    85: 50.0,  # POSITION_TARGET_LOCAL_NED
}

# MAVLink common.xml
_CMD_DO_SET_MODE = 176
_CMD_NAV_TAKEOFF = 22
_CMD_ARM_DISARM = 400
_CMD_SET_MESSAGE_INTERVAL = 511
_CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246
_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
_MODE_FLAG_SAFETY_ARMED = 128
_RESULT_ACCEPTED = 0
_RESULT_IN_PROGRESS = 5
_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
                 5: "IN_PROGRESS", 6: "CANCELLED"}  # fmt: skip
_PARAM_TYPE_REAL32 = 9
_FRAME_LOCAL_NED = 1
_MAV_TYPE_GCS = 6
_MAV_AUTOPILOT_INVALID = 8
_MAV_STATE_ACTIVE = 4
# POSITION_TARGET_TYPEMASK: a set bit ignores that field
_IGNORE_VEL = 8 | 16 | 32
_IGNORE_ACC = 64 | 128 | 256
_IGNORE_YAW = 1024
_IGNORE_YAW_RATE = 2048
TYPEMASK_POSITION = _IGNORE_VEL | _IGNORE_ACC | _IGNORE_YAW | _IGNORE_YAW_RATE  # 3576
TYPEMASK_POSITION_YAW = _IGNORE_VEL | _IGNORE_ACC | _IGNORE_YAW_RATE  # 2552

_TLOG_STAMP = struct.Struct(">Q")
_BOOT_US_LIMIT = 10**12  # a time_usec below this (11.6 days) counts from boot, above from 1970
_SHOVE_STEP_MS = 50


def _result_name(result: int | None) -> str:
    """MAV_RESULT's name for a COMMAND_ACK result."""
    return "no answer" if result is None else _RESULT_NAMES.get(result, str(result))


class SitlError(RuntimeError):
    """Raised when SITL does not start, answer or fly as asked (the message ends with its log)."""


class SitlTimeout(SitlError):
    """Raised when a wait ran out of time (SITL still running, the link still up)."""


class ArduCopterSitl:
    """One ArduCopter SITL process and a GCS link to it; a context manager.

    ``launcher`` is ``arducopter-sitl`` (or a script with its options); ``log_dir`` gets the
    process output (``sitl-N.log``) and its run folder (eeprom, dataflash logs). Entering starts
    SITL and connects; leaving stops it. ``defaults`` are extra ``.parm`` files applied at boot.
    """

    def __init__(
        self,
        launcher: str | Path,
        log_dir: str | Path,
        *,
        frame: str = "+",
        instance: int = 0,
        speedup: float = 1.0,
        defaults: Sequence[str | Path] = (),
        connect_timeout_s: float = 30.0,
    ) -> None:
        self.launcher = Path(launcher)
        if not (self.launcher.is_file() and os.access(self.launcher, os.X_OK)):
            raise SitlError(f"SITL launcher {self.launcher} is not an executable file")
        if instance < 0 or GCS_PORT + PORT_STEP * instance + 3 > 65535:
            raise ValueError(f"instance must be a small non-negative integer, not {instance}")
        if not speedup > 0:
            raise ValueError(f"speedup must be > 0, not {speedup}")
        self.defaults = tuple(Path(d) for d in defaults)
        for d in self.defaults:
            if not d.is_file():
                raise SitlError(f"defaults file {d} does not exist")
        self.log_dir = Path(log_dir)
        self.frame = frame
        self.instance = instance
        self.speedup = float(speedup)
        self.connect_timeout_s = connect_timeout_s
        self.target_system = 1
        self.target_component = 1
        self.log_path = self.log_dir / f"sitl-{instance}.log"

        self._proc: subprocess.Popen[bytes] | None = None
        self._log: BinaryIO | None = None
        self._conn: Any = None
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        self._rebooting = threading.Event()  # the TCP close that comes is SITL restarting
        self._send_lock = threading.Lock()
        self._cond = threading.Condition()
        # everything below is written by the reader thread under self._cond
        self._reader_error: str | None = None
        self._latest: dict[str, Any] = {}  # the autopilot's, by type
        self._latest_from: dict[tuple[int, int, str], Any] = {}  # anyone's, by sender and type
        self._counts: dict[str, int] = {}
        self._clock_ms = 0
        self._statustexts: deque[str] = deque(maxlen=2000)
        self._acks: deque[tuple[int, int, int]] = deque(maxlen=256)  # (seq, command, result)
        self._ack_seq = 0
        self._params: dict[str, float] = {}
        self._param_names: dict[int, str] = {}
        self._param_count = 0
        self._param_seq = 0
        self._param_last: dict[str, int] = {}
        self._tlog: BinaryIO | None = None
        self._tlog_records = 0
        self._bad_frames = 0
        self._connections = 0  # TCP connections to SITL so far (a reboot makes a new one)
        # flight state kept by the caller's thread
        self._ground_z: float | None = None
        self._hover_xy: tuple[float, float] | None = None
        self._target_z: float | None = None
        self._target_yaw: float | None = None

    # ------------------------------------------------------------------ life cycle

    @property
    def gcs_port(self) -> int:
        """SERIAL0's TCP port, where this harness is the GCS."""
        return GCS_PORT + PORT_STEP * self.instance

    @property
    def companion_connection(self) -> str:
        """Where the product under test connects: SERIAL1, ``tcp:127.0.0.1:5762 + 10 N``."""
        return f"tcp:127.0.0.1:{COMPANION_PORT + PORT_STEP * self.instance}"

    @property
    def pid(self) -> int | None:
        """SITL's process id while it runs."""
        return self._proc.pid if self._proc is not None and self._proc.poll() is None else None

    @staticmethod
    def ports_free(instance: int) -> bool:
        """Whether no one listens on the instance's SERIAL0..2 ports (another SITL, say)."""
        for port in (GCS_PORT, COMPANION_PORT, SERIAL2_PORT):
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    s.bind(("127.0.0.1", port + PORT_STEP * instance))
                except OSError as e:
                    if e.errno == errno.EADDRINUSE:
                        return False
                    raise
        return True

    def __enter__(self) -> ArduCopterSitl:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def start(self) -> None:
        """Start SITL, connect as a GCS and wait for its first HEARTBEAT."""
        if self._proc is not None:
            raise SitlError("this SITL was started already")
        if not self.ports_free(self.instance):
            raise SitlError(
                f"ports {self.gcs_port}..{self.gcs_port + 3} are in use: another SITL runs as instance "
                f"{self.instance}"
            )
        self.log_dir.mkdir(parents=True, exist_ok=True)
        rundir = self.log_dir / f"sitl-{self.instance}-run"
        rundir.mkdir(exist_ok=True)
        cmd = [
            str(self.launcher),
            "--frame",
            self.frame,
            "--instance",
            str(self.instance),
            "--speedup",
            f"{self.speedup:g}",
            "--rundir",
            str(rundir),
        ]
        for d in self.defaults:
            cmd += ["--defaults", str(d)]
        setpriv = shutil.which("setpriv")
        if setpriv is not None:  # SITL gets SIGTERM if the test process dies without cleaning up
            cmd = [setpriv, "--pdeathsig", "TERM", "--", *cmd]
        self._log = self.log_path.open("wb")
        try:
            self._proc = subprocess.Popen(
                cmd,
                stdin=subprocess.DEVNULL,
                stdout=self._log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
            self._connect()
            self._reader = threading.Thread(
                target=self._read_loop, name=f"sitl{self.instance}-reader", daemon=True
            )
            self._reader.start()
            self.wait_message("HEARTBEAT", timeout_s=self.connect_timeout_s)
        except BaseException:
            self.close()
            raise

    def _connect(self) -> None:
        """Connect to SERIAL0, retrying while SITL is not listening yet."""
        deadline = time.monotonic() + self.connect_timeout_s
        last: OSError | None = None
        while time.monotonic() < deadline:
            assert self._proc is not None
            if self._proc.poll() is not None:
                raise SitlError(f"SITL exited with code {self._proc.returncode} at start{self._tail()}")
            try:
                conn = mavutil.mavlink_connection(
                    f"tcp:127.0.0.1:{self.gcs_port}",
                    source_system=255,
                    source_component=190,
                    retries=0,
                    autoreconnect=False,
                )
            except OSError as e:
                last = e
                time.sleep(0.2)
                continue
            # MAVLink 2 from the first byte, without mavutil's switch on the first v2 frame
            # (which sets MAVLINK20 in os.environ and swaps its module-wide dialect)
            conn.mav = ardupilotmega.MAVLink(conn, srcSystem=255, srcComponent=190)
            conn.mav.robust_parsing = True
            conn.WIRE_PROTOCOL_VERSION = "2.0"
            conn.first_byte = False
            with self._send_lock:
                old, self._conn = self._conn, conn
            if old is not None:
                with contextlib.suppress(OSError):
                    old.close()
            with self._cond:
                self._connections += 1
            return
        raise SitlError(
            f"no TCP listener on {self.gcs_port} after {self.connect_timeout_s:.0f} s ({last}){self._tail()}"
        )

    def close(self) -> None:
        """Stop recording, the reader and SITL (SIGTERM, SIGKILL after 5 s). Safe to call twice."""
        self.stop_recording()
        self._stop.set()
        if self._reader is not None:
            self._reader.join(timeout=5.0)
            self._reader = None
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()
            self._conn = None
        proc = self._proc
        if proc is not None and proc.poll() is None:
            for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
                try:
                    os.killpg(proc.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    proc.wait(timeout=wait_s)
                    break
                except subprocess.TimeoutExpired:
                    continue
        if proc is not None:
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
        if self._log is not None:
            self._log.close()
            self._log = None

    # ------------------------------------------------------------------ reading

    def _read_loop(self) -> None:
        """The reader thread: every message into the state, the tlog; a GCS heartbeat at 1 Hz."""
        sock = self._conn.port
        next_heartbeat = 0.0
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_heartbeat:
                    next_heartbeat = now + 1.0
                    with self._send_lock:
                        self._conn.mav.heartbeat_send(
                            _MAV_TYPE_GCS, _MAV_AUTOPILOT_INVALID, 0, 0, _MAV_STATE_ACTIVE
                        )
                readable, _, _ = select.select([sock], [], [], 0.05)
                if not readable:
                    if self._proc is not None and self._proc.poll() is not None:
                        raise SitlError(f"SITL exited with code {self._proc.returncode}")
                    continue
                try:
                    data = sock.recv(65536)
                except BlockingIOError:
                    continue
                except OSError:
                    if not self._rebooting.is_set():
                        raise
                    data = b""
                if not data:
                    if not self._rebooting.is_set():
                        raise SitlError("SITL closed the TCP connection")
                    # SITL restarts its own process (execv: the same PID) and listens again
                    with self._cond:
                        self._latest.clear()
                        self._clock_ms = 0
                    self._connect()
                    sock = self._conn.port
                    continue
                msgs = self._conn.mav.parse_buffer(data) or []
                stamp = time.time_ns() // 1000  # tlogs are stamped in µs since 1970 (MAVProxy, QGC)
                with self._cond:
                    for m in msgs:
                        self._take(m, stamp)
                    self._cond.notify_all()
        except Exception as e:
            with self._cond:
                self._reader_error = f"{type(e).__name__}: {e}"
                self._cond.notify_all()

    def _take(self, m: Any, stamp_us: int) -> None:
        """One message into the state (called under self._cond)."""
        kind = m.get_type()
        if kind == "BAD_DATA":
            self._bad_frames += 1
            return
        if self._tlog is not None:
            self._tlog.write(_TLOG_STAMP.pack(stamp_us) + m.get_msgbuf())
            self._tlog_records += 1
        if kind == "STATUSTEXT":
            self._statustexts.append(m.text)
        source = (m.get_srcSystem(), m.get_srcComponent())
        self._latest_from[(*source, kind)] = m
        if source != (self.target_system, self.target_component):
            return
        self._latest[kind] = m
        self._counts[kind] = self._counts.get(kind, 0) + 1
        t_ms = getattr(m, "time_boot_ms", None)
        if t_ms is None:
            t_us = getattr(m, "time_usec", None)
            if t_us is not None and 0 < t_us < _BOOT_US_LIMIT:
                t_ms = t_us // 1000
        # the clock only goes forwards, but for a jump back by more than 10 s: a reboot
        if t_ms is not None and t_ms > 0 and (t_ms > self._clock_ms or t_ms < self._clock_ms - 10_000):
            self._clock_ms = int(t_ms)
        if kind == "COMMAND_ACK":
            self._ack_seq += 1
            self._acks.append((self._ack_seq, m.command, m.result))
        elif kind == "PARAM_VALUE":
            name = m.param_id
            self._params[name] = float(m.param_value)
            if 0 <= m.param_index < 65535:
                self._param_names[m.param_index] = name
            self._param_count = m.param_count
            self._param_seq += 1
            self._param_last[name] = self._param_seq

    def _check_alive(self) -> None:
        """Raise if SITL or the reader has stopped (called under self._cond)."""
        if self._reader_error is not None:
            raise SitlError(f"the MAVLink reader stopped: {self._reader_error}{self._tail()}")
        if self._conn is None:
            raise SitlError("SITL is not running (not started, or closed)")

    def _wait(self, predicate: Callable[[], T | None], timeout_s: float, what: str) -> T:
        """Wait until ``predicate()`` (run under the lock at each message) is not None/False."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                value = predicate()
                if value is not None and value is not False:
                    return value
                self._check_alive()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise SitlTimeout(f"timed out after {timeout_s:.1f} s waiting for {what}{self._tail()}")
                self._cond.wait(min(left, 0.25))

    def _tail(self, lines: int = 25) -> str:
        """The latest STATUSTEXTs and SITL log lines, to end an error message with."""
        texts = list(self._statustexts)[-10:]
        out = f"\n--- last STATUSTEXTs of instance {self.instance}: {texts}"
        return out + f"\n--- tail of {self.log_path}:\n{self.log_tail(lines)}"

    def log_tail(self, lines: int = 25) -> str:
        """The last ``lines`` lines SITL printed."""
        try:
            with self.log_path.open("rb") as f:
                f.seek(0, os.SEEK_END)
                f.seek(max(0, f.tell() - 16384))
                text = f.read().decode("utf-8", "replace")
        except OSError:
            return "(no log)"
        return "\n".join(text.splitlines()[-lines:])

    @property
    def time_boot_ms(self) -> int:
        """The autopilot's clock: the latest ``time_boot_ms`` (or boot ``time_usec``) received."""
        with self._cond:
            return self._clock_ms

    @property
    def statustexts(self) -> list[str]:
        """Every STATUSTEXT received (the latest 2000), oldest first."""
        with self._cond:
            return list(self._statustexts)

    @property
    def message_counts(self) -> dict[str, int]:
        """How many messages of each type the autopilot has sent on this link."""
        with self._cond:
            return dict(self._counts)

    def latest(self, kind: str, source: tuple[int, int] | None = None) -> Any:
        """The latest message of type ``kind`` (e.g. ``"ATTITUDE"``), or None.

        From the autopilot, or from ``source`` = (system, component): ArduPilot routes what the
        companion sends on SERIAL1 to this link too.
        """
        with self._cond:
            if source is None:
                return self._latest.get(kind)
            return self._latest_from.get((*source, kind))

    def wait_message(
        self, kind: str, timeout_s: float = 10.0, condition: Callable[[Any], bool] | None = None
    ) -> Any:
        """The next ``kind`` message from the autopilot (that meets ``condition``)."""
        with self._cond:
            start = self._counts.get(kind, 0)

        def arrived() -> Any:
            if self._counts.get(kind, 0) <= start:
                return None
            m = self._latest[kind]
            return m if condition is None or condition(m) else None

        return self._wait(arrived, timeout_s, f"{kind}")

    def sleep_sim(self, seconds: float, timeout_s: float | None = None) -> int:
        """Wait until the autopilot's clock has advanced by ``seconds``; return its time (ms).

        The wall-clock bound is ``timeout_s`` (default: 5× the time at the asked speedup + 10 s).
        """
        if timeout_s is None:
            timeout_s = 5.0 * seconds / self.speedup + 10.0
        target = self.time_boot_ms + round(seconds * 1000.0)
        return self._wait_clock(target, timeout_s)

    def _wait_clock(self, target_ms: int, timeout_s: float | None = None) -> int:
        if timeout_s is None:
            timeout_s = 5.0 * max(0, target_ms - self.time_boot_ms) / 1000.0 / self.speedup + 10.0
        return self._wait(
            lambda: self._clock_ms if self._clock_ms >= target_ms else None,
            timeout_s,
            f"autopilot time {target_ms} ms",
        )

    def measure_rates(self, seconds: float = 2.0) -> dict[str, float]:
        """Messages per second of autopilot time, by type, over the next ``seconds``."""
        with self._cond:
            c0, t0 = dict(self._counts), self._clock_ms
        self.sleep_sim(seconds)
        with self._cond:
            c1, t1 = dict(self._counts), self._clock_ms
        dt = max(t1 - t0, 1) / 1000.0
        return {k: (n - c0.get(k, 0)) / dt for k, n in sorted(c1.items())}

    # ------------------------------------------------------------------ recording

    def start_recording(self, path: str | Path) -> None:
        """Write every message received from now on to the tlog at ``path`` (µs since 1970 + frame)."""
        f = Path(path).open("wb")  # noqa: SIM115 (closed by stop_recording or close)
        with self._cond:
            if self._tlog is not None:
                f.close()
                raise SitlError("already recording")
            self._tlog = f
            self._tlog_records = 0

    def stop_recording(self) -> int:
        """Close the tlog; the number of records written (0 when none was being written)."""
        with self._cond:
            f, self._tlog = self._tlog, None
            n = self._tlog_records
        if f is None:
            return 0
        f.close()
        return n

    # ------------------------------------------------------------------ commands

    def _send(self, method: str, *args: Any) -> None:
        with self._send_lock:
            if self._conn is None:
                raise SitlError("SITL is not running (not started, or closed)")
            getattr(self._conn.mav, method)(*args)

    def command_long(
        self, command: int, *params: float, timeout_s: float = 6.0, attempt_s: float = 1.5
    ) -> int:
        """Send COMMAND_LONG (resent every ``attempt_s``); the final COMMAND_ACK result."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError("COMMAND_LONG has 7 parameters")
        deadline = time.monotonic() + timeout_s
        confirmation = 0
        while True:
            with self._cond:
                seq0 = self._ack_seq
            self._send(
                "command_long_send", self.target_system, self.target_component, command, confirmation, *p
            )

            def acked(seq0: int = seq0) -> int | None:
                for seq, cmd, result in reversed(self._acks):
                    if seq <= seq0:
                        break
                    if cmd == command and result != _RESULT_IN_PROGRESS:
                        return int(result) + 1  # +1: ACCEPTED (0) must not read as "not yet"
                return None

            left = deadline - time.monotonic()
            try:
                return self._wait(acked, min(attempt_s, max(left, 0.01)), f"COMMAND_ACK {command}") - 1
            except SitlTimeout:
                if time.monotonic() >= deadline:
                    raise
            confirmation = min(confirmation + 1, 255)

    def request_streams(self, rates: Mapping[int, float] | None = None) -> dict[int, int]:
        """MAV_CMD_SET_MESSAGE_INTERVAL for each ``{message id: Hz}`` (default :data:`DEFAULT_STREAMS`).

        Returns each id's COMMAND_ACK result; raises unless all are ACCEPTED. What arrives may be
        less than asked (measure it: :meth:`measure_rates`).
        """
        results: dict[int, int] = {}
        for msg_id, hz in (DEFAULT_STREAMS if rates is None else rates).items():
            interval_us = -1.0 if hz <= 0 else 1e6 / hz
            results[msg_id] = self.command_long(_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)
        refused = {k: _result_name(v) for k, v in results.items() if v != _RESULT_ACCEPTED}
        if refused:
            raise SitlError(f"SET_MESSAGE_INTERVAL refused for {refused}")
        return results

    def fetch_params(self, timeout_s: float = 120.0) -> dict[str, float]:
        """Every parameter, name -> value (PARAM_REQUEST_LIST, then PARAM_REQUEST_READ for gaps)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._param_names.clear()
        self._send("param_request_list_send", self.target_system, self.target_component)
        for _ in range(5):
            self._wait_params_settle(deadline)
            with self._cond:
                missing = sorted(set(range(self._param_count)) - set(self._param_names))
                if self._param_count and not missing:
                    return {name: self._params[name] for name in self._param_names.values()}
            if not self._param_count:
                raise SitlError(f"no PARAM_VALUE after PARAM_REQUEST_LIST{self._tail()}")
            for index in missing:
                self._send("param_request_read_send", self.target_system, self.target_component, b"", index)
        raise SitlError(
            f"{len(missing)} of {self._param_count} parameters never came (indexes "
            f"{missing[:10]}...){self._tail()}"
        )

    def _wait_params_settle(self, deadline: float) -> None:
        """Until every index has arrived, or none has for 3 s."""
        last_n, last_new = -1, time.monotonic()
        while True:
            with self._cond:
                n, count = len(self._param_names), self._param_count
            now = time.monotonic()
            if count and n >= count:
                return
            if n != last_n:
                last_n, last_new = n, now
            elif now - last_new > 3.0:
                return
            if now >= deadline:
                raise SitlError(f"parameters: {n} of {count} after the timeout{self._tail()}")
            with self._cond:
                self._check_alive()
                self._cond.wait(0.25)

    def param(self, name: str) -> float | None:
        """The latest value seen for parameter ``name`` (None if never seen)."""
        with self._cond:
            return self._params.get(name)

    def set_param(self, name: str, value: float, timeout_s: float = 10.0) -> float:
        """PARAM_SET, resent every second until its PARAM_VALUE echo; the echoed value."""
        if len(name) > 16:
            raise ValueError(f"parameter names have at most 16 characters: {name!r}")
        deadline = time.monotonic() + timeout_s
        with self._cond:
            seq0 = self._param_seq
        while True:
            self._send(
                "param_set_send",
                self.target_system,
                self.target_component,
                name.encode("ascii"),
                float(value),
                _PARAM_TYPE_REAL32,
            )
            left = deadline - time.monotonic()
            try:
                return self._wait(
                    lambda: self._params[name] if self._param_last.get(name, 0) > seq0 else None,
                    min(1.0, max(left, 0.01)),
                    f"PARAM_VALUE {name}",
                )
            except SitlTimeout as e:
                if time.monotonic() >= deadline:
                    raise SitlTimeout(
                        f"no PARAM_VALUE echo for {name} (an unknown parameter?): {e}"
                    ) from None

    # ------------------------------------------------------------------ flying

    @property
    def mode(self) -> int | None:
        """The custom_mode of the latest HEARTBEAT."""
        hb = self.latest("HEARTBEAT")
        return None if hb is None else int(hb.custom_mode)

    @property
    def armed(self) -> bool:
        """Whether the latest HEARTBEAT says armed."""
        hb = self.latest("HEARTBEAT")
        return hb is not None and bool(hb.base_mode & _MODE_FLAG_SAFETY_ARMED)

    @property
    def height(self) -> float | None:
        """Height (m, up) of the latest LOCAL_POSITION_NED above where the vehicle was armed."""
        pos = self.latest("LOCAL_POSITION_NED")
        if pos is None:
            return None
        return (self._ground_z if self._ground_z is not None else 0.0) - float(pos.z)

    def reboot(self, timeout_s: float = 60.0) -> None:
        """Reboot the autopilot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN 1) and follow it: SITL
        restarts its process, which closes its TCP ports and opens them again; the GCS link
        connects again. Returns at the rebooted autopilot's first HEARTBEAT; its parameters are
        kept, the vehicle is on the ground and the EKF starts again (arming is refused until it
        has a position, as after boot). ArduPilot refuses a reboot while armed: land first.

        Sent once, not resent: a resend that reached the new process would reboot it again."""
        if self.armed:
            raise SitlError("ArduPilot refuses a reboot while armed: land and disarm first")
        with self._cond:
            before, seq0 = self._connections, self._ack_seq
        self._rebooting.set()
        try:
            self._send("command_long_send", self.target_system, self.target_component,
                       _CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 0, 0, 0, 0, 0, 0)

            def refused() -> int | None:
                for seq, cmd, result in reversed(self._acks):
                    if seq <= seq0:
                        break
                    if cmd == _CMD_PREFLIGHT_REBOOT_SHUTDOWN and result not in (_RESULT_ACCEPTED,
                                                                                _RESULT_IN_PROGRESS):
                        return int(result) + 1
                return None

            got = self._wait(lambda: refused() or (self._connections > before), timeout_s,
                             "SITL to restart and listen again")
            if got is not True:
                raise SitlError(f"the reboot was refused: {_result_name(int(got) - 1)}{self._tail()}")
            self.wait_message("HEARTBEAT", timeout_s)
        finally:
            self._rebooting.clear()
        self._ground_z = self._hover_xy = self._target_z = self._target_yaw = None

    def set_mode(self, mode: str | int, timeout_s: float = 15.0) -> None:
        """Switch to ``mode`` (a name of :data:`COPTER_MODES` or a number) and see it in HEARTBEAT."""
        number = self._mode_number(mode)
        deadline = time.monotonic() + timeout_s
        while True:
            if self.mode == number:
                return
            left = deadline - time.monotonic()
            if left <= 0:
                raise SitlTimeout(
                    f"mode {mode} not taken after {timeout_s:.0f} s (now {self.mode}){self._tail()}"
                )
            result = self.command_long(
                _CMD_DO_SET_MODE, _MODE_FLAG_CUSTOM_MODE_ENABLED, number, timeout_s=max(left, 0.1)
            )
            if result == _RESULT_ACCEPTED:
                try:
                    self.wait_message(
                        "HEARTBEAT",
                        min(3.0, max(deadline - time.monotonic(), 0.1)),
                        lambda hb: int(hb.custom_mode) == number,
                    )
                    return
                except SitlTimeout:
                    continue  # overwritten (INITIAL_MODE at boot): ask again
            else:
                self.sleep_sim(1.0, timeout_s=max(deadline - time.monotonic(), 0.1))

    @staticmethod
    def _mode_number(mode: str | int) -> int:
        if isinstance(mode, int):
            return mode
        try:
            return COPTER_MODES[mode.upper()]
        except KeyError:
            raise ValueError(f"unknown ArduCopter mode {mode!r}: one of {sorted(COPTER_MODES)}") from None

    def arm(self, timeout_s: float = 90.0) -> None:
        """MAV_CMD_COMPONENT_ARM_DISARM every 2 s of autopilot time until HEARTBEAT says armed.

        SITL refuses ("Need Position Estimate") for ~30-40 s after boot, until the EKF has a
        position. Where the vehicle is now becomes the ground reference of :attr:`height`.
        """
        deadline = time.monotonic() + timeout_s
        result: int | None = None
        while not self.armed:
            left = deadline - time.monotonic()
            if left <= 0:
                refusals = [t for t in self.statustexts if "arm" in t.lower()][-3:]
                raise SitlTimeout(
                    f"not armed after {timeout_s:.0f} s (last result "
                    f"{_result_name(result)}, {refusals}){self._tail()}"
                )
            result = self.command_long(_CMD_ARM_DISARM, 1, timeout_s=max(left, 0.1))
            t_next = self.time_boot_ms + 2000

            def armed_or_retry(t_next: int = t_next) -> bool:
                return self._armed_locked() or self._clock_ms >= t_next

            try:
                self._wait(armed_or_retry, max(deadline - time.monotonic(), 0.1), "armed")
            except SitlTimeout:
                continue  # the loop raises with the refusals
        pos = self.latest("LOCAL_POSITION_NED")
        self._ground_z = None if pos is None else float(pos.z)

    def _armed_locked(self) -> bool:
        """Whether the latest HEARTBEAT says armed (called under self._cond)."""
        hb = self._latest.get("HEARTBEAT")
        return hb is not None and bool(hb.base_mode & _MODE_FLAG_SAFETY_ARMED)

    def takeoff(
        self, height_m: float, timeout_s: float = 60.0, tolerance_m: float = 0.1, settle_s: float = 2.0
    ) -> None:
        """MAV_CMD_NAV_TAKEOFF to ``height_m``; wait until within ``tolerance_m`` for ``settle_s``.

        Armed and in GUIDED first (DISARM_DELAY disarms an idle vehicle after 10 s). The point
        reached is the hover point that :meth:`goto_z` and :meth:`set_yaw` hold.
        """
        result = self.command_long(_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, height_m)
        if result != _RESULT_ACCEPTED:
            raise SitlError(
                f"NAV_TAKEOFF {height_m} m: {_result_name(result)} (armed "
                f"{self.armed}, mode {self.mode}){self._tail()}"
            )
        if self._ground_z is None:
            pos = self.wait_message("LOCAL_POSITION_NED", 10.0)
            self._ground_z = float(pos.z)
        self._target_z = self._ground_z - height_m
        self._wait_height(height_m, timeout_s, tolerance_m, settle_s)
        pos = self.latest("LOCAL_POSITION_NED")
        self._hover_xy = (float(pos.x), float(pos.y))

    def _wait_height(self, height_m: float, timeout_s: float, tolerance_m: float, settle_s: float) -> None:
        assert self._ground_z is not None
        z_target = self._ground_z - height_m
        since: list[int | None] = [None]

        def settled() -> bool:
            pos = self._latest.get("LOCAL_POSITION_NED")
            if pos is None:
                return False
            if abs(float(pos.z) - z_target) > tolerance_m:
                since[0] = None
                return False
            if since[0] is None:
                since[0] = int(pos.time_boot_ms)
            return bool(pos.time_boot_ms - since[0] >= settle_s * 1000)

        self._wait(settled, timeout_s, f"a steady height of {height_m} m (±{tolerance_m} m for {settle_s} s)")

    def hover(self, height_m: float = 5.0, timeout_s: float = 150.0) -> float:
        """From boot to a steady hover: streams, GUIDED, arm, take off. The wall seconds it took.

        One call, bounded by ``timeout_s`` in all; a failure raises :class:`SitlError` saying
        which step failed, with the STATUSTEXTs and the SITL log tail.
        """
        t_start = time.monotonic()
        deadline = t_start + timeout_s
        step = "the first HEARTBEAT"

        def left() -> float:
            return max(deadline - time.monotonic(), 0.1)

        try:
            if self.latest("HEARTBEAT") is None:
                self.wait_message("HEARTBEAT", left())
            # a mode set before "ArduPilot Ready" (~2.5 s) is overwritten by INITIAL_MODE
            step = "ArduPilot Ready"
            self._wait(
                lambda: (
                    True
                    if self._clock_ms >= 8000 or any("ArduPilot Ready" in t for t in self._statustexts)
                    else None
                ),
                left(),
                "ArduPilot Ready",
            )
            step = "the streams"
            self.request_streams()
            step = "GUIDED"
            self.set_mode("GUIDED", timeout_s=min(left(), 30.0))
            step = "arming"
            self.arm(timeout_s=left())
            if self.mode != COPTER_MODES["GUIDED"]:
                step = "GUIDED after arming"
                self.set_mode("GUIDED", timeout_s=min(left(), 5.0))
            step = f"the takeoff to {height_m} m"
            self.takeoff(height_m, timeout_s=left())
        except SitlError as e:
            raise SitlError(
                f"boot to hover (instance {self.instance}, frame {self.frame}) failed at {step} after "
                f"{time.monotonic() - t_start:.1f} s: {e}"
            ) from None
        return time.monotonic() - t_start

    def _position_target(self, z: float, yaw: float | None) -> None:
        if self._hover_xy is None:
            pos = self.latest("LOCAL_POSITION_NED")
            if pos is None:
                raise SitlError("no LOCAL_POSITION_NED yet: no hover point to hold")
            self._hover_xy = (float(pos.x), float(pos.y))
        x, y = self._hover_xy
        mask = TYPEMASK_POSITION if yaw is None else TYPEMASK_POSITION_YAW
        self._send(
            "set_position_target_local_ned_send",
            0,
            self.target_system,
            self.target_component,
            _FRAME_LOCAL_NED,
            mask,
            x,
            y,
            z,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0 if yaw is None else yaw,
            0.0,
        )

    def goto_z(self, up_m: float, wait: bool = True, timeout_s: float = 30.0) -> None:
        """GUIDED: hold x, y at the hover point and go to ``up_m`` above the arming point.

        A position-only target; once :meth:`set_yaw` has set a yaw, the target carries it too.
        With ``wait``, returns when within 0.1 m for 1 s.
        """
        if self._ground_z is None:
            raise SitlError("goto_z before arming: no ground reference")
        self._target_z = self._ground_z - up_m
        self._position_target(self._target_z, self._target_yaw)
        if wait:
            self._wait_height(up_m, timeout_s, 0.1, 1.0)

    def set_yaw(
        self, deg: float, wait: bool = True, timeout_s: float = 30.0, tolerance_deg: float = 2.0
    ) -> None:
        """GUIDED: turn to ``deg`` (0 north, clockwise) at the hover point and height."""
        yaw = math.remainder(math.radians(deg), 2 * math.pi)
        z = self._target_z
        if z is None:
            pos = self.latest("LOCAL_POSITION_NED")
            if pos is None:
                raise SitlError("no LOCAL_POSITION_NED yet: no height to hold")
            z = float(pos.z)
        self._target_yaw = yaw
        self._position_target(z, yaw)
        if wait:

            def turned() -> bool:
                att = self._latest.get("ATTITUDE")
                return att is not None and abs(math.remainder(att.yaw - yaw, 2 * math.pi)) < math.radians(
                    tolerance_deg
                )

            self._wait(turned, timeout_s, f"yaw {deg}°")

    # ------------------------------------------------------------------ disturbances

    def shove(
        self, accel_profile: Callable[[float], float], duration_s: float, axis: str = "Z"
    ) -> list[tuple[int, float]]:
        """A person pulling: ``SIM_SHOVE_<axis>`` (m/s², body frame, z down) = ``accel_profile(t)``.

        Sets the axis to ``accel_profile(0)``, then ``SIM_SHOVE_TIME`` to the whole duration
        (the shove starts then), then updates the axis every 50 ms of autopilot time from the
        profile at the autopilot time elapsed. Returns the ``(time_boot_ms, value)`` actually set
        (each time that of its PARAM_VALUE echo), ending with ``(end, 0.0)`` where SITL stops it.
        """
        return self._pulse("SIM_SHOVE", accel_profile, duration_s, axis)

    def twist(
        self, profile: Callable[[float], float], duration_s: float, axis: str = "Z"
    ) -> list[tuple[int, float]]:
        """A twist: ``SIM_TWIST_<axis>`` (rotational acceleration) over time, as :meth:`shove`."""
        return self._pulse("SIM_TWIST", profile, duration_s, axis)

    def _pulse(
        self, prefix: str, profile: Callable[[float], float], duration_s: float, axis: str
    ) -> list[tuple[int, float]]:
        axis = axis.upper()
        if axis not in ("X", "Y", "Z"):
            raise ValueError(f"axis is X, Y or Z, not {axis!r}")
        duration_ms = round(duration_s * 1000.0)
        if duration_ms <= 0:
            raise ValueError(f"duration must be > 0, not {duration_s}")
        name = f"{prefix}_{axis}"
        v0 = float(profile(0.0))
        self.set_param(name, v0)
        self.set_param(f"{prefix}_TIME", duration_ms)
        t0 = self.time_boot_ms
        end = t0 + duration_ms
        truth = [(t0, v0)]
        k = 1
        while t0 + _SHOVE_STEP_MS * k < end:
            now = self._wait_clock(t0 + _SHOVE_STEP_MS * k)
            if now >= end:
                break
            value = float(profile((now - t0) / 1000.0))
            self.set_param(name, value)
            truth.append((self.time_boot_ms, value))
            k = max(k + 1, (self.time_boot_ms - t0) // _SHOVE_STEP_MS + 1)
        self._wait_clock(end)
        self.set_param(name, 0.0)
        truth.append((end, 0.0))
        return truth

    def wind(self, speed: float, direction_deg: float = 0.0, turbulence: float = 0.0) -> None:
        """SITL wind: ``SIM_WIND_SPD`` (m/s), ``SIM_WIND_DIR`` (deg, from), ``SIM_WIND_TURB``."""
        self.set_param("SIM_WIND_DIR", direction_deg)
        self.set_param("SIM_WIND_TURB", turbulence)
        self.set_param("SIM_WIND_SPD", speed)
