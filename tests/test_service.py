"""The service end to end: `Service` against the fake autopilot, over real UDP sockets, in both
flavours. Each scenario plays in real time (about 12 s); the negative ones run side by side."""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from companion.events import read_events
from companion.messages import (
    MAV_CMD_DO_GRIPPER,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_DO_SET_SERVO,
    MAV_RESULT_ACCEPTED,
    Attitude,
    Heartbeat,
    LocalPositionNed,
    SetPositionTargetLocalNed,
)
from companion.model import Model, load_model
from companion.profile import Profile, load_profile
from companion.service import Service, ServiceConfig
from companion.sim.serve import CommandPolicy, FakeAutopilot, ServeConfig
from companion.transport import open_transport

ROOT = Path(__file__).resolve().parent.parent
BASE = load_profile(ROOT / "airframes" / "qdrone-base.yaml")  # PX4, DO_GRIPPER, AUTO.LOITER hold
HEXA = load_profile(ROOT / "airframes" / "f550-hexa.yaml")  # ArduPilot, servo 9, GUIDED hold
SDP = load_model(ROOT / "models" / "sdp")
CDDP = load_model(ROOT / "models" / "cddp")
RELEASES = (MAV_CMD_DO_GRIPPER, MAV_CMD_DO_SET_SERVO)
PULL_TO_RELEASE_S = 1.5  # the figure: pull start to the release's ACK


@dataclass
class Flight:
    """One scenario flown: the fake autopilot, the service, and what the service recorded."""

    fake: FakeAutopilot
    service: Service
    events: list[dict[str, Any]] = field(default_factory=list)
    loop_lag_s: list[float] = field(default_factory=list)  # how late each 20 ms tick of the loop woke
    kernel_drops: int | None = None  # datagrams the kernel dropped at the service's socket (Linux)

    def kinds(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e["kind"] == kind]

    def states(self) -> list[str]:
        return [e["detail"]["to"] for e in self.kinds("state")]

    def commands(self, *ids: int) -> list[tuple[float, Any]]:
        return [(t, c) for t, c in self.fake.commands if c.command in ids]

    def final_acks(self, command: int) -> list[tuple[float, Any]]:
        return [(t, a) for t, a in self.fake.acks_sent
                if a.command == command and a.result == MAV_RESULT_ACCEPTED]

    def pull_start_monotonic(self) -> float:
        script = self.fake.script
        assert script is not None and script.interactions, "the script has no interaction"
        return script.interactions[0].monotonic


async def fly(tmp: Path, airframe: Profile, scenario: str, seed: int, *, models: tuple[Model, ...] = (SDP,),
              duration_s: float = 12.0, flavour: str | None = None,
              during: Callable[[FakeAutopilot, Service], Awaitable[None]] | None = None,
              stop_when: Callable[[FakeAutopilot, Service], bool] | None = None,
              serve: dict[str, Any] | None = None, service: dict[str, Any] | None = None,
              fake_profile: Profile | None = None) -> Flight:
    """Fly ``scenario`` on the fake autopilot with the service bound to it over UDP."""
    listen = await open_transport("udpin:127.0.0.1:0")
    port = listen.local_address[1]  # type: ignore[attr-defined]
    fake_end = await open_transport(f"udpout:127.0.0.1:{port}")
    fake = FakeAutopilot(ServeConfig(profile=fake_profile or airframe, scenario=scenario, seed=seed,
                                     duration_s=duration_s, flavour=flavour,  # type: ignore[arg-type]
                                     **(serve or {})), fake_end)
    events_dir = tmp / f"events-{scenario.replace('+', '-')}-{seed}-{time.monotonic_ns()}"
    cfg = ServiceConfig(connection=f"udpin:127.0.0.1:{port}", airframe=airframe, base=BASE, models=models,
                        events_dir=events_dir, **(service or {}))
    from companion.link import Link

    svc = Service(cfg, link=Link(cfg.link_config(), listen))
    svc_task = asyncio.create_task(svc.run(), name="service")
    fake_task = asyncio.create_task(fake.run(), name="fake")
    extra = asyncio.create_task(during(fake, svc)) if during is not None else None
    lag: list[float] = []
    ticks = asyncio.create_task(_loop_lag(lag))
    try:
        async with asyncio.timeout(duration_s + 30):
            while not fake_task.done():
                if stop_when is not None and stop_when(fake, svc):
                    break
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.3)  # the last ACKs and events
    finally:
        for task in (extra, fake_task, svc_task, ticks):
            if task is not None:
                task.cancel()
        for task in (extra, fake_task, svc_task, ticks):
            if task is not None:
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        drops = listen.kernel_drops()  # type: ignore[attr-defined]
        await fake_end.close()
        await listen.close()
    return Flight(fake, svc, read_events(events_dir), lag, drops)


async def _loop_lag(out: list[float]) -> None:
    """How late the event loop wakes a 20 ms sleep, each time: a loop that cannot keep up with the
    flights on it (a slow or busy machine) reads the datagrams late, and a failure should say so."""
    loop = asyncio.get_running_loop()
    while True:
        t = loop.time()
        await asyncio.sleep(0.02)
        out.append(loop.time() - t - 0.02)


def released(f: Flight) -> bool:
    return "released" in f.service.history


def run(coro: Awaitable[Flight]) -> Flight:
    return asyncio.run(coro)  # type: ignore[arg-type]


# -- a pull releases, in both flavours -----------------------------------------------------------


def test_px4_pull_holds_in_loiter_then_opens_the_gripper_within_1_5_s(tmp_path: Path) -> None:
    f = run(fly(tmp_path, BASE, "sdp", 1, stop_when=lambda fake, s: fake.gripper == "open"))
    hold = f.commands(MAV_CMD_DO_SET_MODE)
    grip = f.commands(MAV_CMD_DO_GRIPPER)
    assert hold and grip, f"no hold or release sent; states {f.service.history}"
    assert hold[0][1].params[1:3] == (4.0, 3.0)  # AUTO.LOITER: main 4, sub 3
    assert hold[0][0] < grip[0][0]  # hold first, then release
    assert grip[0][1].params[:2] == (1.0, 0.0)  # gripper 1, release
    assert f.fake.gripper == "open"
    ack_t = f.final_acks(MAV_CMD_DO_GRIPPER)[0][0]
    assert ack_t - f.pull_start_monotonic() <= PULL_TO_RELEASE_S
    assert f.states()[-4:] == ["detected", "holding", "releasing", "released"]
    acks = {e["detail"]["what"]: e["detail"]["result"] for e in f.kinds("ack")}
    assert acks["release (DO_GRIPPER)"] == "accepted" and acks["hold (mode AUTO.LOITER)"] == "accepted"
    # the ground station is told, through the autopilot
    texts = [t.text for _, t in f.fake.statustexts]
    assert any("SDP detected" in t for t in texts) and any("payload released" in t for t in texts)
    assert all(t.startswith("HC ") and len(t) <= 50 for t in texts)


def test_ardupilot_pull_holds_in_guided_at_the_onset_position_then_moves_the_servo(tmp_path: Path) -> None:
    f = run(fly(tmp_path, HEXA, "sdp", 1, stop_when=lambda fake, s: fake.servo_pwm.get(9) == 1900))
    hold = f.commands(MAV_CMD_DO_SET_MODE)
    servo = f.commands(MAV_CMD_DO_SET_SERVO)
    assert hold and servo, f"no hold or release sent; states {f.service.history}"
    assert hold[0][1].params[1] == 4.0  # GUIDED
    assert servo[0][1].params[:2] == (9.0, 1900.0)
    assert f.fake.servo_pwm[9] == 1900 and f.fake.mode == "GUIDED"
    targets = [sp for _, sp in f.fake.position_targets]
    assert targets and isinstance(targets[0], SetPositionTargetLocalNed)
    assert -targets[0].z > HEXA.safety.min_height_m  # held where it hovered, not at the ground
    ack_t = f.final_acks(MAV_CMD_DO_SET_SERVO)[0][0]
    assert ack_t - f.pull_start_monotonic() <= PULL_TO_RELEASE_S


def test_paced_reads_wake_the_service_a_fraction_as_often_and_release_as_soon(tmp_path: Path) -> None:
    """Between pulls the service leaves its socket unread until the datagram that can complete
    the next one (one wake-up per pull instead of one per datagram): the flight is detected
    and released within the same bound as the same flight flown with every datagram read as
    it comes, with well under two thirds of its wake-ups."""
    def servo_open(fake: FakeAutopilot, s: Service) -> bool:
        return fake.servo_pwm.get(9) == 1900

    async def both() -> list[Flight]:
        return list(await asyncio.gather(
            fly(tmp_path, HEXA, "sdp", 1, stop_when=servo_open),
            fly(tmp_path, HEXA, "sdp", 1, stop_when=servo_open, service={"pace_reads": False})))

    paced, every = asyncio.run(both())
    for f in (paced, every):
        assert released(f), f"not released; states {f.service.history}"
        ack_t = f.final_acks(MAV_CMD_DO_SET_SERVO)[0][0]
        assert ack_t - f.pull_start_monotonic() <= PULL_TO_RELEASE_S
        assert [e for e in f.kinds("detection") if e["detail"]["acted"]]
    wakeups = [f.service.link.transport.wakeups for f in (paced, every)]  # type: ignore[attr-defined]
    assert wakeups[0] < 0.6 * wakeups[1], wakeups


def test_the_supervisor_ticks_in_the_read_wake_ups_while_telemetry_flows_and_alone_after(
        tmp_path: Path) -> None:
    """The state machine's 50 ms tick runs inside the wake-ups that read telemetry (each
    wake-up of its own costs CPU), and goes on by itself once the autopilot falls silent."""

    async def silence(fake: FakeAutopilot, s: Service) -> None:
        while s.state != "ready":
            await asyncio.sleep(0.05)
        tick = s._tick
        counts = [tick.ticks, tick.own_wakeups]
        await asyncio.sleep(2.0)
        seen["flowing"] = (tick.ticks - counts[0], tick.own_wakeups - counts[1])
        fake.cut_link(3.0)  # the autopilot falls silent
        await asyncio.sleep(1.0)
        counts = [tick.ticks, tick.own_wakeups]
        await asyncio.sleep(1.0)
        seen["silent"] = (tick.ticks - counts[0], tick.own_wakeups - counts[1])

    seen: dict[str, tuple[int, int]] = {}
    f = run(fly(tmp_path, HEXA, "hover", 3, duration_s=10.0, during=silence,
                stop_when=lambda fake, s: "silent" in seen))
    ticks, own = seen["flowing"]
    assert ticks >= 0.7 * 2.0 / 0.05, seen  # every 50 ms, give or take a read
    assert own <= 0.15 * ticks, seen
    ticks, own = seen["silent"]
    assert ticks >= 0.5 * 1.0 / 0.1 and own == ticks, seen  # on its own, at least every 100 ms
    health = [e["detail"]["telemetry"] for e in f.kinds("health")]
    assert health[:2] == ["healthy", "unhealthy"], health  # and it noticed


def test_control_goes_back_after_the_hold_unless_the_pilot_took_it_meanwhile(tmp_path: Path) -> None:
    async def pilot(fake: FakeAutopilot, svc: Service) -> None:
        while fake.gripper != "open":
            await asyncio.sleep(0.05)
        fake.mode = "AUTO.RTL"  # the pilot (or a failsafe) changes mode during the hold

    f = run(fly(tmp_path, BASE, "sdp", 1, during=pilot, stop_when=lambda fake, s: s.handovers == 1))
    modes = [c.params[1:3] for _, c in f.commands(MAV_CMD_DO_SET_MODE)]
    assert modes == [(4.0, 3.0)]  # the hold (AUTO.LOITER), and no POSCTL over the pilot's RTL
    assert f.fake.mode == "AUTO.RTL"
    assert any("not restored" in e["detail"]["what"] for e in f.kinds("command"))
    # and without the pilot, POSCTL comes back after the hold (the first PX4 test's flight)
    g = run(fly(tmp_path, BASE, "sdp", 1, stop_when=lambda fake, s: s.handovers == 1))
    assert [c.params[1:3] for _, c in g.commands(MAV_CMD_DO_SET_MODE)] == [(4.0, 3.0), (3.0, 0.0)]
    assert g.fake.mode == "POSCTL"


def test_px4_hold_by_reposition(tmp_path: Path) -> None:
    reposition = replace(BASE, hold=replace(BASE.hold, method="reposition"))
    f = run(fly(tmp_path, reposition, "sdp", 1, stop_when=lambda fake, s: fake.gripper == "open"))
    from companion.messages import MAV_CMD_DO_REPOSITION

    hold = f.commands(MAV_CMD_DO_REPOSITION)
    assert hold and hold[0][1].params[1] == 1.0  # MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    assert f.fake.gripper == "open" and released(f)


# -- what must release nothing -----------------------------------------------------------------------


def test_wind_pushes_and_slow_motion_release_nothing_nor_does_a_single_pull_for_the_cddp_model(
        tmp_path: Path) -> None:
    async def all_at_once() -> list[tuple[str, Flight]]:
        cases = [
            ("wind 5 m/s, PX4", fly(tmp_path, BASE, "wind", 2, serve={"wind_m_s": 5.0})),
            ("pushes and a knock, ArduPilot", fly(tmp_path, HEXA, "push+knock", 2)),
            ("moving 10 cm/s, PX4", fly(tmp_path, BASE, "move", 2)),
            ("single pull, CDDP model, ArduPilot", fly(tmp_path, HEXA, "sdp", 1, models=(CDDP,))),
        ]
        flights = await asyncio.gather(*(c for _, c in cases))
        return [(name, f) for (name, _), f in zip(cases, flights, strict=True)]

    for name, f in asyncio.run(all_at_once()):
        assert "ready" in f.service.history, f"{name}: never became ready ({f.service.history})"
        assert not f.commands(*RELEASES), f"{name}: a release was sent"
        assert not released(f), f"{name}: released"


def test_cddp_model_releases_on_a_double_pull(tmp_path: Path) -> None:
    f = run(fly(tmp_path, HEXA, "cddp", 1, models=(CDDP,), duration_s=14.0,
                stop_when=lambda fake, s: fake.servo_pwm.get(9) == 1900))
    assert released(f), f"states {f.service.history}; detections {f.service.findings}"
    assert f.kinds("detection")[0]["detail"]["isp"] == "cddp"


# -- the gate ------------------------------------------------------------------------------------------


def test_dry_run_detects_but_sends_no_command(tmp_path: Path) -> None:
    f = run(fly(tmp_path, BASE, "sdp", 1, service={"dry_run": True},
                stop_when=lambda fake, s: bool(s.findings) and s.state in ("released", "ready")))
    assert f.service.findings, f"nothing detected; states {f.service.history}"
    assert not f.commands(MAV_CMD_DO_GRIPPER, MAV_CMD_DO_SET_MODE)
    assert f.fake.gripper == "closed"
    assert any(e["detail"].get("dry_run") for e in f.kinds("command"))


def test_a_mode_the_profile_does_not_allow_blocks_the_release(tmp_path: Path) -> None:
    strict = replace(BASE, safety=replace(BASE.safety, allowed_modes=("AUTO.MISSION",)))
    f = run(fly(tmp_path, strict, "sdp", 1, fake_profile=BASE,  # the autopilot flies POSCTL
                stop_when=lambda fake, s: bool(s.findings)))
    assert f.service.findings
    gates = f.kinds("gate")
    assert gates and gates[0]["detail"]["passed"] is False
    assert any("mode POSCTL not allowed" in why for why in gates[0]["detail"]["failed"])
    assert not f.commands(*RELEASES) and f.fake.gripper == "closed"


def test_a_hold_the_autopilot_denies_aborts_the_release(tmp_path: Path) -> None:
    f = run(fly(tmp_path, HEXA, "sdp", 1, serve={"policies": {MAV_CMD_DO_SET_MODE: CommandPolicy("deny")}},
                stop_when=lambda fake, s: "holding" in s.history and s.state in ("hover_settling", "ready")))
    assert f.commands(MAV_CMD_DO_SET_MODE), "no hold sent"
    assert not f.commands(MAV_CMD_DO_SET_SERVO), "released without a hold"
    errors = [e for e in f.kinds("error") if e["severity"] == "critical"]
    assert errors and "release aborted" in errors[0]["detail"]["what"]


def test_a_gripper_that_fails_is_retried_and_reported_and_the_payload_stays_held(tmp_path: Path) -> None:
    attempts = 3  # ServiceConfig.release_attempts
    f = run(fly(tmp_path, BASE, "sdp", 1, serve={"gripper_fails": True},
                stop_when=lambda fake, s: s.state == "ready"
                and len([c for _, c in fake.commands if c.command == MAV_CMD_DO_GRIPPER]) >= attempts))
    grips = f.commands(MAV_CMD_DO_GRIPPER)
    assert len({c.confirmation for _, c in grips if c.confirmation == 0}) == 1
    assert len([c for _, c in grips if c.confirmation == 0]) == attempts  # each attempt a new command
    failures = [e for e in f.kinds("error") if e["detail"].get("what") == "release failed"]
    assert len(failures) == attempts and all(e["severity"] == "critical" for e in failures)
    assert f.fake.gripper == "closed" and not released(f)


def test_an_autopilot_of_the_other_flavour_than_the_profile_pins_is_reported_and_never_released_to(
        tmp_path: Path) -> None:
    f = run(fly(tmp_path, BASE, "sdp", 1, flavour="ardupilot", stop_when=lambda fake, s: bool(s.findings)))
    mismatch = [e for e in f.kinds("error") if e["detail"].get("what") == "autopilot flavour mismatch"]
    assert mismatch and mismatch[0]["detail"]["heartbeat"] == "ardupilot"
    assert not f.commands(*RELEASES)


# -- link loss and reboot ------------------------------------------------------------------------------


def test_link_loss_mid_hover_disables_release_and_it_recovers(tmp_path: Path) -> None:
    seen: dict[str, Any] = {}

    async def cut(fake: FakeAutopilot, svc: Service) -> None:
        while svc.state != "ready":
            await asyncio.sleep(0.05)
        fake.cut_link(3.0)
        await asyncio.sleep(2.6)
        seen["gate"] = svc.gate()
        seen["state"] = svc.state

    # seed 4: the pull comes 9.2 s in, after the link is back
    f = run(fly(tmp_path, BASE, "sdp", 4, duration_s=14.0, during=cut,
                stop_when=lambda fake, s: fake.gripper == "open"))
    assert "link down" in seen["gate"] and "ATTITUDE stale" in seen["gate"]
    assert seen["state"] == "waiting_for_autopilot"
    health = [e["detail"]["telemetry"] for e in f.kinds("health")]
    assert health[:3] == ["healthy", "unhealthy", "healthy"]
    assert [e["detail"]["notice"] for e in f.kinds("link") if e["detail"]["notice"] in ("lost", "restored")] \
        == ["lost", "restored"]
    assert released(f) and f.fake.gripper == "open", (f.service.history, f.kinds("ack"), f.kinds("error"))



def _settled_after(tmp_path: Path, speed: Callable[[int], float], seconds: float = 4.0) -> bool:
    """Whether the gate counts the vehicle as hovering at the end of ``seconds`` of 50 Hz
    LOCAL_POSITION_NED at 5 m, level and armed, moving at ``speed(i)`` m/s (north) at sample i."""
    cfg = ServiceConfig(connection="udpin:127.0.0.1:0", airframe=BASE, base=BASE, models=(SDP,),
                        events_dir=tmp_path / f"events-{time.monotonic_ns()}")
    svc = Service(cfg)
    svc.vehicle.heartbeat = Heartbeat(2, 12, 128 | 1, 0, 4)  # a quadrotor on PX4, armed
    svc.vehicle.attitude = Attitude(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    n = int(seconds * 50)
    for i in range(n):
        svc._settle(LocalPositionNed(1000 + 20 * i, 0.0, 0.0, -5.0, speed(i), 0.0, 0.0))
    return svc._hovering_at((1000 + 20 * (n - 1)) * 1000.0)[0]


def test_a_gps_hover_that_wanders_is_hovering_and_a_vehicle_moving_or_knocked_is_not(tmp_path: Path) -> None:
    """The gate's hover: the speed's mean over the profile's settle time under its 0.3 m/s, no
    sample over three times that. A GPS hover's velocity estimate wanders (PX4 SIH's: 0.17 m/s
    median, 0.45 at the 99th percentile, over 0.3 in 22 % of its samples) and is hovering; a
    steady 0.4 m/s drift, or a knock at 1.2 m/s within the window, is not."""
    import math

    def wander(i: int) -> float:  # 0.1-0.45 m/s, over 0.3 m/s a quarter of the time
        return 0.175 + 0.275 * math.sin(i * 0.37) ** 8 if i % 3 else 0.1

    assert _settled_after(tmp_path, wander)
    assert _settled_after(tmp_path, lambda i: 0.05)
    assert not _settled_after(tmp_path, lambda i: 0.4)
    assert not _settled_after(tmp_path, lambda i: 1.2 if i == 105 else 0.05)  # 1.9 s before the end

def test_an_autopilot_reboot_is_survived(tmp_path: Path) -> None:
    async def reboot(fake: FakeAutopilot, svc: Service) -> None:
        while svc.state != "ready":
            await asyncio.sleep(0.05)
        fake.reboot()

    f = run(fly(tmp_path, BASE, "sdp", 4, duration_s=14.0, during=reboot,
                stop_when=lambda fake, s: fake.gripper == "open"))
    assert f.service.path.pipeline.aligner.stats.reboots >= 1
    # the reboot forgot the stream rates: the link asked again
    asks = [e for e in f.kinds("link") if e["detail"]["notice"] == "rate_requested"]
    assert len(asks) >= 6
    assert f.states().count("ready") >= 2
    assert released(f) and f.fake.gripper == "open", f"states {f.service.history}"


# -- MQTT --------------------------------------------------------------------------------------------


def test_events_and_the_retained_state_reach_an_mqtt_subscriber(tmp_path: Path, mosquitto: Any) -> None:
    import aiomqtt

    from companion.mqtt import MqttConfig

    got: list[dict[str, Any]] = []

    async def main() -> tuple[Flight, Any]:
        async def subscribe() -> None:
            async with aiomqtt.Client(mosquitto.host, mosquitto.port) as client:
                await client.subscribe("handover/qdrone-base/#", qos=1)
                async for message in client.messages:
                    got.append({"topic": str(message.topic), "payload": json.loads(bytes(message.payload))})

        sub = asyncio.create_task(subscribe())
        await asyncio.sleep(0.5)
        mqtt = MqttConfig(host=mosquitto.host, port=mosquitto.port, vehicle="qdrone-base")
        try:
            f = await fly(tmp_path, BASE, "sdp", 1, service={"mqtt": mqtt},
                          stop_when=lambda fake, s: fake.gripper == "open")
            await asyncio.sleep(1.0)
        finally:
            sub.cancel()
        # a subscriber that comes later gets the retained state
        async with aiomqtt.Client(mosquitto.host, mosquitto.port) as late:
            await late.subscribe("handover/qdrone-base/state", qos=1)
            async with asyncio.timeout(5):
                async for message in late.messages:
                    return f, json.loads(bytes(message.payload))
        raise AssertionError("no retained state")

    f, retained = asyncio.run(main())
    events = [g["payload"] for g in got if g["topic"] == "handover/qdrone-base/events"]
    kinds = [e["kind"] for e in events]
    assert "detection" in kinds and "released" in kinds
    seqs = [e["seq"] for e in events]
    assert seqs == sorted(seqs)
    logged = {e["seq"] for e in f.events}
    assert set(seqs) <= logged  # what MQTT says was logged first
    assert retained["state"] == "released"
    assert any(g["topic"] == "handover/qdrone-base/health" for g in got)


def test_require_enable_then_enable_and_regrab_over_the_mqtt_command_topic(
        tmp_path: Path, mosquitto: Any) -> None:
    import aiomqtt

    from companion.mqtt import MqttConfig

    async def operator(fake: FakeAutopilot, svc: Service) -> None:
        async with aiomqtt.Client(mosquitto.host, mosquitto.port) as client:
            async def say(word: str) -> None:
                await client.publish("handover/qdrone-base/command", word, qos=1)

            while not svc.findings:  # the first pull: detection disabled, nothing happens
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.5)
            await say("enable")
            while svc.handovers == 0:  # the second pull is released, control given back
                await asyncio.sleep(0.05)
            await say("enable")  # a new payload is in the gripper: grab it, start again

    mqtt = MqttConfig(host=mosquitto.host, port=mosquitto.port, vehicle="qdrone-base", commands=True)
    f = run(fly(tmp_path, BASE, "sdp", 0, duration_s=22.0, during=operator,
                serve={"count": 2}, service={"mqtt": mqtt, "require_enable": True},
                stop_when=lambda fake, s: s.handovers == 1 and s.state == "ready"))
    gates = f.kinds("gate")
    assert gates[0]["detail"]["passed"] is False and "detection disabled" in gates[0]["detail"]["failed"]
    assert gates[1]["detail"]["passed"] is True
    grips = [c.params[1] for _, c in f.commands(MAV_CMD_DO_GRIPPER)]
    assert grips == [0.0, 1.0]  # released once, then grabbed the new payload
    assert f.fake.gripper == "closed"
    assert f.states()[-3:] == ["released", "hover_settling", "ready"]
    commands = [e["detail"]["command"] for e in f.kinds("command") if e["detail"].get("source") == "mqtt"]
    assert commands == ["enable", "enable"]


def test_with_mavlink2_signing_the_pull_is_released_and_an_unsigned_intruder_is_ignored(
        tmp_path: Path) -> None:
    import socket

    from companion.link import Encoder
    from companion.messages import CommandLong, Heartbeat, LocalPositionNed

    key = bytes(range(1, 33))
    intruder: dict[str, int] = {}

    async def intrude(fake: FakeAutopilot, svc: Service) -> None:
        while svc.state != "ready":
            await asyncio.sleep(0.05)
        port = int(svc.config.connection.rsplit(":", 1)[1])
        enc = Encoder(1, 1)  # unsigned, and claiming to be the autopilot
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for i in range(50):  # a fake heartbeat and a fake 2 m drop, as the autopilot
                s.sendto(enc.encode(Heartbeat(2, 12, 0x81, 0, 4)), ("127.0.0.1", port))
                s.sendto(enc.encode(LocalPositionNed(10_000 + i, 0, 0, 1.0, 0, 0, 2.0)), ("127.0.0.1", port))
                s.sendto(enc.encode(CommandLong(1, 191, MAV_CMD_DO_GRIPPER, 0, (1, 0, 0, 0, 0, 0, 0))),
                         ("127.0.0.1", port))
                await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)  # paced reads may leave the last ones in the socket for 100 ms
        intruder["unsigned"] = svc.link.parser.stats.unsigned

    f = run(fly(tmp_path, BASE, "sdp", 1, during=intrude, serve={"signing_key": key},
                service={"signing_key": key}, stop_when=lambda fake, s: fake.gripper == "open"))
    assert intruder["unsigned"] >= 150  # every intruding packet dropped, counted
    assert released(f) and f.fake.gripper == "open"
    assert len(f.commands(MAV_CMD_DO_GRIPPER)) == 1  # the service's own, signed
