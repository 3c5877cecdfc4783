"""The fake autopilot (`companion sim serve`) as a real MAVLink peer over UDP and TCP sockets on
127.0.0.1: heartbeats, stream rates, commands as PX4 and ArduPilot answer them, command
policies, link faults, reboot, the take-off, the CLI, and a real MAVSDK client.

Rates are measured from the messages' own timestamps over a second or two, with generous
tolerances: the tests must pass on a busy two-core machine."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import signal
import socket
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.cli import main as companion_main
from companion.errors import ScenarioError
from companion.frames import inertial_acceleration_ned
from companion.link import Encoder, Parser
from companion.messages import (
    MAV_CMD_DO_GRIPPER,
    MAV_CMD_DO_REPOSITION,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_DO_SET_SERVO,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_CANCELLED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_IN_PROGRESS,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    MAV_STATE_ACTIVE,
    MAV_STATE_STANDBY,
    MSG_ID_ATTITUDE,
    MSG_ID_HEARTBEAT,
    MSG_ID_HIGHRES_IMU,
    MSG_ID_LOCAL_POSITION_NED,
    MSG_ID_POSITION_TARGET_LOCAL_NED,
    MSG_ID_SERVO_OUTPUT_RAW,
    Attitude,
    CommandAck,
    CommandLong,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    Message,
    PositionTargetLocalNed,
    ServoOutputRaw,
    SetPositionTargetLocalNed,
    StatusText,
)
from companion.profile import load_profile
from companion.sim.faults import FaultInjector, Faults
from companion.sim.serve import CommandPolicy, FakeAutopilot, ServeConfig, _kinematic
from companion.transport import Transport, open_transport
from companion.vehicle import custom_mode

ROOT = Path(__file__).resolve().parent.parent
BASE = load_profile(ROOT / "airframes" / "qdrone-base.yaml")  # PX4, quad, gripper
HEXA = load_profile(ROOT / "airframes" / "f550-hexa.yaml")  # ArduPilot, hexa, servo 9
ME = (255, 190)  # the test's system and component


class Peer:
    """The other end of the link (the companion, or a GCS): reads frames, sends messages."""

    def __init__(self, transport: Transport) -> None:
        self.transport = transport
        self.parser = Parser()
        self.encoder = Encoder(*ME)
        self.datagrams = 0
        self.last_datagram = b""

    async def _recv(self, timeout: float) -> list[Message] | None:
        try:
            data = await asyncio.wait_for(self.transport.recv(), timeout)
        except TimeoutError:
            return None
        self.datagrams += 1
        self.last_datagram = data
        return [rx.message for rx in self.parser.feed(data)]

    async def collect(self, seconds: float) -> list[tuple[float, Message]]:
        """Every message that arrives in the next ``seconds``, with its arrival time."""
        out: list[tuple[float, Message]] = []
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            got = await self._recv(left)
            if got is None:
                break
            now = time.monotonic()
            out.extend((now, m) for m in got)
        return out

    async def wait_for(self, what: Callable[[Message], bool], timeout: float = 5.0) -> Message:
        """The first message for which ``what`` holds (AssertionError after ``timeout``)."""
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            for m in await self._recv(left) or []:
                if what(m):
                    return m
        raise AssertionError(f"no such message in {timeout} s")

    async def send(self, message: Message) -> None:
        await self.transport.send(self.encoder.encode(message))

    async def command(self, command: int, *params: float, confirmation: int = 0, target: int = 1) -> None:
        p = (tuple(float(x) for x in params) + (0.0,) * 7)[:7]
        await self.send(CommandLong(target, 1, command, confirmation, p))  # type: ignore[arg-type]

    async def ack(self, command: int, timeout: float = 3.0) -> CommandAck:
        msg = await self.wait_for(lambda m: isinstance(m, CommandAck) and m.command == command, timeout)
        assert isinstance(msg, CommandAck)
        return msg

    async def acks(self, seconds: float) -> list[CommandAck]:
        return [m for _, m in await self.collect(seconds) if isinstance(m, CommandAck)]

    async def heartbeat(self, timeout: float = 3.0) -> Heartbeat:
        msg = await self.wait_for(lambda m: isinstance(m, Heartbeat), timeout)
        assert isinstance(msg, Heartbeat)
        return msg


@contextlib.asynccontextmanager
async def serving(wait: bool = True, connection: str = "udp",
                  **config: Any) -> AsyncIterator[tuple[FakeAutopilot, Peer]]:
    """A fake autopilot sending to a local peer (udpout, as PX4 SITL), or serving TCP (tcpin)."""
    if connection == "udp":
        near = await open_transport("udpin:127.0.0.1:0")
        far = await open_transport(f"udpout:127.0.0.1:{near.local_address[1]}")  # type: ignore[attr-defined]
    else:
        far = await open_transport("tcpin:127.0.0.1:0")
        near = await open_transport(f"tcp:127.0.0.1:{far.local_address[1]}")  # type: ignore[attr-defined]
    config = {"profile": BASE, "scenario": "hover", "duration_s": 15.0, **config}
    fake = FakeAutopilot(ServeConfig(**config), far)
    task = asyncio.create_task(fake.run(), name="fake")
    try:
        if wait:
            await asyncio.wait_for(fake.started.wait(), 15.0)
        yield fake, Peer(near)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await far.close()
        await near.close()


def of(messages: list[tuple[float, Message]], kind: type) -> list[Any]:
    return [m for _, m in messages if isinstance(m, kind)]


def stamp_rate(messages: list[Any]) -> float:
    """Messages per second of autopilot time (their time_boot_ms / time_usec stamps)."""
    stamps = [m.time_usec / 1e6 if hasattr(m, "time_usec") else m.time_boot_ms / 1e3 for m in messages]
    assert len(stamps) >= 3, f"only {len(stamps)} messages"
    return (len(stamps) - 1) / (stamps[-1] - stamps[0])


def run(coro: Any) -> Any:
    return asyncio.run(coro)


# -- heartbeat -----------------------------------------------------------------------------------


@pytest.mark.parametrize(("profile", "flavour", "mav_type", "autopilot", "mode"), [
    (BASE, None, 2, 12, ("px4", "POSCTL")),  # quad, PX4, the profile's first allowed mode
    (HEXA, None, 13, 3, ("ardupilot", "GUIDED")),  # hexa, ArduPilotMega
    (BASE, "ardupilot", 2, 3, ("ardupilot", "LOITER")),  # no allowed ArduPilot mode: LOITER
    (HEXA, "px4", 13, 12, ("px4", "POSCTL")),
])
def test_heartbeat_says_the_frame_the_flavour_and_the_hover_mode(profile: Any, flavour: Any, mav_type: int,
                                                                 autopilot: int, mode: Any) -> None:
    async def main() -> Heartbeat:
        async with serving(wait=False, profile=profile, flavour=flavour) as (_, peer):
            return await peer.heartbeat()

    hb = run(main())
    assert (hb.type, hb.autopilot) == (mav_type, autopilot)
    assert hb.custom_mode == custom_mode(*mode)
    assert hb.base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == MAV_STATE_ACTIVE


# -- stream rates --------------------------------------------------------------------------------


def test_px4_streams_start_at_defaults_then_follow_set_message_interval_capped_at_simulated_rate() -> None:
    async def main() -> None:
        async with serving(profile=BASE) as (fake, peer):  # simulated: ATTITUDE 250 Hz
            got = await peer.collect(1.2)
            assert 7 <= stamp_rate(of(got, Attitude)) <= 13  # PX4 default here: 10 Hz
            assert 3 <= stamp_rate(of(got, HighresImu)) <= 5
            assert fake.intervals[MSG_ID_ATTITUDE] == 100_000

            await peer.command(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID_ATTITUDE, 20_000)  # 50 Hz
            ack = await peer.ack(MAV_CMD_SET_MESSAGE_INTERVAL)
            assert ack.result == MAV_RESULT_ACCEPTED and (ack.target_system, ack.target_component) == ME
            await peer.collect(0.1)
            assert 42 <= stamp_rate(of(await peer.collect(1.2), Attitude)) <= 58
            assert fake.intervals[MSG_ID_ATTITUDE] == 20_000

            await peer.command(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID_ATTITUDE, 1_000)  # 1 kHz: capped
            assert (await peer.ack(MAV_CMD_SET_MESSAGE_INTERVAL)).result == MAV_RESULT_ACCEPTED
            await peer.collect(0.1)
            atts = of(await peer.collect(1.0), Attitude)
            assert 220 <= stamp_rate(atts) <= 260  # never more than the simulation made
            assert len({a.time_boot_ms for a in atts}) >= len(atts) - 3  # no invented samples
            assert fake.intervals[MSG_ID_ATTITUDE] == 4_000

            await peer.command(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID_ATTITUDE, -1)  # off
            await peer.ack(MAV_CMD_SET_MESSAGE_INTERVAL)
            await peer.collect(0.1)
            got = await peer.collect(0.6)
            assert not of(got, Attitude) and of(got, LocalPositionNed)
            assert fake.intervals[MSG_ID_ATTITUDE] == -1

            await peer.command(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID_ATTITUDE, 0)  # the default again
            await peer.ack(MAV_CMD_SET_MESSAGE_INTERVAL)
            assert fake.intervals[MSG_ID_ATTITUDE] == 100_000

            for msg_id in (MSG_ID_HEARTBEAT, 33):  # not a stream PX4 configures / one we do not serve
                await peer.command(MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 100_000)
                assert (await peer.ack(MAV_CMD_SET_MESSAGE_INTERVAL)).result == MAV_RESULT_FAILED

            await peer.command(MAV_CMD_REQUEST_MESSAGE, MSG_ID_LOCAL_POSITION_NED)
            assert (await peer.ack(MAV_CMD_REQUEST_MESSAGE)).result == MAV_RESULT_ACCEPTED

    run(main())


def test_ardupilot_sends_no_highres_imu_until_asked_and_has_no_default_for_it() -> None:
    async def main() -> None:
        async with serving(profile=HEXA) as (fake, peer):  # simulated HIGHRES_IMU: 200 Hz
            got = await peer.collect(0.7)
            assert of(got, Attitude) and not of(got, HighresImu)
            assert fake.intervals[MSG_ID_HIGHRES_IMU] == -1
            await peer.command(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID_HIGHRES_IMU, 0)
            assert (await peer.ack(MAV_CMD_SET_MESSAGE_INTERVAL)).result == MAV_RESULT_FAILED
            await peer.command(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID_HIGHRES_IMU, 10_000)
            assert (await peer.ack(MAV_CMD_SET_MESSAGE_INTERVAL)).result == MAV_RESULT_ACCEPTED
            await peer.collect(0.1)
            assert 80 <= stamp_rate(of(await peer.collect(1.0), HighresImu)) <= 115

    run(main())


# -- modes, hold, reposition ---------------------------------------------------------------------


def test_px4_mode_changes_show_in_the_next_heartbeat_and_offboard_needs_setpoints() -> None:
    async def main() -> None:
        async with serving(profile=BASE) as (fake, peer):
            await peer.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)  # AUTO.LOITER
            assert (await peer.ack(MAV_CMD_DO_SET_MODE)).result == MAV_RESULT_ACCEPTED
            hb = await peer.heartbeat()
            assert hb.custom_mode == custom_mode("px4", "AUTO.LOITER") and fake.mode == "AUTO.LOITER"

            custom = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            await peer.command(MAV_CMD_DO_SET_MODE, custom, 4, 42)  # no such sub mode
            assert (await peer.ack(MAV_CMD_DO_SET_MODE)).result == MAV_RESULT_TEMPORARILY_REJECTED
            await peer.command(MAV_CMD_DO_SET_MODE, custom, 6, 0)  # OFFBOARD, no setpoints
            assert (await peer.ack(MAV_CMD_DO_SET_MODE)).result == MAV_RESULT_TEMPORARILY_REJECTED

            async def stream_setpoints() -> None:  # PX4 OFFBOARD wants a continuous stream
                sp = SetPositionTargetLocalNed(0, 1, 1, 1, 0b1111_1111_1000, 0.5, -0.5, -2.0)
                while True:
                    await peer.send(sp)
                    await asyncio.sleep(0.1)

            streaming = asyncio.create_task(stream_setpoints())
            await asyncio.sleep(0.15)
            await peer.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
            assert (await peer.ack(MAV_CMD_DO_SET_MODE)).result == MAV_RESULT_ACCEPTED
            assert (await peer.heartbeat()).custom_mode == custom_mode("px4", "OFFBOARD")
            target = await peer.wait_for(lambda m: isinstance(m, PositionTargetLocalNed))
            assert isinstance(target, PositionTargetLocalNed)
            assert (target.x, target.y, target.z) == (0.5, -0.5, -2.0)
            streaming.cancel()  # no more setpoints: PX4's offboard-loss failsafe holds
            hb = await peer.wait_for(lambda m: isinstance(m, Heartbeat)
                                     and m.custom_mode == custom_mode("px4", "AUTO.LOITER"), 4.0)
            assert fake.mode == "AUTO.LOITER"

            await peer.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3, 0)  # POSCTL
            await peer.ack(MAV_CMD_DO_SET_MODE)
            await peer.command(MAV_CMD_DO_REPOSITION, -1, 0)  # no "change mode" flag
            assert (await peer.ack(MAV_CMD_DO_REPOSITION)).result == MAV_RESULT_UNSUPPORTED
            await peer.command(MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, math.nan, math.nan, math.nan)
            assert (await peer.ack(MAV_CMD_DO_REPOSITION)).result == MAV_RESULT_ACCEPTED
            assert fake.mode == "AUTO.LOITER"

            await peer.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3, target=7)
            assert (await peer.ack(MAV_CMD_DO_SET_MODE)).result == MAV_RESULT_FAILED  # not for us
            await peer.command(4242)
            assert (await peer.ack(4242)).result == MAV_RESULT_UNSUPPORTED

    run(main())


def test_ardupilot_mode_change_guided_target_gripper_and_servo() -> None:
    async def main() -> None:
        async with serving(profile=HEXA) as (fake, peer):  # starts in GUIDED, servo 9 closed (1100)
            await peer.command(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID_SERVO_OUTPUT_RAW, 20_000)
            await peer.command(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID_POSITION_TARGET_LOCAL_NED, 100_000)
            servo = await peer.wait_for(lambda m: isinstance(m, ServoOutputRaw))
            assert isinstance(servo, ServoOutputRaw) and servo.servo[8] == 1100
            assert all(1000 < pwm < 2000 for pwm in servo.servo[:6])  # the six simulated motors

            await peer.send(SetPositionTargetLocalNed(0, 1, 1, 1, 0b1111_1111_1000, 1.0, 2.0, -3.0))
            target = await peer.wait_for(lambda m: isinstance(m, PositionTargetLocalNed) and m.x == 1.0)
            assert isinstance(target, PositionTargetLocalNed) and (target.y, target.z) == (2.0, -3.0)
            assert fake.position_targets[-1][1].z == -3.0

            await peer.command(MAV_CMD_DO_SET_SERVO, 9, 1900)
            assert (await peer.ack(MAV_CMD_DO_SET_SERVO)).result == MAV_RESULT_ACCEPTED
            servo = await peer.wait_for(lambda m: isinstance(m, ServoOutputRaw) and m.servo[8] == 1900)
            assert fake.servo_pwm[9] == 1900
            await peer.command(MAV_CMD_DO_SET_SERVO, 1, 1500)  # a motor's channel
            assert (await peer.ack(MAV_CMD_DO_SET_SERVO)).result == MAV_RESULT_FAILED

            await peer.command(MAV_CMD_DO_GRIPPER, 1, 0)
            assert (await peer.ack(MAV_CMD_DO_GRIPPER)).result == MAV_RESULT_ACCEPTED  # at once
            assert fake.gripper == "open"
            said = await peer.wait_for(lambda m: isinstance(m, StatusText) and "released" in m.text)
            assert isinstance(said, StatusText) and said.text == "Gripper load released"  # as ArduCopter says

            await peer.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5)  # LOITER
            assert (await peer.ack(MAV_CMD_DO_SET_MODE)).result == MAV_RESULT_ACCEPTED
            assert (await peer.heartbeat()).custom_mode == 5
            target = await peer.wait_for(lambda m: isinstance(m, PositionTargetLocalNed))
            assert isinstance(target, PositionTargetLocalNed) and target.x != 1.0  # the scripted one again
            await peer.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 99)
            assert (await peer.ack(MAV_CMD_DO_SET_MODE)).result == MAV_RESULT_FAILED
            await peer.command(MAV_CMD_DO_SET_MODE, 0, 4)  # no custom-mode flag: denied, as ArduCopter does
            assert (await peer.ack(MAV_CMD_DO_SET_MODE)).result == MAV_RESULT_DENIED

            await peer.command(MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, 47.4, 8.5, 10)  # not GUIDED, no flag
            assert (await peer.ack(MAV_CMD_DO_REPOSITION)).result == MAV_RESULT_DENIED
            await peer.command(MAV_CMD_DO_REPOSITION, -1, 1, 0, 0, 47.4, 8.5, 10)
            assert (await peer.ack(MAV_CMD_DO_REPOSITION)).result == MAV_RESULT_ACCEPTED
            assert fake.mode == "GUIDED"
            await peer.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, target=7)
            assert not [a for a in await peer.acks(0.5) if a.command == MAV_CMD_DO_SET_MODE]  # not for us

    run(main())


def test_px4_gripper_answers_in_progress_then_accepted_and_its_conflicts() -> None:
    async def main() -> None:
        async with serving(profile=BASE, gripper_s=0.3) as (fake, peer):
            t0 = time.monotonic()
            await peer.command(MAV_CMD_DO_GRIPPER, 1, 0)  # release
            first = await peer.ack(MAV_CMD_DO_GRIPPER)
            assert first.result == MAV_RESULT_IN_PROGRESS and first.progress == 255
            assert fake.gripper == "closed"
            final = await peer.ack(MAV_CMD_DO_GRIPPER)
            assert final.result == MAV_RESULT_ACCEPTED and time.monotonic() - t0 >= 0.25
            assert fake.gripper == "open" and (final.target_system, final.target_component) == ME
            await peer.command(MAV_CMD_DO_GRIPPER, 1, 0)  # open already
            assert (await peer.ack(MAV_CMD_DO_GRIPPER)).result == MAV_RESULT_ACCEPTED

            await peer.command(MAV_CMD_DO_GRIPPER, 1, 1)  # grab ...
            assert (await peer.ack(MAV_CMD_DO_GRIPPER)).result == MAV_RESULT_IN_PROGRESS
            await peer.command(MAV_CMD_DO_GRIPPER, 1, 1)  # ... again while it moves
            assert (await peer.ack(MAV_CMD_DO_GRIPPER)).result == MAV_RESULT_TEMPORARILY_REJECTED
            await peer.command(MAV_CMD_DO_GRIPPER, 1, 0)  # ... and the other way
            assert [a.result for a in await peer.acks(0.6)] == [MAV_RESULT_CANCELLED, MAV_RESULT_IN_PROGRESS,
                                                                MAV_RESULT_ACCEPTED]
            assert fake.gripper == "open"
            await peer.command(MAV_CMD_DO_GRIPPER, 1, 7)
            assert (await peer.ack(MAV_CMD_DO_GRIPPER)).result == MAV_RESULT_DENIED
            await peer.command(MAV_CMD_DO_SET_SERVO, 9, 1900)  # PX4 does not do DO_SET_SERVO
            assert (await peer.ack(MAV_CMD_DO_SET_SERVO)).result == MAV_RESULT_UNSUPPORTED

    run(main())


# -- command policies ----------------------------------------------------------------------------


def test_command_policies_deny_ignore_in_progress_for_ever_and_answer_from_the_nth_retry() -> None:
    policies = {MAV_CMD_DO_GRIPPER: CommandPolicy("deny"), MAV_CMD_DO_SET_SERVO: CommandPolicy("ignore"),
                MAV_CMD_DO_SET_MODE: CommandPolicy("in_progress"),
                MAV_CMD_DO_REPOSITION: CommandPolicy(from_retry=2)}

    async def main() -> None:
        async with serving(profile=HEXA, policies=policies) as (fake, peer):
            await peer.command(MAV_CMD_DO_GRIPPER, 1, 0)
            await peer.command(MAV_CMD_DO_SET_SERVO, 9, 1900)
            await peer.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5)
            for again in (0, 1):
                await peer.command(MAV_CMD_DO_REPOSITION, -1, 1, 0, 0, 47.4, 8.5, 10, confirmation=again)
            acks = await peer.acks(2.3)
            by = {cmd: [a.result for a in acks if a.command == cmd] for cmd in policies}
            assert by[MAV_CMD_DO_GRIPPER] == [MAV_RESULT_DENIED] and fake.gripper == "closed"
            assert by[MAV_CMD_DO_SET_SERVO] == [] and fake.servo_pwm[9] == 1100  # still closed
            modes = by[MAV_CMD_DO_SET_MODE]
            assert len(modes) >= 2 and set(modes) == {MAV_RESULT_IN_PROGRESS}
            assert fake.mode == "GUIDED"  # never carried out
            assert by[MAV_CMD_DO_REPOSITION] == []
            await peer.command(MAV_CMD_DO_REPOSITION, -1, 1, 0, 0, 47.4, 8.5, 10, confirmation=2)
            assert (await peer.ack(MAV_CMD_DO_REPOSITION)).result == MAV_RESULT_ACCEPTED
            assert len([c for _, c in fake.commands if c.command == MAV_CMD_DO_REPOSITION]) == 3

    run(main())


def test_a_gripper_that_fails_answers_failed_and_stays_closed() -> None:
    async def main() -> None:
        async with serving(profile=BASE, gripper_fails=True) as (fake, peer):
            await peer.command(MAV_CMD_DO_GRIPPER, 1, 0)
            assert [a.result for a in await peer.acks(0.8)] == [MAV_RESULT_FAILED]
            assert fake.gripper == "closed"

    run(main())


# -- faults, reboot, link cut --------------------------------------------------------------------


def test_link_faults_over_a_real_socket_loss_corruption_duplication_reordering() -> None:
    async def main() -> None:
        async with serving(profile=BASE) as (fake, peer):
            await peer.command(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID_ATTITUDE, 4000)  # 250 Hz: many packets
            await peer.ack(MAV_CMD_SET_MESSAGE_INTERVAL)

            fake.set_faults(Faults(loss=0.3, seed=1))
            await peer.collect(0.1)
            before = fake.fault_stats.as_dict()
            got = await peer.collect(1.5)
            fake.set_faults(Faults())
            after = fake.fault_stats.as_dict()
            offered = after["packets"] - before["packets"]
            assert offered > 250
            lost = after["lost"] - before["lost"]
            assert 0.2 <= lost / offered <= 0.4
            assert 0.55 <= len(got) / offered <= 0.85  # what came through, measured at the receiver

            fake.set_faults(Faults(corrupt=0.2, seed=2))
            corrupt0 = peer.parser.stats.corrupt
            got = await peer.collect(1.0)
            fake.set_faults(Faults())
            assert fake.fault_stats.corrupted > 20
            caught = peer.parser.stats.corrupt - corrupt0
            assert caught >= 0.5 * fake.fault_stats.corrupted  # the CRC check caught them
            assert len(of(got, Attitude)) > 100  # and the rest still decode

            fake.set_faults(Faults(duplicate=0.2, reorder=0.1, seed=3))
            atts = of(await peer.collect(1.0), Attitude)
            fake.set_faults(Faults())
            stamps = [a.time_boot_ms for a in atts]
            assert len(stamps) - len(set(stamps)) >= 10  # duplicates
            assert sum(b < a for a, b in itertools.pairwise(stamps)) >= 3  # out of order
            assert fake.fault_stats.duplicated > 0 and fake.fault_stats.reordered > 0

    run(main())


def test_reboot_restarts_the_clock_the_sequence_numbers_the_rates_and_the_mode() -> None:
    async def main() -> None:
        async with serving(profile=BASE, boot_ms=50_000) as (fake, peer):
            await peer.command(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID_ATTITUDE, 20_000)
            await peer.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)
            await peer.collect(0.5)
            assert fake.time_boot_ms() > 50_000 and fake.mode == "AUTO.LOITER"
            fake.reboot()
            assert fake.time_boot_ms() < 100
            att = await peer.wait_for(lambda m: isinstance(m, Attitude) and m.time_boot_ms < 1000)
            assert isinstance(att, Attitude)
            assert peer.last_datagram[0] == 0xFD and peer.last_datagram[4] < 30  # sequence restarted
            got = await peer.collect(1.2)
            assert 7 <= stamp_rate(of(got, Attitude)) <= 13  # the default, not the 50 Hz asked before
            assert all(hb.custom_mode == custom_mode("px4", "POSCTL") for hb in of(got, Heartbeat))
            assert fake.intervals[MSG_ID_ATTITUDE] == 100_000 and fake.mode == "POSCTL"

    run(main())


def test_cut_link_silences_both_ways_then_the_link_comes_back() -> None:
    async def main() -> None:
        async with serving(profile=BASE) as (fake, peer):
            fake.cut_link(1.0)
            await peer.collect(0.1)  # what was already on its way
            await peer.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)
            assert await peer.collect(0.6) == []
            back = await peer.collect(1.3)
            assert of(back, Attitude) and of(back, Heartbeat)
            assert fake.mode == "POSCTL" and fake.fault_stats.cut_in >= 1 and fake.fault_stats.cut_out > 3

    run(main())


def test_one_stream_stops_while_the_others_go_on() -> None:
    async def main() -> None:
        async with serving(profile=BASE) as (fake, peer):
            fake.stop_stream(MSG_ID_ATTITUDE)
            await peer.collect(0.05)
            got = await peer.collect(1.05)  # a heartbeat comes every second
            assert not of(got, Attitude) and of(got, LocalPositionNed) and of(got, Heartbeat)
            fake.resume_stream(MSG_ID_ATTITUDE)
            assert of(await peer.collect(0.4), Attitude)
            with pytest.raises(ValueError, match="stream"):
                fake.stop_stream(999)

    run(main())


def test_tcpin_serves_a_client_like_ardupilot_sitl() -> None:
    async def main() -> None:
        async with serving(connection="tcp", profile=HEXA) as (_, peer):
            hb = await peer.heartbeat()
            assert hb.autopilot == 3
            await peer.command(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID_ATTITUDE, 20_000)
            assert (await peer.ack(MAV_CMD_SET_MESSAGE_INTERVAL)).result == MAV_RESULT_ACCEPTED
            assert len(of(await peer.collect(0.5), Attitude)) >= 15

    run(main())


# -- the timeline --------------------------------------------------------------------------------


def test_takeoff_then_the_scenario_with_a_consistent_climb_and_a_continuous_clock() -> None:
    async def main() -> None:
        async with serving(wait=False, profile=BASE, scenario="sdp", seed=3, duration_s=8.0, takeoff_s=1.5,
                           ground_s=0.6) as (fake, peer):
            hb = await peer.heartbeat()
            assert not hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == MAV_STATE_STANDBY
            await peer.command(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID_HIGHRES_IMU, 4000)
            await peer.command(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID_LOCAL_POSITION_NED, 20_000)
            got = await peer.collect(3.0)
            assert fake.hovering.is_set() and fake.armed
            script = fake.script
            assert script is not None
            z0 = float(script.result.truth.pos_ned[0, 2])  # the scenario's first true altitude (NED)
            lpn = of(got, LocalPositionNed)
            start_ms = script.start_boot_ms
            ground = [p.z for p in lpn if p.time_boot_ms < start_ms - 1600]
            assert ground and all(abs(z) < 0.02 for z in ground)
            at_start = min(lpn, key=lambda p: abs(p.time_boot_ms - start_ms))
            assert abs(at_start.z - z0) < 0.05
            imu = [m for m in of(got, HighresImu) if start_ms - 1500 <= m.time_usec // 1000 < start_ms]
            z_acc = np.array([m.zacc for m in imu])
            assert z_acc[: len(z_acc) // 4].mean() < -11.0  # accelerating up: more than g
            assert z_acc[-len(z_acc) // 4:].mean() > -8.8  # slowing to the hover
            stamps = [p.time_boot_ms for p in lpn]
            assert stamps == sorted(stamps)  # one clock through ground, climb and scenario
            armed = [hb for hb in of(got, Heartbeat) if hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED]
            assert armed and armed[-1].system_status == MAV_STATE_ACTIVE
            pull = script.interactions[0]
            assert pull.kind == "sdp" and pull.t_s == script.result.interactions[0].t_start
            assert abs(pull.boot_ms - (start_ms + pull.t_s * 1000)) <= 1
            assert abs(pull.monotonic - (script.start_monotonic + pull.t_s)) < 1e-6

    run(main())


def test_a_horizontal_move_tilts_the_attitude_so_the_imu_agrees_with_the_motion() -> None:
    seg = _kinematic(BASE, (0.0, 0.0, -1.0), (2.0, -1.0, -1.5), 0.3, 1.2, 3.0, 1000.0, flying=True, seed=1,
                     phase="transfer")
    att = [m for _, _, _, m in seg.items if isinstance(m, Attitude)]
    imu = [m for _, _, _, m in seg.items if isinstance(m, HighresImu)]
    pos = [m for _, _, _, m in seg.items if isinstance(m, LocalPositionNed)]
    assert abs(pos[-1].x - 2.0) < 0.01 and abs(pos[-1].z + 1.5) < 0.01 and abs(att[-1].yaw - 1.2) < 0.01
    # the IMU (specific force in FRD) rotated by the attitude gives back the move's acceleration
    n = min(len(att), len(imu))
    a = inertial_acceleration_ned([m.xacc for m in imu[:n]], [m.yacc for m in imu[:n]],
                                  [m.zacc for m in imu[:n]], [m.roll for m in att[:n]],
                                  [m.pitch for m in att[:n]], [m.yaw for m in att[:n]])
    t = np.arange(n) / 250.0 / 3.0
    expected_x = 2.0 * (60 * t - 180 * t**2 + 120 * t**3) / 9.0
    assert np.abs(a[:, 0] - expected_x).mean() < 0.2  # noise 0.09-0.4 m/s² per axis
    assert max(abs(m.pitch) for m in att) > 0.02  # it leans into the move


def test_loop_flies_the_scenario_again_with_the_next_seed_on_one_clock() -> None:
    async def main() -> None:
        async with serving(profile=BASE, scenario="hover", duration_s=1.0, loop=True, transfer_s=1.0,
                           speed=4.0) as (fake, peer):
            while len(fake.scripts) < 2:
                await peer.collect(0.1)
            first, second = fake.scripts[:2]
            assert (second.seed, second.number) == (first.seed + 1, 1)
            assert abs(second.start_boot_ms - first.start_boot_ms - 2000) <= 2

    run(main())


# -- configuration and the fault injector --------------------------------------------------------


def test_bad_configuration_names_the_field() -> None:
    with pytest.raises(ScenarioError, match=r"faults\.loss"):
        Faults(loss=1.5)
    with pytest.raises(ScenarioError, match="burst"):
        Faults(burst=0.5)
    with pytest.raises(ScenarioError, match="speed"):
        ServeConfig(profile=BASE, speed=0.0)
    with pytest.raises(ScenarioError, match="mode"):
        ServeConfig(profile=BASE, mode="GUIDED")  # not a PX4 mode
    with pytest.raises(ScenarioError, match="policy answer"):
        CommandPolicy("maybe")  # type: ignore[arg-type]
    with pytest.raises(ScenarioError, match="scenario part"):
        ServeConfig(profile=BASE, scenario="dance")


def test_fault_injector_is_deterministic_and_its_bursts_have_the_asked_length() -> None:
    packets = [bytes([0xFD, i % 256, 0, 0, i % 256]) + bytes(20) for i in range(20_000)]

    def outcome(faults: Faults) -> tuple[list[list[bytes]], FaultInjector]:
        inj = FaultInjector(faults)
        return [[d for _, d in inj.outgoing(p)] for p in packets], inj

    a, inj = outcome(Faults(loss=0.3, burst=5.0, seed=7))
    b, _ = outcome(Faults(loss=0.3, burst=5.0, seed=7))
    assert a == b
    lost = np.array([not out for out in a])
    assert 0.26 <= lost.mean() <= 0.34 and inj.stats.lost == lost.sum()
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], lost.astype(int), [0]]))))[::2]
    assert 4.0 <= runs.mean() <= 6.0

    _, inj = outcome(Faults(duplicate=0.1, reorder=0.1, corrupt=0.1, garbage=0.1, delay_ms=5, seed=1))
    s = inj.stats
    assert s.packets == 20_000 and 1700 < s.duplicated < 2300 and 1500 < s.reordered < 2100
    assert 1700 < s.corrupted < 2300 and s.garbage_bytes > 0 and s.delayed == s.sent

    out, _ = outcome(Faults(corrupt=1.0, seed=2))
    assert all(len(o) == 1 and sum(x != y for x, y in zip(p, o[0], strict=True)) == 1
               for p, o in zip(packets, out, strict=True))  # one byte changed in each
    out, _ = outcome(Faults(reorder=1.0, seed=3))
    assert [d for o in out[:4] for d in o] == [packets[1], packets[0], packets[3], packets[2]]


# -- the CLI -------------------------------------------------------------------------------------


def _listen_udp() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(10.0)
    return sock


def _serve_cmd(port: int, *extra: str) -> list[str]:
    return [sys.executable, "-m", "companion.cli", "sim", "serve", "--airframe",
            str(ROOT / "airframes" / "qdrone-base.yaml"), "--connection", f"udpout:127.0.0.1:{port}", *extra]


def test_cli_serves_a_short_script_answers_a_command_and_exits_0() -> None:
    sock = _listen_udp()
    proc = subprocess.Popen(_serve_cmd(sock.getsockname()[1], "--scenario", "sdp", "--duration", "7",
                                       "--takeoff", "0", "--speed", "5", "--seed", "3"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        _, addr = sock.recvfrom(4096)  # the first heartbeat
        release = CommandLong(1, 1, MAV_CMD_DO_GRIPPER, 0, (1, 0, 0, 0, 0, 0, 0))
        sock.sendto(Encoder(*ME).encode(release), addr)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
        sock.close()
    assert proc.returncode == 0, err
    assert "fake px4 autopilot (qdrone-base" in out
    assert "received DO_GRIPPER" in out and "ack DO_GRIPPER: IN_PROGRESS" in out
    assert "sdp starts" in out and "script done" in out and "Traceback" not in err


def test_cli_stops_cleanly_on_ctrl_c() -> None:
    sock = _listen_udp()
    proc = subprocess.Popen(_serve_cmd(sock.getsockname()[1], "--takeoff", "0", "--scenario", "hover",
                                       "--duration", "8"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        sock.recvfrom(4096)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
        sock.close()
    assert proc.returncode == 0 and "Traceback" not in err, err
    assert "done:" in out


@pytest.mark.parametrize(("words", "needle"), [
    (["--loss", "1.5"], "argument --loss"),
    (["--takeoff", "-1"], "argument --takeoff"),
    (["--deny", "FLY"], "--deny 'FLY'"),
    (["--deny", "211", "--ignore", "211"], "--ignore 211"),
    (["--from-retry", "211"], "--from-retry '211'"),
    (["--connection", "udp-out:1.2.3.4:5"], "connection 'udp-out"),
    (["--scenario", "dance"], "scenario part 'dance'"),
])
def test_cli_bad_options_say_which(words: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["sim", "serve", "--airframe", str(ROOT / "airframes" / "qdrone-base.yaml"), *words]
    try:
        rc = companion_main(argv)
    except SystemExit as exc:  # argparse
        rc = int(exc.code or 0)
    assert rc != 0
    assert needle in capsys.readouterr().err


# -- a real MAVSDK client ------------------------------------------------------------------------


def test_a_mavsdk_client_connects_and_receives_the_telemetry() -> None:
    try:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    except (ImportError, OSError) as exc:  # the wheel bundles the C library; it may not load here
        pytest.skip(f"mavsdk cannot run here: {exc}")

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]

    async def first(gen: Any) -> Any:
        try:
            return await asyncio.wait_for(gen.__anext__(), 15.0)
        finally:
            await gen.aclose()

    async def main() -> None:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            far = await open_transport(f"udpout:127.0.0.1:{port}")
            fake = FakeAutopilot(ServeConfig(profile=BASE, scenario="hover", duration_s=30.0), far)
            task = asyncio.create_task(fake.run())
            try:
                system = await mavsdk.first_autopilot(timeout_s=15.0)
                assert system is not None and await system.is_connected()
                telemetry = TelemetryAsync(system)
                euler = await first(telemetry.subscribe_attitude_euler())
                pv = await first(telemetry.subscribe_position_velocity_ned())
                mode = await first(telemetry.subscribe_flight_mode())
                script = fake.script
                assert script is not None
                truth = script.result.truth
                assert abs(pv.position.down_m - truth.pos_ned[0, 2]) < 0.3
                yaw = math.degrees(float(np.median(truth.euler[:, 2])))
                assert abs((euler.yaw_deg - yaw + 180.0) % 360.0 - 180.0) < 10.0
                assert mode.name == "POSCTL"
                assert fake.commands  # it asked for stream rates, as clients do
            finally:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
                await far.close()

    asyncio.run(main())
