"""A real PX4 SITL (its built-in SIH quadrotor), as a process flown over MAVLink as a GCS: for
the SITL tests (``tests/sitl``) and the benches.

:func:`find_launcher` finds the launcher (``$PX4_SITL``, else ``../shared/px4-sitl/px4-sitl``
beside this checkout; see its README). :class:`Px4Sitl` starts it, listens for its GCS link
(PX4 sends to ``127.0.0.1:14550``), reads every message in a background thread, and flies it:
arm, take off (PX4 then switches itself to AUTO.LOITER), land, parameters, commands. The
product connects to the onboard link (:attr:`Px4Sitl.companion_connection`:
``udpin:127.0.0.1:14540 + N``).

A person: SIH has no shove parameter; raising ``SIH_MASS`` loads the vehicle as a downward
pull of about Δm·g (the README's suggestion). PX4 writes its parameters to a file after each
change and exits when a change lands during the write (measured: set every 50 ms along a
profile, it exited within a second; 0.3 s apart, within a few pulls), so :meth:`Px4Sitl.pull`
is a step: two writes :data:`PARAM_SPACING_S` apart.

Where the launcher's ``bin/px4-*`` command links were flattened into small files by a copy
(they read ``px4``: what a link pointed at), PX4's start-up script cannot run them; the
harness makes the links again in its own folder and puts it first on ``PATH``.

Times are PX4's own (``time_boot_ms``): its lockstep simulation slows down with a busy machine.
"""

from __future__ import annotations

import math
import os
import subprocess
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, TypeVar

from pymavlink import mavutil

from companion import vehicle
from companion.sim.launcher import locate

__all__ = ["Px4Sitl", "Px4SitlError", "find_launcher"]

T = TypeVar("T")

DEFAULT_LAUNCHER = Path(__file__).resolve().parents[2].parent / "shared" / "px4-sitl" / "px4-sitl"
GCS_PORT = 14550  # where PX4's GCS link sends (every instance: run one at a time)
ONBOARD_PORT = 14540  # + instance: where its onboard link sends
_CMD_ARM_DISARM = 400
_CMD_NAV_TAKEOFF = 22
_CMD_NAV_LAND = 21
_RESULT_IN_PROGRESS = 5
_PARAM_TYPE_REAL32 = 9
PARAM_SPACING_S = 1.0
"""The least time between two parameter writes: PX4 saves its parameters a moment after each
change, and exits when the next change lands while it verifies the file (measured: writes 0.3 s
apart killed it within a few pulls; every 50 ms, within a second)."""


class Px4SitlError(RuntimeError):
    """Raised when PX4 SITL does not start, answer or fly as asked (the message ends with its log)."""


def find_launcher() -> tuple[Path | None, str]:
    """The PX4 SITL launcher (``$PX4_SITL`` when set, else :data:`DEFAULT_LAUNCHER`), or None
    and one line saying what is missing."""
    return locate("PX4_SITL", DEFAULT_LAUNCHER, "PX4 SITL")


class Px4Sitl:
    """One PX4 SITL process and a GCS link to it; a context manager."""

    def __init__(self, launcher: Path, log_dir: Path, *, instance: int = 0,
                 params: Mapping[str, float] | None = None) -> None:
        self.launcher = launcher
        self.log_dir = log_dir
        self.instance = instance
        self.params = {"MIS_TAKEOFF_ALT": 5.0, **(params or {})}
        self.system_id = instance + 1
        self._proc: subprocess.Popen[bytes] | None = None
        self._gcs: Any = None
        self._lock = threading.Condition()
        self._latest: dict[str, Any] = {}
        self._texts: list[str] = []
        self._acks: list[Any] = []
        self._clock_ms = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def companion_connection(self) -> str:
        return f"udpin:127.0.0.1:{ONBOARD_PORT + self.instance}"

    def __enter__(self) -> Px4Sitl:
        self.start()
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- process ------------------------------------------------------------------------------

    def _aliases(self) -> Path | None:
        """A folder of ``px4-*`` links to the binary where the launcher's were flattened."""
        bindir = self.launcher.parent / "bin"
        flat = [p for p in bindir.glob("px4-*") if not p.is_symlink() and p.stat().st_size < 16
                and p.read_text(errors="replace").strip() == "px4"]
        if not flat:
            return None
        alias = self.log_dir / "alias"
        alias.mkdir(parents=True, exist_ok=True)
        for p in flat:
            link = alias / p.name
            if not link.exists():
                link.symlink_to(bindir / "px4")
        return alias

    def start(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        alias = self._aliases()
        if alias is not None:
            env["PATH"] = f"{alias}{os.pathsep}{env.get('PATH', '')}"
        argv = [str(self.launcher), "--instance", str(self.instance)]
        for k, v in self.params.items():
            argv += ["--param", f"{k}={v:g}"]
        self._gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{GCS_PORT}", source_system=255,
                                               source_component=190)
        self._log = (self.log_dir / f"px4-{self.instance}.log").open("wb")
        self._proc = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT, env=env)
        self._thread = threading.Thread(target=self._read, name="px4-gcs", daemon=True)
        self._thread.start()
        self.wait(lambda: self._latest.get("HEARTBEAT"), 60.0, "the first HEARTBEAT")

    def close(self) -> None:
        self._stop.set()
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(5)
        if self._thread is not None:
            self._thread.join(5)
        if self._gcs is not None:
            self._gcs.close()
        if hasattr(self, "_log"):
            self._log.close()

    def log_tail(self, lines: int = 20) -> str:
        path = self.log_dir / f"px4-{self.instance}.log"
        text = path.read_text(errors="replace").splitlines() if path.exists() else []
        return "\n".join(text[-lines:])

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                m = self._gcs.recv_match(blocking=True, timeout=0.2)
            except OSError:
                return
            if m is None or m.get_srcSystem() != self.system_id:
                continue
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.get_srcComponent() != 1:
                continue  # PX4's other components (its camera, gimbal links) beat with mode 0
            with self._lock:
                self._latest[kind] = m
                t = getattr(m, "time_boot_ms", None)
                if t is not None and kind != "PARAM_VALUE":
                    self._clock_ms = max(self._clock_ms, int(t))
                if kind == "STATUSTEXT":
                    self._texts.append(str(m.text))
                elif kind == "COMMAND_ACK":
                    self._acks.append(m)
                self._lock.notify_all()

    # -- reading ------------------------------------------------------------------------------

    def wait(self, predicate: Callable[[], T | None], timeout_s: float, what: str) -> T:
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while True:
                got = predicate()
                if got:
                    return got
                if self._proc is not None and self._proc.poll() is not None:
                    raise Px4SitlError(f"PX4 exited ({self._proc.returncode}) waiting for {what}:\n"
                                       f"{self.log_tail()}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise Px4SitlError(f"timed out after {timeout_s:g} s waiting for {what}:\n"
                                       f"{self.log_tail()}")
                self._lock.wait(min(left, 0.2))

    @property
    def time_boot_ms(self) -> int:
        with self._lock:
            return self._clock_ms

    def latest(self, kind: str) -> Any:
        with self._lock:
            return self._latest.get(kind)

    @property
    def statustexts(self) -> list[str]:
        with self._lock:
            return list(self._texts)

    @property
    def armed(self) -> bool:
        hb = self.latest("HEARTBEAT")
        return hb is not None and bool(hb.base_mode & 128)

    @property
    def mode(self) -> str:
        hb = self.latest("HEARTBEAT")
        return "?" if hb is None else vehicle.mode_name("px4", int(hb.custom_mode))

    @property
    def height(self) -> float:
        p = self.latest("LOCAL_POSITION_NED")
        return math.nan if p is None else -float(p.z)

    def sleep_sim(self, seconds: float) -> int:
        """Until PX4's clock has run ``seconds`` on (its lockstep may run slower than the wall)."""
        target = self.time_boot_ms + round(seconds * 1000)
        self.wait(lambda: self._clock_ms >= target, 10 * seconds + 30, f"{seconds:g} s of PX4 time")
        return self.time_boot_ms

    # -- flying ---------------------------------------------------------------------------------

    def command_long(self, command: int, *params: float, timeout_s: float = 10.0) -> int:
        """Send a COMMAND_LONG; its final result (after any IN_PROGRESS)."""
        with self._lock:
            seen = len(self._acks)
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self._gcs.mav.command_long_send(self.system_id, 1, command, 0, *p)

        def final() -> int | None:
            for a in self._acks[seen:]:
                if a.command == command and a.result != _RESULT_IN_PROGRESS:
                    return int(a.result) + 1  # + 1: ACCEPTED (0) is truthy for wait()
            return None

        return self.wait(final, timeout_s, f"the ACK of command {command}") - 1

    def set_param(self, name: str, value: float) -> int:
        """PARAM_SET; the ``time_boot_ms`` PX4's clock read when its echo came."""
        self._gcs.mav.param_set_send(self.system_id, 1, name.encode(), float(value), _PARAM_TYPE_REAL32)
        self.wait(lambda: (m := self._latest.get("PARAM_VALUE")) is not None and m.param_id == name
                  and abs(float(m.param_value) - value) < 1e-4, 10.0, f"{name} = {value:g}")
        return self.time_boot_ms

    def hover(self, timeout_s: float = 120.0) -> None:
        """Arm, take off to MIS_TAKEOFF_ALT, and wait for AUTO.LOITER at that height."""
        deadline = time.monotonic() + timeout_s
        while not self.armed:
            if time.monotonic() > deadline:
                raise Px4SitlError(f"not armed within {timeout_s:g} s:\n{self.log_tail()}")
            self.command_long(_CMD_ARM_DISARM, 1, timeout_s=5.0)
            time.sleep(1.0)
        nan = math.nan
        result = self.command_long(_CMD_NAV_TAKEOFF, -1, 0, 0, nan, nan, nan, nan)
        if result != 0:
            raise Px4SitlError(f"NAV_TAKEOFF: result {result}:\n{self.log_tail()}")
        height = self.params["MIS_TAKEOFF_ALT"]
        self.wait(lambda: self.mode == "AUTO.LOITER" and self.height > height - 0.3,
                  max(deadline - time.monotonic(), 1.0), f"AUTO.LOITER at {height:g} m")

    def land(self, timeout_s: float = 120.0) -> None:
        """NAV_LAND, until PX4 has disarmed itself on the ground."""
        self.command_long(_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        self.wait(lambda: not self.armed, timeout_s, "landed and disarmed")

    def pull(self, extra_kg: float, hold_s: float = 1.2) -> list[tuple[int, float]]:
        """A person pulling down about ``extra_kg`` · g for ``hold_s``: ``SIH_MASS`` raised, then
        set back, two parameter writes at least :data:`PARAM_SPACING_S` apart. The
        (time_boot_ms, mass) set."""
        base = float(self.params.get("SIH_MASS", 1.0))
        truth = [(self.set_param("SIH_MASS", base + extra_kg), base + extra_kg)]
        self.sleep_sim(max(hold_s, PARAM_SPACING_S))
        truth.append((self.set_param("SIH_MASS", base), base))
        self.sleep_sim(PARAM_SPACING_S)
        return truth
