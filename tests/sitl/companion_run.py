"""``companion run`` as a process beside a real SITL: what an operator starts on the companion.

:class:`CompanionRun` starts the service on the autopilot's companion port (SERIAL1 of an
:class:`~ardupilot.ArduCopterSitl`, the GCS being on SERIAL0) with an events folder and a status
file, and reads back what it says: its JSONL events, its status file, ``companion health``.
Waits are bounded on the wall clock and fail with the service's own output.
"""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
QUAD = ROOT / "airframes" / "arducopter-sitl-quad.yaml"
SDP = ROOT / "models" / "sdp"

Event = dict[str, Any]


class CompanionRun:
    """One ``companion run`` process; a context manager that stops it (SIGTERM) on leaving."""

    def __init__(self, connection: str, folder: Path, *, airframe: Path = QUAD,
                 models: Sequence[Path] = (SDP,), extra: Sequence[str] = ()) -> None:
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.events_file = folder / "events" / "events.jsonl"
        self.status_file = folder / "status.json"
        self.output = folder / "service.out"
        argv = [sys.executable, "-m", "companion.cli", "run", "--connection", connection,
                "--airframe", str(airframe), "--events-dir", str(folder / "events"),
                "--status-file", str(self.status_file), *extra]
        for m in models:
            argv += ["--model", str(m)]
        self._out = self.output.open("w")
        self.process = subprocess.Popen(argv, cwd=ROOT, stdout=self._out, stderr=subprocess.STDOUT)

    def __enter__(self) -> CompanionRun:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def stop(self, timeout_s: float = 20.0) -> int:
        """SIGTERM, then SIGKILL; the exit status."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)
        self._out.close()
        return self.process.returncode

    def tail(self, lines: int = 30) -> str:
        """The service's last lines of output, for a failure's message."""
        text = self.output.read_text(errors="replace").splitlines() if self.output.exists() else []
        return "\n".join(text[-lines:])

    def events(self, kind: str | None = None) -> list[Event]:
        """Its events so far (of one ``kind``)."""
        if not self.events_file.exists():
            return []
        out = []
        for line in self.events_file.read_text().splitlines():
            try:
                ev = json.loads(line)
            except ValueError:
                continue  # the line being written
            if kind is None or ev.get("kind") == kind:
                out.append(ev)
        return out

    def states(self) -> list[str]:
        """The states it went through, in order."""
        return [e["detail"]["to"] for e in self.events("state")]

    def status(self) -> dict[str, Any]:
        """Its status file now ({} before the first)."""
        try:
            return dict(json.loads(self.status_file.read_text()))
        except (OSError, ValueError):
            return {}

    def health(self) -> tuple[int, str]:
        """``companion health --status-file ... --streams``: its exit status and output."""
        p = subprocess.run([sys.executable, "-m", "companion.health", "--status-file", str(self.status_file),
                            "--streams"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        return p.returncode, p.stdout + p.stderr

    def wait(self, predicate: Callable[[], Any], timeout_s: float, what: str) -> Any:
        """Poll ``predicate`` until it is truthy; AssertionError naming ``what`` otherwise."""
        deadline = time.monotonic() + timeout_s
        while True:
            got = predicate()
            if got:
                return got
            if self.process.poll() is not None:
                raise AssertionError(f"the service exited ({self.process.returncode}) before {what}:\n"
                                     f"{self.tail()}")
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} within {timeout_s:g} s; states {self.states()[-8:]}:\n"
                                     f"{self.tail()}")
            time.sleep(0.1)

    def wait_state(self, state: str, timeout_s: float = 60.0) -> None:
        """Until its status file says ``state``."""
        self.wait(lambda: self.status().get("state") == state, timeout_s, f"state {state}")

    def wait_event(self, kind: str, timeout_s: float,
                   where: Callable[[Event], bool] = lambda e: True) -> Event:
        """The first event of ``kind`` for which ``where`` holds."""
        return self.wait(lambda: next((e for e in self.events(kind) if where(e)), None), timeout_s,
                         f"{kind} event")


class Relay:
    """A TCP relay between the service and the autopilot's companion port, as a cable or a
    router would be: :meth:`cut` drops the connection (the service sees the link go), and
    :meth:`restore` lets it connect again; :meth:`inject` sends bytes up to the autopilot on
    the service's link (another client of a shared link, a router's GCS)."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream_port = upstream_port
        self._listen = socket.create_server(("127.0.0.1", 0))
        self.port = int(self._listen.getsockname()[1])
        self._lock = threading.Lock()
        self._pair: tuple[socket.socket, socket.socket] | None = None
        self._open = threading.Event()
        self._open.set()
        self._stop = threading.Event()
        self.connections = 0
        threading.Thread(target=self._accept, name="relay", daemon=True).start()

    @property
    def connection(self) -> str:
        return f"tcp:127.0.0.1:{self.port}"

    def _accept(self) -> None:
        self._listen.settimeout(0.2)
        while not self._stop.is_set():
            try:
                down, _ = self._listen.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if not self._open.is_set():
                down.close()  # the cable is cut: refused, as the service's reconnects will find
                continue
            up = socket.create_connection(("127.0.0.1", self.upstream_port), timeout=5)
            with self._lock:
                self._pair = (down, up)
                self.connections += 1
            for a, b in ((down, up), (up, down)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)

    def cut(self) -> None:
        """Drop the connection and refuse new ones until :meth:`restore`."""
        self._open.clear()
        with self._lock:
            pair, self._pair = self._pair, None
        for s in pair or ():
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def restore(self) -> None:
        self._open.set()

    def inject(self, data: bytes) -> None:
        """Send ``data`` to the autopilot on the relayed connection."""
        with self._lock:
            if self._pair is None:
                raise RuntimeError("the relay has no connection to inject into")
            self._pair[1].sendall(data)

    def close(self) -> None:
        self._stop.set()
        self.cut()
        self._listen.close()
