"""The live service's CPU use and detection-to-hold latency: ``companion run`` against the fake
autopilot (``companion sim serve``), each its own process, over loopback UDP.

    .venv/bin/python bench/latency.py [--runs 3] [--pulls 12] [--hover-s 60] [--streams 250/50/250]
        [--airframe airframes/f550-hexa.yaml] [--model models/sdp] [--link-floor]
        [--cprofile service.prof] [--inherit-env] [--skip-cpu] [--skip-latency] [--no-read-pacing]
        [--network auto|numpy]
    .venv/bin/python bench/latency.py --block-costs

The airframe is a copy of ``--airframe`` (default f550-hexa: ArduPilot, GUIDED hold, servo
release) with its ATTITUDE / LOCAL_POSITION_NED / HIGHRES_IMU rates set to ``--streams``; the
rest is kept. Both processes read that copy: the fake simulates the scenario at 1 kHz and
streams it at those rates, the service asks for them and runs its 1 kHz TID on them.

The service runs with the environment the systemd unit gives it (``OPENBLAS_NUM_THREADS=1``,
``PYTHONUNBUFFERED=1``, ``PYTHONDONTWRITEBYTECODE=1``; ``--inherit-env``: this one as it is).

Each run has two parts.

**CPU.** The service starts first, then the fake flies ``hover`` for ``--hover-s`` + 12 s. Once
the service is in state ``ready`` (+1 s), utime + stime of each process (``/proc/<pid>/stat``,
all threads) are read, again ``--hover-s`` later; the difference over the wall-clock window is
its CPU use in % of one core. The service's start-up is outside the window, and so is the
fake's simulation (it is done before its telemetry starts). The rates are the service's own
measurement (its status file at the end of the window). ``--link-floor`` adds, per run, the
same window for ``companion record`` in the service's place: the link alone (the same stream
requests, every datagram received, parsed and decoded; a tlog written every 0.1 s).

**Latency.** ``--pulls`` times, a fresh pair (the service releases once, then waits for an
``enable`` that only MQTT can give, so one pull per service): the service, then the fake
flying ``sdp`` (one pull; seed ``100 * run + i``), with a relay in this process between them
(fake → relay → service, and back). The relay stamps every datagram: the kernel's receive time
(``SO_TIMESTAMPNS``) and the time its ``sendto`` to the other side returned (on loopback the
datagram is then in the receiver's socket buffer). Definitions:

* the detection: the service's ``detection`` event (``acted: true``) in its event log; its
  ``time_boot_ms`` is the autopilot time of the last TID sample the detector used;
* the datagram that completes it: the first datagram forwarded to the service after which every
  stream the aligner needs (ATTITUDE, LOCAL_POSITION_NED, HIGHRES_IMU) has a sample stamped at
  or after that time (stamps as :func:`companion.resample.stream_sample` reads them): the
  aligner cannot emit that TID sample before it, and the service's pipeline runs as soon as it
  can (``DetectionPath.pull_due``);
* the hold command datagram: the first COMMAND_LONG from the service with MAV_CMD_DO_SET_MODE
  (176) or MAV_CMD_DO_REPOSITION (192);
* latency = kernel receive time of the hold datagram at the relay − the time the relay's
  ``sendto`` of the completing datagram returned. It is the service's own time (its socket to
  its socket) plus two loopback hops; the relay's forwarding time is shown apart.

Prints one table per part, per run and the median over runs, and the pooled pulls' p50/p99/max.
``--cprofile PATH`` runs the first CPU run's service under ``python -m cProfile -o PATH`` (its
CPU figure is then inflated by the profiler) and prints its top functions. ``--block-costs``
(alone, no service) replays a simulated hover of the same airframe through the service's
:class:`~companion.interaction.DetectionPath` in this process, pulling after every detector
step as the service does, or after every k steps, and prints its CPU per second of telemetry:
what pulling in larger blocks would save (and the detection latency it would add, up to
k − 1 steps of 10 ms).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import select
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.link import Parser
from companion.messages import MAV_CMD_DO_REPOSITION, MAV_CMD_DO_SET_MODE, CommandLong
from companion.profile import load_profile
from companion.resample import REQUIRED, stream_sample

ROOT = Path(__file__).resolve().parent.parent
CLK_TCK = os.sysconf("SC_CLK_TCK")
SO_TIMESTAMPNS = 35  # Linux <asm-generic/socket.h>; Python's socket module does not name it
HOLDS = (MAV_CMD_DO_SET_MODE, MAV_CMD_DO_REPOSITION)
STREAM_KEYS = ("attitude_hz", "local_position_ned_hz", "highres_imu_hz")
UNIT_ENV = {"PYTHONUNBUFFERED": "1", "PYTHONDONTWRITEBYTECODE": "1", "OPENBLAS_NUM_THREADS": "1"}
"""What systemd/handover-companion.service (and the Dockerfile) set: the service runs with it
unless ``unit_env=False``."""


# -- processes (memory.py uses these too) ---------------------------------------------------------


SERVICE_ARGS: list[str] = []
"""Extra ``companion run`` arguments for every service started (``--no-read-pacing``,
``--network``)."""


def companion_cmd(*args: str, cprofile: str | None = None) -> list[str]:
    prof = ["-m", "cProfile", "-o", cprofile] if cprofile else []
    return [sys.executable, *prof, "-m", "companion.cli", *args]


def airframe_copy(src: Path, rates: Sequence[float], folder: Path) -> Path:
    """``src`` with its three required stream rates replaced (the comments and the rest kept)."""
    text = src.read_text()
    for key, hz in zip(STREAM_KEYS, rates, strict=True):
        text, n = re.subn(rf"(?m)^(\s+{key}:\s*)\S+", rf"\g<1>{hz:g}", text)
        if n != 1:
            raise SystemExit(f"{src}: expected one '{key}:' line under streams, found {n}")
    out = folder / src.name
    out.write_text(text)
    s = load_profile(out).streams
    got = (s.attitude_hz, s.local_position_ned_hz, s.highres_imu_hz)
    assert got == tuple(rates), (got, rates)
    return out


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class NotifySocket:
    """An AF_UNIX datagram socket standing in for systemd's ``$NOTIFY_SOCKET``."""

    def __init__(self, folder: Path) -> None:
        self.path = str(folder / f"notify-{time.monotonic_ns()}")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)

    def wait_ready(self, timeout_s: float, proc: subprocess.Popen[bytes]) -> float:
        """``time.monotonic()`` when READY=1 arrived."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            r, _, _ = select.select([self.sock], [], [], 0.05)
            if r:
                msg = self.sock.recv(4096).decode(errors="replace")
                now = time.monotonic()
                if "READY=1" in msg.splitlines():
                    return now
            elif proc.poll() is not None:
                raise SystemExit(f"{_name(proc)} exited ({proc.returncode}) before READY=1")
        raise SystemExit(f"no READY=1 within {timeout_s:g} s from {_name(proc)}")

    def close(self) -> None:
        self.sock.close()
        with contextlib.suppress(OSError):
            os.unlink(self.path)


def start_service(port: int, airframe: Path, models: Sequence[str], folder: Path, notify: NotifySocket,
                  *, cprofile: str | None = None, unit_env: bool = True) -> subprocess.Popen[bytes]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("HANDOVER_")}
    if unit_env:
        env.update(UNIT_ENV)
    env["NOTIFY_SOCKET"] = notify.path
    args = ["run", "--connection", f"udpin:127.0.0.1:{port}", "--airframe", str(airframe),
            "--events-dir", str(folder / "events"), "--status-file", str(folder / "status.json")]
    for m in models:
        args += ["--model", m]
    args += SERVICE_ARGS
    with open(folder / "service.out", "wb") as out:
        return subprocess.Popen(companion_cmd(*args, cprofile=cprofile), cwd=ROOT, env=env,
                                stdout=out, stderr=subprocess.STDOUT)


def start_fake(port: int, airframe: Path, scenario: str, seed: int, duration_s: float,
               folder: Path) -> subprocess.Popen[bytes]:
    args = ["sim", "serve", "--airframe", str(airframe), "--connection", f"udpout:127.0.0.1:{port}",
            "--scenario", scenario, "--seed", str(seed), "--duration", f"{duration_s:g}", "--takeoff", "0"]
    with open(folder / f"fake-{seed}.out", "wb") as out:
        return subprocess.Popen(companion_cmd(*args), cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)


def _name(proc: subprocess.Popen[bytes]) -> str:
    args = proc.args
    words = [str(a) for a in args] if isinstance(args, list) else [str(args)]
    i = words.index("companion.cli") if "companion.cli" in words else 0
    return "companion " + " ".join(words[i + 1:i + 3])


def stop(proc: subprocess.Popen[bytes], timeout_s: float = 20.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def cpu_s(pid: int) -> float:
    """utime + stime of every thread of ``pid``, seconds."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) "
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # fields 14 and 15 of proc(5)


def events(folder: Path) -> list[dict[str, Any]]:
    path = folder / "events" / "events.jsonl"
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):  # a line being written
            out.append(json.loads(line))
    return out


def wait_for(what: str, cond: Callable[[], bool], timeout_s: float, *procs: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise SystemExit(f"timed out waiting for {what}")
        for p in procs:
            if p.poll() is not None:
                raise SystemExit(f"{_name(p)} exited ({p.returncode}) while waiting for {what}")
        time.sleep(0.05)


def state_reached(folder: Path, state: str) -> Callable[[], bool]:
    return lambda: any(e["kind"] == "state" and e["detail"]["to"] == state for e in events(folder))


# -- the relay ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Passed:
    """One datagram through the relay: kernel receive time, when its forwarding sendto returned
    (both CLOCK_REALTIME ns: the kernel stamps on it), the bytes."""

    rx_ns: int
    fwd_ns: int
    data: bytes


class Relay(threading.Thread):
    """fake → ``fake_port`` → relay → ``service_port``, and the service's answers back."""

    def __init__(self, service_port: int) -> None:
        super().__init__(name="relay", daemon=True)
        self.service = ("127.0.0.1", service_port)
        self.up = self._socket()  # the fake sends here
        self.down = self._socket()  # we send to the service from here; it answers here
        self.fake_port = int(self.up.getsockname()[1])
        self.fake_addr: Any = None
        self.to_service: list[Passed] = []
        self.to_fake: list[Passed] = []
        self._halt = threading.Event()

    @staticmethod
    def _socket() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        return s

    def run(self) -> None:
        space = socket.CMSG_SPACE(16)
        while not self._halt.is_set():
            ready, _, _ = select.select([self.up, self.down], [], [], 0.1)
            for s in ready:
                while True:
                    try:
                        data, anc, _, addr = s.recvmsg(65535, space)
                    except BlockingIOError:
                        break
                    rx = _kernel_ns(anc)
                    if s is self.up:
                        self.fake_addr = addr
                        with contextlib.suppress(OSError):  # the service not there (yet)
                            self.down.sendto(data, self.service)
                        self.to_service.append(Passed(rx, time.clock_gettime_ns(time.CLOCK_REALTIME), data))
                    elif self.fake_addr is not None:
                        with contextlib.suppress(OSError):
                            self.up.sendto(data, self.fake_addr)
                        self.to_fake.append(Passed(rx, time.clock_gettime_ns(time.CLOCK_REALTIME), data))

    def close(self) -> None:
        self._halt.set()
        self.join()
        self.up.close()
        self.down.close()


def _kernel_ns(anc: list[tuple[int, int, bytes]]) -> int:
    for level, kind, data in anc:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
            sec, nsec = struct.unpack("qq", data[:16])
            return int(sec) * 1_000_000_000 + int(nsec)
    return time.clock_gettime_ns(time.CLOCK_REALTIME)


# -- the measurements ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Cpu:
    window_s: float
    service_pct: float
    fake_pct: float
    rates_hz: tuple[float, float, float]
    link_pct: float = float("nan")  # `companion record` in the same conditions (--link-floor)


def measure_cpu(airframe: Path, models: Sequence[str], hover_s: float, tmp: Path, run: int,
                cprofile: str | None, unit_env: bool = True) -> Cpu:
    folder = tmp / f"cpu-{run}"
    folder.mkdir()
    port = free_udp_port()
    notify = NotifySocket(tmp)
    service = start_service(port, airframe, models, folder, notify, cprofile=cprofile, unit_env=unit_env)
    fake: subprocess.Popen[bytes] | None = None
    try:
        notify.wait_ready(60, service)
        fake = start_fake(port, airframe, "hover", run, hover_s + 12, folder)
        wait_for("the service's state ready", state_reached(folder, "ready"), 30, service, fake)
        time.sleep(1.0)
        t0, s0, f0 = time.monotonic(), cpu_s(service.pid), cpu_s(fake.pid)
        time.sleep(hover_s)
        t1, s1, f1 = time.monotonic(), cpu_s(service.pid), cpu_s(fake.pid)
        if fake.poll() is not None:
            raise SystemExit("the fake ended inside the CPU window: raise its duration")
        status = json.loads((folder / "status.json").read_text())
    finally:
        if fake is not None:
            stop(fake)
        rc = stop(service)
        notify.close()
    if rc != 0:
        raise SystemExit(f"companion run exited {rc}; see {folder / 'service.out'}")
    streams = status["streams"]
    rates = tuple(float(streams[n]["rate_hz"]) for n in ("ATTITUDE", "LOCAL_POSITION_NED", "HIGHRES_IMU"))
    w = t1 - t0
    return Cpu(w, 100 * (s1 - s0) / w, 100 * (f1 - f0) / w, rates)  # type: ignore[arg-type]


def measure_link_floor(airframe: Path, hover_s: float, tmp: Path, run: int, unit_env: bool = True) -> float:
    """% of one core of ``companion record`` (the link alone: the same stream requests, every
    datagram parsed and decoded, written to a tlog every 0.1 s) over the same kind of window."""
    folder = tmp / f"link-{run}"
    folder.mkdir()
    port = free_udp_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("HANDOVER_")}
    if unit_env:
        env.update(UNIT_ENV)
    with open(folder / "record.out", "wb") as out:
        rec = subprocess.Popen(companion_cmd("record", "--connection", f"udpin:127.0.0.1:{port}", "--out",
                                             str(folder / "flight.tlog"), "--airframe", str(airframe)),
                               cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
    fake: subprocess.Popen[bytes] | None = None
    try:
        wait_for("companion record", lambda: b"recording" in (folder / "record.out").read_bytes(), 30, rec)
        fake = start_fake(port, airframe, "hover", run, hover_s + 12, folder)
        fake_out = folder / f"fake-{run}.out"
        wait_for("the fake's telemetry", lambda: "scenario 'hover'" in fake_out.read_text(), 30, fake, rec)
        time.sleep(3.0)  # the stream requests answered, the rates up
        t0, c0 = time.monotonic(), cpu_s(rec.pid)
        time.sleep(hover_s)
        t1, c1 = time.monotonic(), cpu_s(rec.pid)
        if fake.poll() is not None:
            raise SystemExit("the fake ended inside the CPU window: raise its duration")
    finally:
        if fake is not None:
            stop(fake)
        stop(rec)
    return 100 * (c1 - c0) / (t1 - t0)


@dataclass(frozen=True, slots=True)
class Pull:
    seed: int
    latency_ms: float  # completing datagram into the service's socket → hold datagram out of it
    relay_fwd_us: float  # the relay's own time for the completing datagram (kernel rx → sendto done)
    completing: str  # which stream's datagram completed the detection
    block_ms: float  # telemetry time the completing datagram made alignable (its pull's size, about)
    burst: int  # datagrams forwarded to the service within 1 ms after the completing one
    detection_to_ack_ms: float | None  # the service's own figure (its `released` event)


def measure_pull(airframe: Path, models: Sequence[str], tmp: Path, seed: int,
                 unit_env: bool = True) -> Pull | str:
    """One pull on a fresh pair; the measurement, or why there is none."""
    folder = tmp / f"pull-{seed}"
    folder.mkdir()
    port = free_udp_port()
    relay = Relay(port)
    relay.start()
    notify = NotifySocket(tmp)
    service = start_service(port, airframe, models, folder, notify, unit_env=unit_env)
    fake: subprocess.Popen[bytes] | None = None
    try:
        notify.wait_ready(60, service)
        fake = start_fake(relay.fake_port, airframe, "sdp", seed, 12, folder)

        def held() -> bool:
            return fake is not None and (fake.poll() is not None or any(
                e["kind"] == "released" for e in events(folder)))

        wait_for("the release, or the scenario's end", held, 40, service)
        time.sleep(0.2)
    finally:
        if fake is not None:
            stop(fake)
        stop(service)
        relay.close()
        notify.close()
    log = events(folder)
    acted = [e for e in log if e["kind"] == "detection" and e["detail"].get("acted")]
    if not acted:
        others = [e["detail"].get("why", "") for e in log if e["kind"] == "detection"]
        return f"seed {seed}: no detection acted on" + (f" ({'; '.join(others)})" if others else "")
    t_det_us = acted[0]["time_boot_ms"] * 1000.0
    hold = _first_hold(relay.to_fake)
    if hold is None:
        return f"seed {seed}: detection at {acted[0]['time_boot_ms']} ms but no hold command on the wire"
    found = _completing(relay.to_service, t_det_us)
    if found is None:
        return f"seed {seed}: no datagram completes the detection at {acted[0]['time_boot_ms']} ms"
    done, stream, block_us = found
    burst = sum(done.fwd_ns < p.fwd_ns <= done.fwd_ns + 1_000_000 for p in relay.to_service)
    released = [e for e in log if e["kind"] == "released"]
    ack = released[0]["detail"].get("detection_to_ack_ms") if released else None
    return Pull(seed, (hold.rx_ns - done.fwd_ns) / 1e6, (done.fwd_ns - done.rx_ns) / 1e3, stream,
                block_us / 1e3, burst, ack)


def _first_hold(passed: list[Passed]) -> Passed | None:
    parser = Parser()
    for p in passed:
        for rx in parser.feed(p.data):
            m = rx.message
            if isinstance(m, CommandLong) and m.command in HOLDS:
                return p
    return None


def _completing(passed: list[Passed], t_us: float) -> tuple[Passed, str, float] | None:
    """The datagram, its stream, and how far it moved the aligner's horizon (µs)."""
    parser = Parser()
    newest = dict.fromkeys(REQUIRED, -float("inf"))
    for p in passed:
        last, before = None, min(newest.values())
        for rx in parser.feed(p.data):
            s = stream_sample(rx.message)
            if s is not None and s[0] in newest:
                newest[s[0]] = max(newest[s[0]], s[1])
                last = s[0]
        if last is not None and min(newest.values()) >= t_us:
            return p, last, min(newest.values()) - before
    return None


def block_costs(airframe: Path, models: Sequence[str], seconds: float = 30.0) -> list[tuple[str, float]]:
    """(pull policy, % of one core) of the detection path alone, offline, after 5 s of hover."""
    from companion.cli import _default_base
    from companion.interaction import DetectionPath
    from companion.messages import Received
    from companion.model import load_model
    from companion.sim import simulate

    prof, base = load_profile(airframe), load_profile(ROOT / _default_base())
    loaded = [load_model(m) for m in models]
    result = simulate(prof, "hover", 1, duration_s=seconds)
    t5 = result.messages[0][0] + 5_000_000
    msgs = [(t >= t5, Received(1, 1, m)) for t, m in result.messages]
    span_s = (result.messages[-1][0] - t5) / 1e6
    ticks_per_step = round(loaded[0].card.tid_rate_hz / loaded[0].card.rate_hz)
    out = []
    for k in (0, 1, 2, 5, 10):
        path = DetectionPath(prof, base, loaded)
        cpu0 = None
        for timed, rx in msgs:
            if timed and cpu0 is None:
                cpu0 = time.process_time()
            path.push(rx)
            if k and path.pull_due() and path.pipeline.aligner.ready_ticks() > (k - 1) * ticks_per_step:
                path.pull()
        assert cpu0 is not None
        label = "push only, no pull" if k == 0 else f"pull every {k} step{'s' if k > 1 else ''} ({10 * k} ms)"
        out.append((label, 100 * (time.process_time() - cpu0) / span_s))
    return out


# -- the report ---------------------------------------------------------------------------------


def pct(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--airframe", default=str(ROOT / "airframes" / "f550-hexa.yaml"))
    ap.add_argument("--streams", default="250/50/250",
                    help="ATTITUDE/LOCAL_POSITION_NED/HIGHRES_IMU Hz (default 250/50/250)")
    ap.add_argument("--model", action="append", default=None, help="model folder (default models/sdp)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--pulls", type=int, default=12, help="pulls per run (a fresh pair each)")
    ap.add_argument("--hover-s", type=float, default=60.0, help="CPU window per run, s")
    ap.add_argument("--skip-cpu", action="store_true")
    ap.add_argument("--skip-latency", action="store_true")
    ap.add_argument("--cprofile", default=None, help="profile the first CPU run's service into this file")
    ap.add_argument("--link-floor", action="store_true",
                    help="also measure `companion record` (the link alone) in the same conditions")
    ap.add_argument("--inherit-env", action="store_true",
                    help="run the service in this environment as it is, not with the systemd unit's "
                         "OPENBLAS_NUM_THREADS=1 (and PYTHONUNBUFFERED, PYTHONDONTWRITEBYTECODE)")
    ap.add_argument("--no-read-pacing", action="store_true",
                    help="run the service with --no-read-pacing (every datagram read as it comes)")
    ap.add_argument("--network", choices=("auto", "numpy"), default="auto",
                    help="run the service with --network (numpy: the networks without onnxruntime)")
    ap.add_argument("--block-costs", action="store_true", help="only the offline pull-block what-if")
    args = ap.parse_args()
    if args.no_read_pacing:
        SERVICE_ARGS.append("--no-read-pacing")
    SERVICE_ARGS.extend(["--network", args.network])
    rates = [float(x) for x in args.streams.split("/")]
    models = args.model or [str(ROOT / "models" / "sdp")]
    if args.block_costs:
        with tempfile.TemporaryDirectory(prefix="bench-latency-") as d:
            airframe = airframe_copy(Path(args.airframe), rates, Path(d))
            costs = block_costs(airframe, models)
        print(f"DetectionPath alone, offline, hover on {Path(args.airframe).name} at {args.streams} Hz, "
              "% of one core")
        for label, p in costs:
            print(f"  {label:28s} {p:6.1f}")
        return
    print(f"load before: {Path('/proc/loadavg').read_text().split()[:3]}, {os.cpu_count()} CPUs")
    cpus: list[Cpu] = []
    pulls: list[list[Pull]] = []
    misses: list[str] = []
    with tempfile.TemporaryDirectory(prefix="bench-latency-") as d:
        tmp = Path(d)
        airframe = airframe_copy(Path(args.airframe), rates, tmp)
        env = "this environment" if args.inherit_env else " ".join(f"{k}={v}" for k, v in UNIT_ENV.items())
        print(f"airframe {Path(args.airframe).name} with streams {args.streams} Hz; models "
              f"{', '.join(Path(m).name for m in models)}; TID 1 kHz; service env: {env}", flush=True)
        for run in range(1, args.runs + 1):
            if not args.skip_cpu:
                c = measure_cpu(airframe, models, args.hover_s, tmp, run,
                                args.cprofile if run == 1 else None, not args.inherit_env)
                if args.link_floor:
                    c = replace(c, link_pct=measure_link_floor(airframe, args.hover_s, tmp, run,
                                                               not args.inherit_env))
                cpus.append(c)
                print(f"  run {run} cpu: service {c.service_pct:.1f} %, fake {c.fake_pct:.1f} %, rates "
                      f"{'/'.join(f'{r:.0f}' for r in c.rates_hz)} Hz, link alone {c.link_pct:.1f} %",
                      flush=True)
            if not args.skip_latency:
                got: list[Pull] = []
                for i in range(args.pulls):
                    r = measure_pull(airframe, models, tmp, 100 * run + i, not args.inherit_env)
                    if isinstance(r, Pull):
                        got.append(r)
                    else:
                        misses.append(r)
                        print(f"  {r}", flush=True)
                pulls.append(got)
                if got:
                    print(f"  run {run} latency: {len(got)} pulls, p50 "
                          f"{pct([p.latency_ms for p in got], 50):.2f} ms", flush=True)
    print(f"load after: {Path('/proc/loadavg').read_text().split()[:3]}")
    if cpus:
        print_cpu(cpus)
    if pulls:
        print_latency(pulls, misses)
    if args.cprofile:
        print_profile(args.cprofile)


def print_cpu(cpus: list[Cpu]) -> None:
    print("\nCPU at live rates (hover), % of one core, window after `ready`")
    print(f"{'run':>6s} {'window s':>9s} {'service %':>10s} {'fake %':>7s} {'ATT/LPN/IMU Hz':>15s} "
          f"{'link alone %':>13s}")
    for i, c in enumerate(cpus, 1):
        print(f"{i:>6d} {c.window_s:9.1f} {c.service_pct:10.2f} {c.fake_pct:7.2f} "
              f"{'/'.join(f'{r:.0f}' for r in c.rates_hz):>15s} {c.link_pct:13.2f}")
    print(f"{'median':>6s} {statistics.median(c.window_s for c in cpus):9.1f} "
          f"{statistics.median(c.service_pct for c in cpus):10.2f} "
          f"{statistics.median(c.fake_pct for c in cpus):7.2f} {'':15s} "
          f"{statistics.median(c.link_pct for c in cpus):13.2f}")


def print_latency(pulls: list[list[Pull]], misses: list[str]) -> None:
    print("\nCompleting datagram → hold command datagram, ms (on the wire at the relay)")
    print(f"{'run':>6s} {'pulls':>6s} {'p50':>7s} {'p99':>7s} {'max':>7s} {'relay fwd µs':>13s} "
          f"{'det→ACK ms':>11s}")
    rows = []
    for i, got in enumerate(pulls, 1):
        if not got:
            print(f"{i:>6d} {0:6d}")
            continue
        lat = [p.latency_ms for p in got]
        acks = [p.detection_to_ack_ms for p in got if p.detection_to_ack_ms is not None]
        row = (pct(lat, 50), pct(lat, 99), max(lat), pct([p.relay_fwd_us for p in got], 50),
               statistics.median(acks) if acks else float("nan"))
        rows.append(row)
        print(f"{i:>6d} {len(got):6d} " + _cells(row))
    if rows:
        med = [statistics.median(r[k] for r in rows) for k in range(5)]
        print(f"{'median':>6s} {'':6s} " + _cells(med))
    every = [p for got in pulls for p in got]
    if every:
        lat = [p.latency_ms for p in every]
        print(f"{'pooled':>6s} {len(every):6d} {pct(lat, 50):7.2f} {pct(lat, 99):7.2f} {max(lat):7.2f}")
        print("by the completing datagram's stream (pooled): pulls, p50 / max ms, median ms of "
              "telemetry it completed")
        for k in sorted({p.completing for p in every}):
            sub = [p for p in every if p.completing == k]
            print(f"  {k:9s} {len(sub):3d}  {pct([p.latency_ms for p in sub], 50):5.2f} / "
                  f"{max(p.latency_ms for p in sub):5.2f}  {statistics.median(p.block_ms for p in sub):5.1f}")
        print("the slowest: " + "; ".join(
            f"seed {p.seed} {p.latency_ms:.2f} ms ({p.completing}, {p.block_ms:.0f} ms completed, "
            f"{p.burst} datagrams within 1 ms after)"
            for p in sorted(every, key=lambda p: -p.latency_ms)[:3]))
    if misses:
        print(f"not measured ({len(misses)}): " + "; ".join(misses))


def _cells(row: Sequence[float]) -> str:
    return f"{row[0]:7.2f} {row[1]:7.2f} {row[2]:7.2f} {row[3]:13.0f} {row[4]:11.1f}"


def print_profile(path: str) -> None:
    import io
    import pstats

    if not Path(path).exists():
        print(f"\nno profile written at {path}")
        return
    views = (("the service's own functions, by cumulative time", "cumulative", "companion/"),
             ("everything, by own time", "tottime", ""))
    for title, key, pattern in views:
        buf = io.StringIO()
        st = pstats.Stats(path, stream=buf)
        st.sort_stats(key).print_stats(pattern, 18)
        print(f"\ncProfile of the service ({path}), {title}:")
        print("\n".join(_trim(buf.getvalue().splitlines())))


def _trim(lines: list[str]) -> Iterator[str]:
    started = False
    for line in lines:
        started = started or "ncalls" in line
        if started and line.strip():
            yield line


if __name__ == "__main__":
    main()
