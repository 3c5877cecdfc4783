"""The service against a real ArduCopter: ``companion run`` on the companion port (SERIAL1) of
ArduCopter SITL's 3 kg quad, a GCS (the test's harness) on SERIAL0, the quad's profile made by
``companion identify`` and the shipped SDP model. Nothing on the other side was written here:
ArduPilot routes, answers the commands, runs the gripper and flies its own physics.

One SITL per module, booted to a GUIDED hover at 5 m once; each test starts its own service
with the gripper grabbed and the vehicle back at the hover point, and stops it at the end. The
people and the bumps are SITL's own (``SIM_SHOVE_*``, ``SIM_WIND_*``: see
``../shared/sitl/README.md``), shaped as in ``bench/sitl_people.py``: a person pulls the payload
down (+z, body frame) for 1.5 s with a ramp of 0.4 s each way; on this quad 4 m/s² (12 N) draws
it down ~15 cm (the shipped SDP found every pull of 1 s or more in that bench's 12).
"""

from __future__ import annotations

import concurrent.futures
import math
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import conformance
import pytest
from companion_run import ROOT, CompanionRun, Relay
from conftest import hovering_quad
from pymavlink.dialects.v20 import ardupilotmega

from companion.sim.ardupilot import COPTER_MODES, ArduCopterSitl, person_pull

HEIGHT_M = 5.0
CANNOT_MATCH: dict[str, str] = {}
"""Conformance steps whose answers cannot match, and why (docs/service.md lists them). None:
the first run found three differences (an interval for a message ArduCopter cannot send and a
mode without the custom-mode flag are DENIED; its gripper's STATUSTEXTs), fixed in the fake."""
SERVO_GRAB, SERVO_RELEASE = 1900, 1100  # ../shared/sitl/gripper.parm: GRIP_GRAB, GRIP_RELEASE
HOLD_S = 3.0  # the quad profile's hold.time_s
_CMD_DO_GRIPPER = 211


@pytest.fixture(scope="module")
def sitl(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ArduCopterSitl]:
    yield from hovering_quad(tmp_path_factory, "sitl-service", HEIGHT_M)


def servo8(sitl: ArduCopterSitl) -> int:
    m = sitl.wait_message("SERVO_OUTPUT_RAW", 5.0)
    return int(m.servo8_raw)


def at_the_hover_with_the_payload(sitl: ArduCopterSitl) -> None:
    """The vehicle back at its hover point in GUIDED, the gripper grabbed by the GCS."""
    if sitl.mode != COPTER_MODES["GUIDED"]:
        sitl.set_mode("GUIDED")
    sitl.goto_z(HEIGHT_M, timeout_s=60.0)
    if servo8(sitl) != SERVO_GRAB:
        assert sitl.command_long(_CMD_DO_GRIPPER, 1, 1) == 0, "the GCS could not grab the payload"
        sitl.sleep_sim(1.0)
    assert servo8(sitl) == SERVO_GRAB


@pytest.fixture
def service(sitl: ArduCopterSitl, tmp_path: Path) -> Iterator[CompanionRun]:
    """The vehicle at its hover point in GUIDED with the payload grabbed; a fresh service."""
    at_the_hover_with_the_payload(sitl)
    with CompanionRun(sitl.companion_connection, tmp_path / "service") as run:
        run.wait_state("ready", timeout_s=60.0)
        yield run


def released(run: CompanionRun) -> list[dict[str, object]]:
    return run.events("released")


def gripper_commands(run: CompanionRun) -> list[dict[str, object]]:
    return [e for e in run.events("command") if e["detail"].get("command") == _CMD_DO_GRIPPER]


def test_ready_beside_a_gcs_with_what_was_asked_and_delivered_reported(
        sitl: ArduCopterSitl, service: CompanionRun) -> None:
    """It binds to the autopilot (not to the GCS whose messages ArduPilot routes to it), asks
    for its streams, becomes ready in the GUIDED hover, and ``companion health`` says so with
    each stream's asked, delivered and needed rate."""
    bound = service.wait_event("link", 10.0, lambda e: e["detail"].get("notice") == "bound")
    assert (bound["detail"]["system_id"], bound["detail"]["component_id"]) == (1, 1)
    asked = {e["detail"]["stream"] for e in service.events("link")
             if e["detail"].get("notice") == "rate_requested" and e["detail"].get("result") == "accepted"}
    assert {"ATTITUDE", "LOCAL_POSITION_NED", "HIGHRES_IMU"} <= asked
    service.wait(lambda: service.status().get("healthy"), 10.0, "a healthy status")
    streams = service.status()["streams"]
    for name in ("ATTITUDE", "LOCAL_POSITION_NED", "HIGHRES_IMU"):
        s = streams[name]
        assert s["rate_hz"] >= s["needed_hz"] > 0, (name, s)
        assert s["asked_hz"] >= s["needed_hz"]
    code, out = service.health()
    assert code == 0 and out.startswith("healthy (state ready)"), out
    assert "ATTITUDE: asked 250 Hz, delivered" in out and "needs 50 Hz" in out, out


def test_wind_knocks_and_pushes_release_nothing(sitl: ArduCopterSitl, service: CompanionRun) -> None:
    """5 m/s of turbulent wind, two hard knocks on the frame (13 m/s², 0.1 s: 40 N), a push up
    and one sideways: no release command, the gripper still closed, and the service still ready."""
    said_before = sum("Gripper load released" in t for t in sitl.statustexts)
    sitl.wind(5.0, direction_deg=45.0, turbulence=1.0)
    try:
        sitl.sleep_sim(12.0)
        for _ in range(2):
            sitl.shove(lambda t: 13.0, 0.1)
            sitl.sleep_sim(3.0)
        sitl.shove(person_pull(-3.0, 0.8, 0.2), 0.8)  # a hand pushing it up
        sitl.sleep_sim(3.0)
        sitl.shove(person_pull(3.0, 0.8, 0.2), 0.8, axis="X")  # someone walking into it
        sitl.sleep_sim(4.0)
    finally:
        sitl.wind(0.0)
    assert released(service) == [] and gripper_commands(service) == []
    assert servo8(sitl) == SERVO_GRAB
    assert sum("Gripper load released" in t for t in sitl.statustexts) == said_before
    service.wait_state("ready", timeout_s=30.0)


def test_commanded_moves_release_nothing(sitl: ArduCopterSitl, service: CompanionRun) -> None:
    """The ground station sends the vehicle down 1.5 m, back up, and turns it 60°: GUIDED
    moves that draw the vehicle from its hover as a pull would, but that no person made. The
    service drops its hover references when the autopilot's position target moves (twice
    here: the yaw target is not compared), releases nothing, and is ready again once the
    vehicle has settled where it was sent."""
    for move in (lambda: sitl.goto_z(HEIGHT_M - 1.5), lambda: sitl.goto_z(HEIGHT_M),
                 lambda: sitl.set_yaw(60.0), lambda: sitl.set_yaw(0.0)):
        move()
        sitl.sleep_sim(1.0)
        service.wait_state("ready", timeout_s=30.0)
    assert released(service) == [] and gripper_commands(service) == []
    assert servo8(sitl) == SERVO_GRAB
    moved = [e for e in service.events("state") if "commanded move" in str(e["detail"].get("why"))]
    assert len(moved) >= 2, service.states()


def test_a_pull_is_released_within_1_5_s_and_control_given_back(
        sitl: ArduCopterSitl, service: CompanionRun) -> None:
    """From BRAKE (a hover the profile allows): a person pulls; the service detects, holds in
    GUIDED at the pull's onset, opens the gripper (servo 8 to its release PWM, ArduPilot says
    "Gripper load released") within 1.5 s of the pull's start on the autopilot's clock, and
    after the profile's hold time gives BRAKE back."""
    sitl.set_mode("BRAKE")
    service.wait(lambda: service.status().get("mode") == "BRAKE", 10.0, "the service seeing BRAKE")
    sitl.sleep_sim(3.0)  # hover_settle_s 2 s in the new mode
    service.wait_state("ready", timeout_s=30.0)
    truth = sitl.shove(person_pull(4.0, 1.5), 1.5)
    start_ms = truth[0][0]
    ev = service.wait_event("released", 10.0)
    assert ev["time_boot_ms"] - start_ms <= 1500, f"pull start → release {ev['time_boot_ms'] - start_ms} ms"
    acks = {e["detail"]["what"]: e["detail"]["result"] for e in service.events("ack")}
    assert acks.get("hold (mode GUIDED)") == "accepted", acks
    assert acks.get("release (DO_GRIPPER)") == "accepted", acks
    sitl.sleep_sim(1.0)
    assert servo8(sitl) == SERVO_RELEASE
    assert any("Gripper load released" in t for t in sitl.statustexts), sitl.statustexts[-10:]
    service.wait(lambda: sitl.mode == COPTER_MODES["BRAKE"], HOLD_S + 10.0, "BRAKE given back")
    assert acks_after(service).get("give control back (mode BRAKE)") == "accepted"
    assert service.status()["state"] == "released"


def acks_after(run: CompanionRun) -> dict[str, str]:
    return {e["detail"]["what"]: e["detail"]["result"] for e in run.events("ack")}


def test_the_gcs_changing_the_mode_during_the_hold_wins(sitl: ArduCopterSitl, service: CompanionRun) -> None:
    """From BRAKE: a pull is released and held in GUIDED; during the hold the ground station
    lands the vehicle. The service does not take BRAKE back from it, and says so."""
    sitl.set_mode("BRAKE")
    sitl.sleep_sim(3.0)
    service.wait_state("ready", timeout_s=30.0)
    sitl.shove(person_pull(4.0, 1.5), 1.5)
    service.wait_event("released", 10.0)
    sitl.set_mode("LAND")
    try:
        said = service.wait_event("command", HOLD_S + 10.0,
                                  lambda e: "changed by someone else" in str(e["detail"].get("what")))
        assert "LAND" in said["detail"]["what"] and "BRAKE not restored" in said["detail"]["what"]
        sitl.sleep_sim(1.0)
        assert sitl.mode == COPTER_MODES["LAND"]
        assert "give control back (mode BRAKE)" not in acks_after(service)
    finally:
        sitl.set_mode("GUIDED")


def test_rates_reset_on_its_link_and_a_cut_link_are_noticed_and_the_next_pull_released(
        sitl: ArduCopterSitl, tmp_path: Path) -> None:
    """The service's link goes through a relay (a cable, a router). A ground station sharing
    that link sets ATTITUDE to 10 Hz (ArduPilot keeps message intervals per link: only a
    client of the same link can): the service stops being ready, names the stream, asks for
    its rate again and is ready again. Then the link is cut for 4 s: it says so, waits for the
    autopilot, reconnects, becomes ready, and the next pull is released."""
    at_the_hover_with_the_payload(sitl)
    relay = Relay(int(sitl.companion_connection.rsplit(":", 1)[1]))
    try:
        with CompanionRun(relay.connection, tmp_path / "service") as run:
            run.wait_state("ready", timeout_s=60.0)
            asked_before = len(asked_for(run, "ATTITUDE"))
            gcs = ardupilotmega.MAVLink(None, srcSystem=255, srcComponent=190)
            relay.inject(gcs.command_long_encode(1, 1, 511, 0, 30, 100_000, 0, 0, 0, 0, 0).pack(gcs))
            slow = run.wait_event("health", 15.0, lambda e: any(
                str(p).startswith("ATTITUDE at") and "needed" in str(p)
                for p in e["detail"].get("problems", [])))
            assert slow["detail"]["telemetry"] == "unhealthy"
            run.wait(lambda: len(asked_for(run, "ATTITUDE")) > asked_before, 15.0, "ATTITUDE asked for again")
            run.wait_state("ready", timeout_s=30.0)
            assert run.status()["streams"]["ATTITUDE"]["rate_hz"] >= 50
            relay.cut()
            run.wait_state("waiting_for_autopilot", timeout_s=15.0)
            assert any(e["detail"].get("notice") in ("lost", "transport_closed") for e in run.events("link"))
            sitl.sleep_sim(4.0)
            relay.restore()
            run.wait_state("ready", timeout_s=60.0)
            assert relay.connections >= 2
            truth = sitl.shove(person_pull(4.0, 1.5), 1.5)
            ev = run.wait_event("released", 10.0)
            assert ev["time_boot_ms"] - truth[0][0] <= 1500
    finally:
        relay.close()


def asked_for(run: CompanionRun, stream: str) -> list[dict[str, object]]:
    return [e for e in run.events("link") if e["detail"].get("notice") == "rate_requested"
            and e["detail"].get("stream") == stream]


def test_a_refused_gripper_is_reported_and_the_payload_still_held(
        sitl: ArduCopterSitl, service: CompanionRun) -> None:
    """With ArduPilot's gripper turned off (GRIP_ENABLE 0) a pull is detected and held, the
    release is refused by the autopilot: a critical error names it, nothing says released, the
    servo stays at its grab PWM and the service is ready again."""
    sitl.set_param("GRIP_ENABLE", 0)
    try:
        sitl.shove(person_pull(4.0, 1.5), 1.5)
        err = service.wait_event("error", 10.0, lambda e: e["detail"].get("what") == "release failed")
        assert err["severity"] == "critical" and err["detail"]["result"] != "accepted"
        service.wait(lambda: "release failed: payload held" in str(
            [e["detail"].get("why") for e in service.events("state")]), 10.0, "the payload reported held")
        assert released(service) == []
        assert servo8(sitl) == SERVO_GRAB
        service.wait_state("ready", timeout_s=30.0)
    finally:
        sitl.set_param("GRIP_ENABLE", 1)


def test_below_the_minimum_height_nothing_is_released(sitl: ArduCopterSitl, service: CompanionRun) -> None:
    """Under the profile's 1 m minimum the service is on the ground as far as releasing goes:
    a pull there opens nothing."""
    sitl.goto_z(0.7, wait=False)
    try:
        service.wait_state("on_ground", timeout_s=30.0)
        sitl.sleep_sim(3.0)
        assert sitl.height < 1.0 and sitl.armed
        sitl.shove(person_pull(3.0, 1.5), 1.5)
        sitl.sleep_sim(4.0)
        assert released(service) == [] and gripper_commands(service) == []
        assert servo8(sitl) == SERVO_GRAB
        assert any("below 1 m" in str(e["detail"].get("why")) for e in service.events("state"))
    finally:
        sitl.goto_z(HEIGHT_M, timeout_s=60.0)


def test_the_fake_autopilot_answers_as_arducopter_does(sitl: ArduCopterSitl, tmp_path: Path) -> None:
    """The same command sequence (``conformance.STEPS``: message intervals, modes, the gripper,
    a servo, a wrong target, an unknown command) from the companion's port to ArduCopter SITL
    and to ``companion sim serve`` as ArduPilot: the same results, ACKs, modes in the next
    HEARTBEAT, gripper STATUSTEXTs and ATTITUDE rates, but for :data:`CANNOT_MATCH`."""
    at_the_hover_with_the_payload(sitl)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # the fake flies the paper's PD loops, not the quad's cascade: the hexarotor, as ArduPilot
    fake = subprocess.Popen([sys.executable, "-m", "companion.cli", "sim", "serve", "--airframe",
                             str(ROOT / "airframes" / "f550-hexa.yaml"), "--flavour", "ardupilot",
                             "--connection", f"tcpin:127.0.0.1:{port}", "--scenario", "hover",
                             "--duration", "300"], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:  # the two probes side by side (each ~30 s; neither endpoint knows of the other)
        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            probing = pool.submit(conformance.probe, f"tcp:127.0.0.1:{port}", wait_for_attitude=True)
            real = conformance.probe(sitl.companion_connection)
            ours = probing.result()
    finally:
        fake.terminate()
        fake.wait(10)
    at_the_hover_with_the_payload(sitl)
    differ = []
    for r, f in zip(real, ours, strict=True):
        if r.step in CANNOT_MATCH:
            continue
        got = {"results": [x for x, _ in f.results], "mode": f.mode,
               "gripper texts": [t for t in f.texts if "ripper" in t]}
        want = {"results": [x for x, _ in r.results], "mode": r.mode,
                "gripper texts": [t for t in r.texts if "ripper" in t]}
        if got != want:
            differ.append(f"{r.step}: ArduCopter {want}, fake {got}")
        if r.attitude_hz is not None and f.attitude_hz is not None and \
                abs(r.attitude_hz - f.attitude_hz) > 0.2 * max(r.attitude_hz, 5.0):
            differ.append(f"{r.step}: ATTITUDE at {r.attitude_hz:.0f} Hz on ArduCopter, "
                          f"{f.attitude_hz:.0f} on the fake")
    assert not differ, "\n".join(differ)


def test_landing_releases_nothing(sitl: ArduCopterSitl, service: CompanionRun) -> None:
    """The vehicle lands (LAND) and disarms itself: the service follows it down to on_ground,
    and the touchdown's jolt opens nothing."""
    sitl.set_mode("LAND")
    service.wait(lambda: not sitl.armed, 120.0, "the vehicle landed and disarmed")
    service.wait_state("on_ground", timeout_s=20.0)
    assert released(service) == [] and gripper_commands(service) == []
    assert servo8(sitl) == SERVO_GRAB
    assert math.isfinite(sitl.height)


def test_an_autopilot_reboot_is_followed_and_its_streams_asked_for_again(
        sitl: ArduCopterSitl, tmp_path: Path) -> None:
    """On the ground (ArduPilot refuses a reboot while armed; the landing test before this one
    put it there) the ground station reboots the autopilot: SITL restarts its process and
    closes its ports. The service says the link was lost, connects again, says the autopilot
    rebooted, asks for its streams again (a rebooted ArduCopter streams nothing on the
    companion port until asked) and gets them, and stays on the ground with nothing sent to
    the gripper."""
    if sitl.armed:  # run on its own
        sitl.set_mode("LAND")
        sitl.wait_message("HEARTBEAT", 120.0, lambda hb: not hb.base_mode & 128)
    with CompanionRun(sitl.companion_connection, tmp_path / "service") as run:
        run.wait_state("on_ground", timeout_s=60.0)
        asked = {name: len(asked_for(run, name)) for name in ("ATTITUDE", "HIGHRES_IMU")}
        sitl.reboot()
        run.wait_event("autopilot", 60.0, lambda e: e["detail"].get("what") == "reboot")
        assert [e for e in run.events("link") if e["detail"].get("notice") in ("lost", "transport_closed")]
        for name, before in asked.items():
            run.wait(lambda name=name, before=before: len(asked_for(run, name)) > before, 30.0,
                     f"{name} asked for again")

        def delivered() -> bool:
            streams = run.status().get("streams", {})
            return all(streams.get(n, {}).get("rate_hz", 0) >= streams.get(n, {}).get("needed_hz", 1)
                       for n in ("ATTITUDE", "HIGHRES_IMU"))

        run.wait(delivered, 30.0, "ATTITUDE and HIGHRES_IMU delivered at their needed rates again")
        run.wait_state("on_ground", timeout_s=10.0)  # disarmed, though its position is not back yet
        assert released(run) == [] and gripper_commands(run) == []

