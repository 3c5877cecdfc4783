"""Crashes and restarts, with real processes: ``kill -9`` of ``companion run`` in a hover, in the
middle of a release and at random times while it writes its start-up events, against one
``companion sim serve`` that flies on; an events folder that cannot be written at start; a disk
that fills while the service runs.

After every kill: every line of every ``events*.jsonl`` parses, ``seq`` strictly increases, the
restarted service (same ``--events-dir``) writes ``started``, comes up from
``waiting_for_autopilot`` and never goes to ``releasing``/``released`` without a detection of its
own; and the fake autopilot, whose printed timeline lists every command it received, got no
release command that a detection in the log does not account for.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from companion.events import read_events

ROOT = Path(__file__).resolve().parent.parent
AIR = str(ROOT / "airframes" / "qdrone-base.yaml")  # PX4: DO_GRIPPER IN_PROGRESS, ACCEPTED 0.5 s later
MODEL = str(ROOT / "models" / "sdp")
ENV = {k: v for k, v in os.environ.items() if not k.startswith("HANDOVER_")} | {"PYTHONUNBUFFERED": "1"}
_RELEASE = re.compile(r"^\s*(\d+) ms\s+received DO_GRIPPER \(([^,]+), ([^,]+),")

Record = dict[str, Any]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Fake:
    """``companion sim serve`` with its printed timeline read line by line as it comes."""

    def __init__(self, port: int, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "companion.cli", "sim", "serve", "--airframe", AIR,
             "--connection", f"udpout:127.0.0.1:{port}", "--takeoff", "0", *args],
            cwd=ROOT, env=ENV, text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def finish(self, timeout: float) -> str:
        try:
            self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=5)
        return "\n".join(self.lines)

    def releases_ms(self) -> list[int]:
        """time_boot_ms of each DO_GRIPPER release received (param2 0; the re-grab is 1), a
        command's resends and retries counted once."""
        out: list[int] = []
        for line in self.lines:
            m = _RELEASE.match(line)
            if m and float(m.group(3)) == 0.0:
                at = int(m.group(1))
                if not out or at - out[-1] > 10_000:  # retries wait up to 5 s on an IN_PROGRESS
                    out.append(at)
        return out


class Service:
    """One ``companion run`` process on an events folder."""

    def __init__(self, port: int, folder: Path, *extra: str, status: Path | None = None) -> None:
        self.folder = folder
        args = ["--status-file", str(status)] if status is not None else []
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "companion.cli", "run", "--connection", f"udpin:127.0.0.1:{port}",
             "--airframe", AIR, "--model", MODEL, "--events-dir", str(folder), *args, *extra],
            cwd=ROOT, env=ENV, text=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def kill9(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)
        assert self.proc.returncode == -signal.SIGKILL

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        _, err = self.proc.communicate(timeout=20)
        return err


def poll_events(folder: Path) -> list[Record]:
    """The log as it is now (a line being appended this instant is skipped)."""
    out: list[Record] = []
    for path in sorted(folder.glob("events*.jsonl")):
        for line in path.read_bytes().splitlines():
            with contextlib.suppress(ValueError):
                out.append(json.loads(line))
    return sorted(out, key=lambda r: int(r["seq"]))


def wait_for(folder: Path, after_seq: int, pred: Callable[[Record], bool], timeout: float,
             service: Service | None = None) -> Record:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for rec in poll_events(folder):
            if int(rec["seq"]) > after_seq and pred(rec):
                return rec
        if service is not None and service.proc.poll() is not None:
            raise AssertionError(f"companion run exited {service.proc.returncode}: {service.stop()}")
        time.sleep(0.01)
    tail = poll_events(folder)[-5:]
    raise AssertionError(f"no such event within {timeout} s after seq {after_seq}: {tail}")


def state_to(name: str) -> Callable[[Record], bool]:
    return lambda r: r["kind"] == "state" and (r.get("detail") or {}).get("to") == name


def last_seq(folder: Path) -> int:
    records = poll_events(folder)
    return int(records[-1]["seq"]) if records else 0


def check_log(folder: Path) -> list[Record]:
    """Every line of every events*.jsonl a JSON object; seq strictly increasing."""
    for path in folder.glob("events*.jsonl"):
        for number, line in enumerate(path.read_bytes().splitlines(), start=1):
            assert isinstance(json.loads(line), dict), f"{path}:{number}"
    records = read_events(folder)
    seqs = [int(r["seq"]) for r in records]
    assert all(b > a for a, b in itertools.pairwise(seqs)), seqs
    return records


def segments(records: list[Record]) -> list[list[Record]]:
    """The log cut at each ``started``: one list per service process."""
    out: list[list[Record]] = []
    for r in records:
        if r["kind"] == "started":
            out.append([])
        out[-1].append(r)
    return out


def check_no_release_without_its_own_detection(segment: list[Record]) -> None:
    states = [r for r in segment if r["kind"] == "state"]  # none when killed straight after ``started``
    assert not states or states[0]["detail"]["from"] == "waiting_for_autopilot", states[0]
    detected = False
    for r in segment:
        if r["kind"] == "detection" and r["detail"].get("acted"):
            detected = True
        releasing = r["kind"] == "released" or (r["kind"] == "state" and r["detail"]["to"] in
                                                ("releasing", "released"))
        assert not releasing or detected, f"seq {r['seq']}: {r['kind']} without a detection since started"


def test_kill_9_in_hover_mid_release_and_mid_write_leaves_a_whole_log_and_no_release_without_a_detection(
        tmp_path: Path) -> None:
    port = free_udp_port()
    folder = tmp_path / "events"
    started = 0
    rounds = random.Random(6)

    def start() -> tuple[Service, int]:
        nonlocal started
        seq0 = last_seq(folder) if folder.exists() else 0
        started += 1
        return Service(port, folder), seq0

    service, seq0 = start()
    wait_for(folder, seq0, lambda r: r["kind"] == "started", 30, service)
    # seed 7: pulls at t = 12.8, 26.6 and 39.3 s of 45 s
    fake = Fake(port, "--scenario", "sdp", "--count", "3", "--seed", "7", "--duration", "45")
    try:
        # (a) in the hover
        wait_for(folder, seq0, state_to("ready"), 30, service)
        service.kill9()
        check_log(folder)

        # (b) in the middle of the release: killed at the detection, before the gripper's ACCEPTED
        service, seq0 = start()
        wait_for(folder, seq0, state_to("ready"), 20, service)
        detection = wait_for(folder, seq0, lambda r: r["kind"] == "detection" and r["detail"].get("acted"),
                             20, service)
        service.kill9()
        after_kill = check_log(folder)
        assert not any(r["kind"] == "released" for r in after_kill if r["seq"] > detection["seq"]), \
            "the kill came after the release: the test did not kill mid-release"

        # the restarted service comes up safe and releases the next pull, on its own detection
        service, seq0 = start()
        wait_for(folder, seq0, state_to("ready"), 20, service)
        wait_for(folder, seq0, lambda r: r["kind"] == "released", 20, service)
        service.kill9()  # released, before it gives control back

        # (c) while it writes its start-up events: killed at random times, several rounds
        for _ in range(3):
            service, seq0 = start()
            wait_for(folder, seq0, lambda r: r["kind"] == "started", 30, service)
            time.sleep(rounds.uniform(0.0, 0.8))
            service.kill9()
            check_log(folder)
        # and a tear as a power cut in the middle of a write would leave one
        with (folder / "events.jsonl").open("ab") as f:
            f.write(b'{"seq": 999999, "utc": "2026-12-')
        service, seq0 = start()
        wait_for(folder, seq0, state_to("ready"), 20, service)
        fake_out = fake.finish(timeout=40)
        err = service.stop()
    finally:
        if fake.proc.poll() is None:
            fake.proc.kill()
        if service.proc.poll() is None:
            service.proc.kill()
    assert fake.proc.returncode == 0, fake_out
    assert "Traceback" not in err, err

    records = check_log(folder)
    kinds = [r["kind"] for r in records]
    assert kinds.count("started") == started == 7
    assert kinds.count("stopped") == 1 and kinds[-1] == "stopped"
    torn = [r for r in records if r["kind"] == "log" and r["detail"]["problem"] == "torn_tail"]
    assert len(torn) == 1 and (folder / "events.jsonl.torn").read_bytes().startswith(b'{"seq": 999999')
    assert max(int(r["seq"]) for r in records) < 999999
    parts = segments(records)
    assert len(parts) == 7
    for part in parts:
        check_no_release_without_its_own_detection(part)
    # every release the autopilot received answers a detection in the log, made just before it
    acted = [int(r["time_boot_ms"]) for r in records if r["kind"] == "detection" and r["detail"].get("acted")]
    releases = fake.releases_ms()
    assert releases, fake_out  # the next pull's, at least (the mid-release one too when sent before the kill)
    for at in releases:
        assert any(at - 2000 <= d <= at for d in acted), (at, acted, fake_out)
    assert len(releases) <= len(acted)


def test_an_events_folder_that_cannot_be_written_stops_the_start_with_one_clear_line(tmp_path: Path) -> None:
    plain = tmp_path / "a-file"
    plain.write_text("not a folder\n")
    not_a_log = tmp_path / "not-a-log"
    not_a_log.mkdir()
    (not_a_log / "events.jsonl").write_bytes(b"\x00" * 300_000)  # no record in it: not ours
    cases = [plain / "events", plain, not_a_log]
    runs = [(folder, Service(free_udp_port(), folder)) for folder in cases]
    for folder, service in runs:
        _, err = service.proc.communicate(timeout=60)  # it stops by itself
        assert service.proc.returncode not in (0, None), (folder, err)
        assert str(folder) in err, err
        assert "Traceback" not in err, err
        assert len(err.strip().splitlines()) <= 2, err


def test_a_full_disk_while_running_is_reported_and_a_pull_is_still_released(tmp_path: Path) -> None:
    port = free_udp_port()
    folder = tmp_path / "events"
    status = tmp_path / "status.json"
    service = Service(port, folder, status=status)
    try:
        wait_for(folder, 0, lambda r: r["kind"] == "started", 30, service)
        fake = Fake(port, "--scenario", "sdp", "--count", "1", "--seed", "1", "--duration", "12")
        wait_for(folder, 0, state_to("ready"), 30, service)
        written = len(read_events(folder))
        # the disk is full from now on: the log's file is swapped for /dev/full under the service
        full = folder / "events.jsonl.new"
        full.symlink_to("/dev/full")
        os.replace(full, folder / "events.jsonl")
        fake_out = fake.finish(timeout=40)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            st = json.loads(status.read_text())
            if st["event_log_healthy"] is False:
                break
            time.sleep(0.1)
        assert service.proc.poll() is None, "the service stopped"
        assert st["event_log_healthy"] is False and st["healthy"] is False, st
        assert "No space left on device" in (st["event_log_error"] or ""), st
        assert "event log" in (st["reason"] or ""), st
        # the documented choice: a failure to log does not stop a deliberate pull's release
        assert fake.releases_ms(), fake_out
        assert "ack DO_GRIPPER: ACCEPTED" in fake_out
        # the disk has room again: the next line says what was missed
        (folder / "events.jsonl").unlink()
        err = service.stop()
    finally:
        if service.proc.poll() is None:
            service.proc.kill()
    assert service.proc.returncode == 0, err
    assert "Traceback" not in err, err
    after = read_events(folder)
    assert [r["kind"] for r in after][-1] == "stopped"
    recovered = [r for r in after if r["kind"] == "log" and r["detail"]["problem"] == "recovered"]
    assert recovered and recovered[0]["detail"]["failed_writes"] > 0, after
    assert written > 0


def test_a_disk_full_at_start_is_reported_and_the_service_runs_on(tmp_path: Path) -> None:
    folder = tmp_path / "events"
    folder.mkdir()
    (folder / "events.jsonl").symlink_to("/dev/full")  # the folder takes the probe; the log's file is full
    status = tmp_path / "status.json"
    service = Service(free_udp_port(), folder, status=status)
    try:
        deadline = time.monotonic() + 30
        st: dict[str, Any] = {}
        while time.monotonic() < deadline and st.get("event_log_healthy") is not False:
            time.sleep(0.1)
            if status.exists():
                st = json.loads(status.read_text())
        assert service.proc.poll() is None, service.stop()
        assert st.get("event_log_healthy") is False and "No space left on device" in (st["reason"] or ""), st
        err = service.stop()
    finally:
        if service.proc.poll() is None:
            service.proc.kill()
    assert "event log: cannot write" in err and "No space left on device" in err, err
    assert "Traceback" not in err, err


def test_a_restart_after_a_crash_mid_release_says_so_in_its_started_event(tmp_path: Path) -> None:
    folder = tmp_path / "events"
    folder.mkdir()
    previous = [
        {"seq": 1, "kind": "started", "detail": {}},
        {"seq": 2, "kind": "state", "detail": {"from": "ready", "to": "detected"}},
        {"seq": 3, "kind": "detection", "detail": {"isp": "sdp", "acted": True}},
        {"seq": 4, "kind": "state", "detail": {"from": "holding", "to": "releasing"}},
    ]  # and then kill -9: no `released`, no `stopped`
    common = {"utc": "2026-12-14T04:00:00.000000Z", "mono_s": 1.0, "vehicle": "qdrone-base",
              "severity": "notice", "time_boot_ms": 1000}
    (folder / "events.jsonl").write_text("".join(json.dumps({**common, **r}) + "\n" for r in previous))
    service = Service(free_udp_port(), folder)
    try:
        started = wait_for(folder, 4, lambda r: r["kind"] == "started", 30, service)
    finally:
        service.stop()
    was = started["detail"].get("previous_run")
    assert was is not None and was["clean"] is False and was["last_state"] == "releasing", started
    assert started["severity"] == "warning", started
