"""Soak: ``companion run`` against a stream of fake-autopilot flights at real rates, for a long time.

    .venv/bin/python bench/soak.py --minutes 60 [--seed N] [--workdir DIR] [--json FILE]

One service process (``companion run``, its own process, the systemd unit's environment, MQTT
commands on a mosquitto broker this script starts) lives for the whole soak. Against it, one
``companion sim serve`` process per flight (a new process is an autopilot reboot to the service:
its clock starts again at zero), 30 to 60 s each, from a fixed cycle of pulls (``sdp``, 1 to 3 per
flight, some in wind or on a lossy link: ``--loss 0.05``), pushes, knocks, collisions, someone
brushing past, wind, a moving reference and plain hover. After each ``released`` event the script
publishes ``enable`` on ``handover/<vehicle>/command`` (a new payload), as an operator would.

At the end it reads the service's event log and the fakes' printed timelines and reports:

* pulls scripted, and for each: released, detected but refused (the service says why: it was
  not ``ready`` yet after the previous release, a gate check failed), or not detected;
* false releases: a ``released`` whose detection is not within [pull start, pull end + 1.5 s] of
  a scripted pull of that flight, and, seen from the fake's side, a DO_GRIPPER release command
  received outside [pull start, pull end + 3 s]. Must be 0;
* detections outside any pull (not acted on, or they would be false releases);
* the service's RSS (VmRSS, every 10 s) at start, end and its maximum, its CPU use;
* the status file's ``events_dropped`` and ``link_dropped`` at the end, gaps in ``seq``, events
  per kind.

Exit status 0 when there were no false releases, 1 otherwise.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from companion.events import read_events  # noqa: E402

AIRFRAME = ROOT / "airframes" / "qdrone-base.yaml"
VEHICLE = "qdrone-base"
MODEL = ROOT / "models" / "sdp"
RSS_EVERY_S = 10.0
DETECT_AFTER_S = 1.5  # a release's detection must come within this of its pull's end
# the fake must have received the release command (first try) within 3 s of the pull's end; the
# service's retries (3, each up to 5 s waiting on an IN_PROGRESS whose final ACK may be lost)
# may come later, up to RETRIES_WITHIN_S after the pull's end, and count as the same release
COMMAND_AFTER_S = 3.0
RETRIES_WITHIN_S = 25.0
GAP_S = 3.0  # between two flights: the service sees the link lost, then a rebooted autopilot
UNIT_ENV = {"OPENBLAS_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", "PYTHONDONTWRITEBYTECODE": "1"}


@dataclass(frozen=True)
class Plan:
    """One flight of the cycle: scenario, interactions, duration and the fake's extra options."""

    scenario: str
    count: int
    duration_s: float
    extra: tuple[str, ...] = ()

    @property
    def pulls(self) -> bool:
        return "sdp" in self.scenario.split("+")

    def label(self) -> str:
        return " ".join([self.scenario, f"x{self.count}", *self.extra])


CYCLE: tuple[Plan, ...] = (
    Plan("sdp", 2, 40.0),
    Plan("push", 1, 35.0),
    Plan("sdp", 1, 30.0, ("--loss", "0.05")),
    Plan("wind", 1, 40.0, ("--wind", "4")),
    Plan("sdp", 3, 60.0),
    Plan("knock", 1, 35.0),
    Plan("sdp+wind", 1, 40.0, ("--wind", "3")),
    Plan("move", 1, 30.0),
    Plan("sdp", 2, 45.0, ("--loss", "0.05", "--duplicate", "0.01", "--reorder", "0.01")),
    Plan("collision", 1, 35.0),
    Plan("brush", 1, 40.0),
    Plan("hover", 1, 30.0, ("--loss", "0.05")),
)


@dataclass
class Pull:
    start_ms: int
    end_ms: int
    outcome: str = "not detected"


@dataclass
class Flight:
    number: int
    plan: Plan
    seed: int
    duration_s: float
    mono_start: float = 0.0
    mono_end: float = 0.0
    returncode: int | None = None
    pulls: list[Pull] = field(default_factory=list)
    others: list[tuple[str, int, int]] = field(default_factory=list)  # kind, start_ms, end_ms
    release_commands_ms: list[int] = field(default_factory=list)
    commands: int = 0
    stdout: str = ""


_EVENT_LINE = re.compile(r"^\s*(\d+) ms\s+(\w+) starts \(t=([\d.]+) s, ends t=([\d.]+) s\)")
_COMMAND_LINE = re.compile(r"^\s*(\d+) ms\s+received (\w+) \(([^)]*)\) confirmation (\d+)")


def parse_fake(flight: Flight, text: str) -> None:
    """The fake's timeline: each scripted interaction's start and end (its boot clock, ms) and
    each command received."""
    flight.stdout = text
    for line in text.splitlines():
        m = _EVENT_LINE.match(line)
        if m:
            start_ms = int(m.group(1))
            end_ms = start_ms + round((float(m.group(4)) - float(m.group(3))) * 1000)
            if m.group(2) == "sdp":
                flight.pulls.append(Pull(start_ms, end_ms))
            else:
                flight.others.append((m.group(2), start_ms, end_ms))
            continue
        m = _COMMAND_LINE.match(line)
        if m:
            flight.commands += 1
            params = [p.strip() for p in m.group(3).split(",")]
            if m.group(2) == "DO_GRIPPER" and len(params) > 1 and float(params[1]) == 0.0:
                at = int(m.group(1))
                flight.release_commands_ms.append(at)


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def read_rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def read_cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def start_mosquitto(directory: Path) -> tuple[subprocess.Popen[bytes], int]:
    exe = "/usr/sbin/mosquitto" if os.access("/usr/sbin/mosquitto", os.X_OK) else "mosquitto"
    port = free_port(socket.SOCK_STREAM)
    conf = directory / "mosquitto.conf"
    lines = ["persistence false", "log_dest stderr", f"listener {port} 127.0.0.1", "allow_anonymous true"]
    if os.geteuid() == 0:
        lines.insert(0, "user root")
    conf.write_text("\n".join(lines) + "\n")
    log = (directory / "mosquitto.log").open("wb")
    proc = subprocess.Popen([exe, "-c", str(conf)], stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            said = (directory / "mosquitto.log").read_text()
            raise SystemExit(f"mosquitto exited with {proc.returncode}: {said}")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return proc, port
        time.sleep(0.05)
    proc.kill()
    raise SystemExit("mosquitto did not start")


class Soak:
    def __init__(self, args: argparse.Namespace, workdir: Path) -> None:
        self.args = args
        self.workdir = workdir
        self.events_dir = workdir / "events"
        self.status_file = workdir / "status.json"
        self.udp_port = free_port(socket.SOCK_DGRAM)
        self.flights: list[Flight] = []
        self.rss: list[tuple[float, int]] = []
        self.enables_sent = 0
        self.service: asyncio.subprocess.Process | None = None
        self.cpu_start = 0.0
        self.cpu_end = 0.0
        self.mono_start = 0.0
        self.mono_end = 0.0
        self.status_end: dict[str, Any] = {}
        self.mqtt_port = 0
        self.service_rc: int | None = None
        self.rss_warm: int | None = None

    # -- running ----------------------------------------------------------------------------

    async def run(self) -> None:
        import aiomqtt

        broker, self.mqtt_port = start_mosquitto(self.workdir)
        env = {k: v for k, v in os.environ.items() if not k.startswith("HANDOVER_")} | UNIT_ENV
        out = (self.workdir / "service.out").open("wb")
        try:
            self.service = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "companion.cli", "run",
                "--connection", f"udpin:127.0.0.1:{self.udp_port}",
                "--airframe", str(AIRFRAME), "--model", str(MODEL), "--events-dir", str(self.events_dir),
                "--status-file", str(self.status_file), "--mqtt", f"mqtt://127.0.0.1:{self.mqtt_port}",
                "--mqtt-commands", cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
            await self._wait_started()
            self.mono_start = time.monotonic()
            self.cpu_start = read_cpu_s(self.service.pid) or 0.0
            deadline = self.mono_start + self.args.minutes * 60.0
            async with aiomqtt.Client("127.0.0.1", self.mqtt_port) as client, asyncio.TaskGroup() as tg:
                watch = tg.create_task(self._watch_events(client))
                rss = tg.create_task(self._sample_rss())
                await self._fly_all(deadline, env)
                await asyncio.sleep(2.0)  # the last events, the status file rewritten
                watch.cancel()
                rss.cancel()
            self.mono_end = time.monotonic()
            self.cpu_end = read_cpu_s(self.service.pid) or self.cpu_start
            self._sample_rss_once()
            (self.workdir / "rss.json").write_text(json.dumps(
                {"mono": [self.mono_start, self.mono_end], "cpu_s": [self.cpu_start, self.cpu_end],
                 "rss_warm_kb": self.rss_warm, "rss": self.rss}) + "\n")
            with contextlib.suppress(OSError, ValueError):
                self.status_end = json.loads(self.status_file.read_text())
        finally:
            if self.service is not None and self.service.returncode is None:
                self.service.send_signal(signal.SIGTERM)
                try:
                    self.service_rc = await asyncio.wait_for(self.service.wait(), 20)
                except TimeoutError:
                    self.service.kill()
                    self.service_rc = await self.service.wait()
            broker.terminate()
            broker.wait(timeout=10)
            out.close()

    async def _wait_started(self) -> None:
        assert self.service is not None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.service.returncode is not None:
                raise SystemExit(f"companion run exited: {(self.workdir / 'service.out').read_text()}")
            if self.status_file.exists():
                return
            await asyncio.sleep(0.1)
        raise SystemExit("companion run did not write its status file within 60 s")

    async def _fly_all(self, deadline: float, env: dict[str, str]) -> None:
        number = 0
        while True:
            plan = CYCLE[number % len(CYCLE)]
            left = deadline - time.monotonic() - 2.0
            duration = min(plan.duration_s, left)
            if duration < 20.0 or (plan.pulls and duration < 10.0 * plan.count):
                return
            flight = Flight(number + 1, plan, self.args.seed * 1000 + number, duration)
            self.flights.append(flight)
            await self._fly(flight, env)
            if number == 0:
                self._sample_rss_once()
                self.rss_warm = self.rss[-1][1] if self.rss else None
            number += 1
            await asyncio.sleep(GAP_S)

    async def _fly(self, flight: Flight, env: dict[str, str]) -> None:
        argv = [sys.executable, "-m", "companion.cli", "sim", "serve", "--airframe", str(AIRFRAME),
                "--connection", f"udpout:127.0.0.1:{self.udp_port}", "--scenario", flight.plan.scenario,
                "--count", str(flight.plan.count), "--seed", str(flight.seed),
                "--duration", f"{flight.duration_s:g}", "--takeoff", "0", "--fault-seed", str(flight.seed),
                *flight.plan.extra]
        flight.mono_start = time.monotonic()
        fake = await asyncio.create_subprocess_exec(*argv, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                                    stderr=subprocess.STDOUT)
        text, _ = await fake.communicate()
        flight.mono_end = time.monotonic()
        flight.returncode = fake.returncode
        parse_fake(flight, text.decode(errors="replace"))
        (self.workdir / f"fake-{flight.number:03d}.out").write_bytes(text)
        (self.workdir / "flights.json").write_text(json.dumps(
            [[f.number, CYCLE.index(f.plan), f.seed, f.duration_s, f.mono_start, f.mono_end, f.returncode]
             for f in self.flights]) + "\n")

    async def _watch_events(self, client: Any) -> None:
        """Tail the event log; publish ``enable`` after each ``released``."""
        path = self.events_dir / "events.jsonl"
        offset, ino, partial = 0, None, b""
        while True:
            await asyncio.sleep(0.2)
            try:
                st = path.stat()
            except OSError:
                continue
            if st.st_ino != ino or st.st_size < offset:  # rotated
                offset, ino, partial = 0, st.st_ino, b""
            if st.st_size == offset:
                continue
            with path.open("rb") as f:
                f.seek(offset)
                data = f.read()
            offset += len(data)
            *lines, partial = (partial + data).split(b"\n")
            for line in lines:
                if json.loads(line).get("kind") == "released":
                    await asyncio.sleep(0.5)
                    await client.publish(f"handover/{VEHICLE}/command", "enable", qos=1)
                    self.enables_sent += 1

    async def _sample_rss(self) -> None:
        while True:
            self._sample_rss_once()
            await asyncio.sleep(RSS_EVERY_S)

    def _sample_rss_once(self) -> None:
        assert self.service is not None
        kb = read_rss_kb(self.service.pid)
        if kb is not None:
            self.rss.append((time.monotonic(), kb))

    # -- the figures --------------------------------------------------------------------------

    def analyse(self) -> dict[str, Any]:
        events = read_events(self.events_dir)
        seqs = [int(e["seq"]) for e in events]
        gaps = sum(b - a - 1 for a, b in itertools.pairwise(seqs) if b > a + 1)
        kinds = Counter(str(e["kind"]) for e in events)
        false_releases: list[str] = []
        false_detections: list[str] = []
        refused: Counter[str] = Counter()
        last_acted: dict[str, Any] | None = None
        releases = 0
        for e in events:
            kind = e["kind"]
            if kind == "detection":
                flight = self._flight_at(float(e["mono_s"]))
                detail = e.get("detail") or {}
                at = e.get("time_boot_ms")
                pull = self._pull_at(flight, at)
                if detail.get("acted"):
                    last_acted = e
                if pull is None:
                    false_detections.append(f"seq {e['seq']}: flight {flight.number if flight else '-'} "
                                            f"t={at} ms acted={detail.get('acted')} p={detail.get('p')}")
                elif detail.get("acted"):
                    pull.outcome = "detected (acted)"
                elif pull.outcome == "not detected":
                    why = str(detail.get("why", "?"))
                    pull.outcome = f"refused: {why}"
            elif kind == "released":
                releases += 1
                det = last_acted
                flight = self._flight_at(float(det["mono_s"])) if det else None
                pull = self._pull_at(flight, det.get("time_boot_ms")) if det else None
                if pull is None:
                    false_releases.append(f"released seq {e['seq']}: detection "
                                          f"{det and det['seq']} not in a pull")
                else:
                    pull.outcome = "released"
                last_acted = None
        for flight in self.flights:  # a pull not detected: was the service ready for it?
            states = [e for e in events if e["kind"] == "state" and isinstance(e.get("time_boot_ms"), int)
                      and self._flight_at(float(e["mono_s"])) is flight]
            for p in flight.pulls:
                if p.outcome != "not detected":
                    continue
                before = [e for e in states if e["time_boot_ms"] <= p.start_ms]
                state = before[-1]["detail"]["to"] if before else "waiting_for_autopilot"
                if state != "ready":
                    p.outcome = f"not ready: {state}"
        fake_false = []
        fake_releases = 0
        for flight in self.flights:
            answered: set[int] = set()  # the pulls that got a release command: its first try in time
            for at in flight.release_commands_ms:
                started = [i for i, p in enumerate(flight.pulls)
                           if p.start_ms <= at <= p.end_ms + RETRIES_WITHIN_S * 1000]
                which = started[-1] if started else None
                first_in_time = (which is not None and which not in answered
                                 and at <= flight.pulls[which].end_ms + COMMAND_AFTER_S * 1000)
                if which is not None and (which in answered or first_in_time):
                    fake_releases += which not in answered
                    answered.add(which)
                    continue
                fake_false.append(f"flight {flight.number} ({flight.plan.label()}): DO_GRIPPER release "
                                  f"at {at} ms")
        pulls = [p for f in self.flights for p in f.pulls]
        outcomes = Counter(p.outcome.split(":")[0] for p in pulls)
        for p in pulls:
            if ":" in p.outcome:
                refused[p.outcome] += 1
        others = Counter(k for f in self.flights for k, _, _ in f.others)
        rss = [kb for _, kb in self.rss]
        wall = max(self.mono_end - self.mono_start, 1e-9)
        latency = sorted(float(e["detail"].get("detection_to_ack_ms") or 0.0) for e in events
                         if e["kind"] == "released")
        release_failures = sum(1 for e in events if e["kind"] == "error"
                               and (e.get("detail") or {}).get("what") == "release failed")
        return {
            "minutes": self.args.minutes,
            "seed": self.args.seed,
            "wall_s": round(wall, 1),
            "workdir": str(self.workdir),
            "flights": len(self.flights),
            "flights_failed": [f.number for f in self.flights if f.returncode != 0],
            "flight_kinds": dict(Counter(f.plan.label() for f in self.flights)),
            "pulls": len(pulls),
            "pulls_released": outcomes.get("released", 0),
            "pulls_refused": outcomes.get("refused", 0),
            "pulls_not_ready": outcomes.get("not ready", 0),
            "pulls_refused_why": dict(refused),
            "pulls_detected_not_released": outcomes.get("detected (acted)", 0),
            "pulls_not_detected": outcomes.get("not detected", 0),
            "pulls_not_released": [f"flight {f.number} ({f.plan.label()}, seed {f.seed}): pull at "
                                   f"{p.start_ms} ms: {p.outcome}"
                                   for f in self.flights for p in f.pulls if p.outcome != "released"],
            "other_interactions": dict(others),
            "detections": kinds.get("detection", 0),
            "detections_outside_pulls": false_detections,
            "releases": releases,
            "release_commands_at_fake": fake_releases,
            "false_releases": len(false_releases) + len(fake_false),
            "false_release_details": false_releases + fake_false,
            "enables_sent": self.enables_sent,
            "release_ms_median": latency[len(latency) // 2] if latency else None,
            "release_ms_max": latency[-1] if latency else None,
            "release_retries": release_failures,
            "events": len(events),
            "events_by_kind": dict(sorted(kinds.items())),
            "seq_gaps": gaps,
            "seq_increasing": all(b > a for a, b in itertools.pairwise(seqs)),
            "started_events": kinds.get("started", 0),
            "last_event": events[-1]["kind"] if events else None,
            "service_rc": self.service_rc,
            "rss_kb_start": rss[0] if rss else None,
            "rss_kb_end": rss[-1] if rss else None,
            "rss_kb_after_first_flight": self.rss_warm,
            "rss_kb_max": max(rss) if rss else None,
            "rss_samples": len(rss),
            "cpu_s": round(self.cpu_end - self.cpu_start, 1),
            "cpu_percent": round(100.0 * (self.cpu_end - self.cpu_start) / wall, 1),
            "events_dropped": self.status_end.get("events_dropped"),
            "link_dropped": self.status_end.get("link_dropped"),
            "event_log_healthy": self.status_end.get("event_log_healthy"),
        }

    def _flight_at(self, mono: float) -> Flight | None:
        for f in self.flights:
            if f.mono_start <= mono <= f.mono_end + 1.0:
                return f
        return None

    @staticmethod
    def _pull_at(flight: Flight | None, at: object) -> Pull | None:
        if flight is None or not isinstance(at, int):
            return None
        for p in flight.pulls:
            if p.start_ms <= at <= p.end_ms + DETECT_AFTER_S * 1000:
                return p
        return None


def print_table(r: dict[str, Any]) -> None:
    def mb(kb: int | None) -> str:
        return "-" if kb is None else f"{kb / 1024:.1f} MB"

    rows = [
        ("duration", f"{r['minutes']:g} min asked, {r['wall_s'] / 60:.1f} min flown, seed {r['seed']}"),
        ("flights", f"{r['flights']} (failed: {r['flights_failed'] or 'none'})"),
        ("pulls scripted", str(r["pulls"])),
        ("  released", str(r["pulls_released"])),
        ("  refused (service says why)", str(r["pulls_refused"])),
        ("  service not ready yet", str(r["pulls_not_ready"])),
        ("  detected, acted, not released", str(r["pulls_detected_not_released"])),
        ("  not detected, service ready", str(r["pulls_not_detected"])),
        ("other interactions", ", ".join(f"{k} {v}" for k, v in sorted(r["other_interactions"].items()))),
        ("detections", str(r["detections"])),
        ("detections outside pulls", str(len(r["detections_outside_pulls"]))),
        ("releases (service / fake)", f"{r['releases']} / {r['release_commands_at_fake']}"),
        ("FALSE RELEASES", str(r["false_releases"])),
        ("enables sent", str(r["enables_sent"])),
        ("detection to release ACK", f"median {r['release_ms_median']} ms, max {r['release_ms_max']} ms; "
                                     f"{r['release_retries']} release tries failed, retried"),
        ("events (seq gaps, increasing)", f"{r['events']} ({r['seq_gaps']}, {r['seq_increasing']})"),
        ("events_dropped / link_dropped", f"{r['events_dropped']} / {r['link_dropped']}"),
        ("RSS start / end / max", f"{mb(r['rss_kb_start'])} / {mb(r['rss_kb_end'])} / {mb(r['rss_kb_max'])}"
                                  f" ({r['rss_samples']} samples)"),
        ("RSS after the first flight", mb(r["rss_kb_after_first_flight"])),
        ("service CPU", f"{r['cpu_s']} s, {r['cpu_percent']}% of one core"),
        ("service exit", f"{r['service_rc']}, last event {r['last_event']}"),
    ]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    for why, n in r["pulls_refused_why"].items():
        print(f"  {n} x {why}")
    print("events by kind:", ", ".join(f"{k} {v}" for k, v in r["events_by_kind"].items()))
    for line in r["false_release_details"] + r["detections_outside_pulls"] + r["pulls_not_released"]:
        print("  !", line)
    print("workdir:", r["workdir"])


def reload(args: argparse.Namespace, workdir: Path) -> Soak:
    """A finished soak from its folder (flights.json, fake-*.out, rss.json when written)."""
    soak = Soak(args, workdir)
    for number, plan, seed, duration, start, end, rc in json.loads((workdir / "flights.json").read_text()):
        flight = Flight(number, CYCLE[plan], seed, duration, start, end, rc)
        parse_fake(flight, (workdir / f"fake-{number:03d}.out").read_text(errors="replace"))
        soak.flights.append(flight)
    events = read_events(soak.events_dir)
    soak.mono_start, soak.mono_end = soak.flights[0].mono_start, soak.flights[-1].mono_end
    soak.enables_sent = sum(1 for e in events if e["kind"] == "command"
                            and (e.get("detail") or {}).get("command") == "enable")
    soak.service_rc = 0 if events and events[-1]["kind"] == "stopped" else None
    if (workdir / "rss.json").exists():
        saved = json.loads((workdir / "rss.json").read_text())
        soak.mono_start, soak.mono_end = saved["mono"]
        soak.cpu_start, soak.cpu_end = saved["cpu_s"]
        soak.rss_warm = saved["rss_warm_kb"]
        soak.rss = [(t, kb) for t, kb in saved["rss"]]
    with contextlib.suppress(OSError, ValueError):
        soak.status_end = json.loads(soak.status_file.read_text())
    return soak


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=60.0, help="how long to fly (default 60)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the flights (default 1)")
    parser.add_argument("--workdir", type=Path, help="where the logs go (default: a new temporary folder)")
    parser.add_argument("--json", type=Path, help="also write the figures here as JSON")
    parser.add_argument("--analyse", type=Path, metavar="WORKDIR",
                        help="fly nothing: the figures of an earlier soak's --workdir")
    args = parser.parse_args(argv)
    if args.minutes <= 0:
        parser.error("--minutes must be positive")
    if args.analyse is not None:
        soak = reload(args, args.analyse)
    else:
        workdir = args.workdir or Path(tempfile.mkdtemp(prefix="soak-"))
        workdir.mkdir(parents=True, exist_ok=True)
        soak = Soak(args, workdir)
        asyncio.run(soak.run())
    result = soak.analyse()
    print_table(result)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0 if result["false_releases"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
