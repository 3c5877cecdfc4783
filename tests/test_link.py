"""The live link: binding, identity, the command protocol and stream requests, against a scripted
autopilot speaking real MAVLink bytes (in memory, and over real UDP sockets)."""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import socket
from collections.abc import Awaitable, Callable
from pathlib import Path

import pytest

from companion.errors import LinkError
from companion.link import (
    RECOVER_FACTOR,
    CommandResult,
    Encoder,
    Link,
    LinkConfig,
    Parser,
    StreamRequest,
    load_signing_key,
)
from companion.messages import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_INVALID,
    MAV_CMD_DO_GRIPPER,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_IN_PROGRESS,
    MAV_TYPE_GCS,
    MAV_TYPE_ONBOARD_CONTROLLER,
    Attitude,
    CommandAck,
    CommandLong,
    Heartbeat,
    Message,
    Received,
)
from companion.transport import UDP_RECEIVE_BUFFER, Transport, open_transport, pipe

HB = Heartbeat(13, MAV_AUTOPILOT_ARDUPILOTMEGA, 0x89, 5, 4)
FAST = dict(command_timeout_s=0.15, command_retries=2, in_progress_timeout_s=0.8, stream_check_s=0.2,
            stream_grace_s=0.5, stream_missing_s=0.6, lost_after_s=0.5, heartbeat_s=0.2)

Handler = Callable[[Received], Awaitable[None]]


class Peer:
    """A scripted autopilot on the other end of a transport: records what it receives."""

    def __init__(self, transport: Transport, system_id: int = 1, component_id: int = 1) -> None:
        self.t = transport
        self.enc = Encoder(system_id, component_id)
        self.parser = Parser()
        self.received: list[Received] = []
        self.on_command: Callable[[CommandLong, Received], list[CommandAck]] = \
            lambda c, rx: [CommandAck(c.command, MAV_RESULT_ACCEPTED, 0, 0, rx.system_id, rx.component_id)]

    async def send(self, *messages: object, encoder: Encoder | None = None) -> None:
        for m in messages:
            await self.t.send((encoder or self.enc).encode(m))  # type: ignore[arg-type]

    async def serve(self) -> None:
        while True:
            data = await self.t.recv()
            for rx in self.parser.feed(data):
                self.received.append(rx)
                if isinstance(rx.message, CommandLong):
                    for ack in self.on_command(rx.message, rx):
                        await self.send(ack)

    def commands(self, command: int | None = None) -> list[CommandLong]:
        return [r.message for r in self.received if isinstance(r.message, CommandLong)
                and (command is None or r.message.command == command)]


async def _with_link(body: Callable[[Link, Peer], Awaitable[None]], **config: object) -> None:
    a, b = pipe()
    peer = Peer(b)
    cfg = LinkConfig("pipe", **{**FAST, **config})  # type: ignore[arg-type]
    async with Link(cfg, a) as link:
        task = asyncio.create_task(peer.serve())
        try:
            await body(link, peer)
        finally:
            task.cancel()


async def _until(cond: Callable[[], bool], timeout: float = 5.0) -> None:
    async with asyncio.timeout(timeout):
        while not cond():
            await asyncio.sleep(0.01)


def test_binds_to_the_first_autopilot_heartbeat_and_ignores_other_senders() -> None:
    async def body(link: Link, peer: Peer) -> None:
        gcs = Encoder(255, 190)
        await peer.send(Heartbeat(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, 4), encoder=gcs)
        await peer.send(Attitude(1, 0, 0, 0, 0, 0, 0))  # telemetry before any heartbeat: not bound yet
        await peer.send(HB, Attitude(2, 0.5, 0, 0, 0, 0, 0))
        await peer.send(Attitude(3, 0.2, 0, 0, 0, 0, 0), encoder=Encoder(7, 1))  # another vehicle
        await peer.send(Attitude(4, 0.3, 0, 0, 0, 0, 0), encoder=gcs)  # spoofed telemetry from the GCS
        await _until(lambda: link.ignored >= 2 and link.unbound >= 2)
        got = [rx.message for _, rx in link.pending_messages()]
        assert got == [HB, Attitude(2, 0.5, 0, 0, 0, 0, 0)]
        assert link.target == (1, 1)
        assert link.heartbeat == HB and link.connected

    asyncio.run(_with_link(body))


def test_a_configured_system_id_is_the_only_one_bound() -> None:
    async def body(link: Link, peer: Peer) -> None:
        await peer.send(HB)  # system 1: not the configured one
        await peer.send(HB, Attitude(9, 0, 0, 0, 0, 0, 0), encoder=Encoder(42, 1))
        await _until(lambda: link.connected)
        assert link.target == (42, 1)
        assert [rx.system_id for _, rx in link.pending_messages()] == [42, 42]

    asyncio.run(_with_link(body, target_system=42))


def test_sends_heartbeats_as_an_onboard_controller_component_191() -> None:
    async def body(link: Link, peer: Peer) -> None:
        await _until(lambda: sum(isinstance(r.message, Heartbeat) for r in peer.received) >= 3)
        hb = next(r for r in peer.received if isinstance(r.message, Heartbeat))
        assert (hb.system_id, hb.component_id) == (5, 191)
        assert isinstance(hb.message, Heartbeat)
        assert (hb.message.type, hb.message.autopilot) == (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID)

    asyncio.run(_with_link(body, system_id=5))


def test_command_accepted_on_the_first_attempt() -> None:
    async def body(link: Link, peer: Peer) -> None:
        await peer.send(HB)
        await _until(lambda: link.connected)
        out = await link.command(MAV_CMD_DO_GRIPPER, (1, 0))
        assert out.result is CommandResult.ACCEPTED and out.attempts == 1
        cmd = peer.commands(MAV_CMD_DO_GRIPPER)[0]
        assert (cmd.target_system, cmd.target_component, cmd.confirmation) == (1, 1, 0)
        assert cmd.params[:2] == (1.0, 0.0)

    asyncio.run(_with_link(body))


def test_command_without_ack_is_resent_with_confirmation_incremented_then_times_out() -> None:
    async def body(link: Link, peer: Peer) -> None:
        peer.on_command = lambda c, rx: []
        await peer.send(HB)
        await _until(lambda: link.connected)
        out = await link.command(MAV_CMD_DO_GRIPPER, (1, 0))
        assert out.result is CommandResult.TIMED_OUT and out.attempts == 3
        assert [c.confirmation for c in peer.commands(MAV_CMD_DO_GRIPPER)] == [0, 1, 2]

    asyncio.run(_with_link(body))


def test_command_acked_only_on_a_retry_succeeds() -> None:
    async def body(link: Link, peer: Peer) -> None:
        peer.on_command = lambda c, rx: [CommandAck(c.command, MAV_RESULT_ACCEPTED, 0, 0, 1, 191)] \
            if c.confirmation >= 1 else []
        await peer.send(HB)
        await _until(lambda: link.connected)
        out = await link.command(MAV_CMD_DO_GRIPPER, (1, 0))
        assert out.result is CommandResult.ACCEPTED and out.attempts == 2

    asyncio.run(_with_link(body))


def test_in_progress_stops_resending_and_waits_for_the_final_ack() -> None:
    async def body(link: Link, peer: Peer) -> None:
        async def later(c: CommandLong) -> None:
            await asyncio.sleep(0.4)  # longer than one attempt's timeout
            await peer.send(CommandAck(c.command, MAV_RESULT_ACCEPTED, 100, 0, 1, 191))

        def answer(c: CommandLong, rx: Received) -> list[CommandAck]:
            asyncio.get_running_loop().create_task(later(c))
            return [CommandAck(c.command, MAV_RESULT_IN_PROGRESS, 10, 0, 1, 191)]

        peer.on_command = answer
        await peer.send(HB)
        await _until(lambda: link.connected)
        out = await link.command(MAV_CMD_DO_GRIPPER, (1, 0))
        assert out.result is CommandResult.ACCEPTED and out.attempts == 1
        assert len(peer.commands(MAV_CMD_DO_GRIPPER)) == 1

    asyncio.run(_with_link(body))


def test_in_progress_forever_ends_as_in_progress_after_the_limit() -> None:
    async def body(link: Link, peer: Peer) -> None:
        peer.on_command = lambda c, rx: [CommandAck(c.command, MAV_RESULT_IN_PROGRESS, 50, 0, 1, 191)]
        await peer.send(HB)
        await _until(lambda: link.connected)
        out = await link.command(MAV_CMD_DO_GRIPPER, (1, 0))
        assert out.result is CommandResult.IN_PROGRESS and out.progress == 50
        assert 0.7 < out.elapsed_s < 2.0

    asyncio.run(_with_link(body))


def test_denied_and_acks_for_someone_else_are_told_apart() -> None:
    async def body(link: Link, peer: Peer) -> None:
        # an ACK addressed to another component first (a GCS's command), then ours
        peer.on_command = lambda c, rx: [CommandAck(c.command, MAV_RESULT_ACCEPTED, 0, 0, 255, 190),
                                         CommandAck(c.command, MAV_RESULT_DENIED, 0, 0, 1, 191)]
        await peer.send(HB)
        await _until(lambda: link.connected)
        out = await link.command(MAV_CMD_DO_GRIPPER, (1, 0))
        assert out.result is CommandResult.DENIED

    asyncio.run(_with_link(body))


def test_a_command_before_any_autopilot_is_not_sent() -> None:
    async def body(link: Link, peer: Peer) -> None:
        out = await link.command(MAV_CMD_DO_GRIPPER, (1, 0))
        assert out.result is CommandResult.NOT_BOUND
        assert peer.commands() == []

    asyncio.run(_with_link(body))


def test_streams_are_requested_at_their_rates_and_asked_again_when_they_fall_away() -> None:
    streams = (StreamRequest(30, "ATTITUDE", 50.0), StreamRequest(105, "HIGHRES_IMU", 200.0))

    async def body(link: Link, peer: Peer) -> None:
        await peer.send(HB)
        await _until(lambda: len(peer.commands(MAV_CMD_SET_MESSAGE_INTERVAL)) >= 2)
        asks = {int(c.params[0]): c.params[1] for c in peer.commands(MAV_CMD_SET_MESSAGE_INTERVAL)}
        assert asks == {30: pytest.approx(20000.0), 105: pytest.approx(5000.0)}

        loop = asyncio.get_running_loop()

        async def attitude_at(hz: float, seconds: float) -> None:
            for i in range(int(hz * seconds)):  # stamped with the time sent, as an autopilot does
                await peer.send(HB if i % 20 == 0 else Attitude(int(loop.time() * 1000), 0, 0, 0, 0, 0, 0))
                await asyncio.sleep(1 / hz)

        await attitude_at(50, 1.0)
        n = len(peer.commands(MAV_CMD_SET_MESSAGE_INTERVAL))
        # the rate falls to 5 Hz (a GCS reset it): the link asks again for ATTITUDE
        await attitude_at(5, 1.6)
        again = [int(c.params[0]) for c in peer.commands(MAV_CMD_SET_MESSAGE_INTERVAL)[n:]]
        assert 30 in again
        kinds = [n.kind for n in _drain(link)]
        assert "stream_missing" in kinds  # HIGHRES_IMU never came

    asyncio.run(_with_link(body, streams=streams))


def _drain(link: Link) -> list:  # type: ignore[type-arg]
    out = []
    while not link.notices.empty():
        out.append(link.notices.get_nowait())
    return out


def test_link_lost_and_restored_are_noticed() -> None:
    async def body(link: Link, peer: Peer) -> None:
        await peer.send(HB)
        await _until(lambda: link.connected)
        await _until(lambda: not link.connected, timeout=3.0)  # silent for more than lost_after_s
        await peer.send(HB)
        await _until(lambda: link.connected)
        kinds = [n.kind for n in _drain(link)]
        assert kinds[:3] == ["bound", "lost", "restored"]

    asyncio.run(_with_link(body))


def test_over_real_udp_sockets() -> None:
    async def main() -> None:
        listen = await open_transport("udpin:127.0.0.1:0")
        port = listen.local_address[1]  # type: ignore[attr-defined]
        autopilot = await open_transport(f"udpout:127.0.0.1:{port}")
        peer = Peer(autopilot)
        task = asyncio.create_task(peer.serve())
        cfg = LinkConfig(f"udpin:127.0.0.1:{port}", **FAST)  # type: ignore[arg-type]
        try:
            async with Link(cfg, listen) as link:
                await peer.send(HB)
                await _until(lambda: link.connected)
                out = await link.command(MAV_CMD_DO_GRIPPER, (1, 0))
                assert out.ok
                await _until(lambda: any(isinstance(r.message, Heartbeat) for r in peer.received))
        finally:
            task.cancel()
            await autopilot.close()
            await listen.close()

    asyncio.run(main())


def _rmem_max() -> int | None:
    try:
        return int(Path("/proc/sys/net/core/rmem_max").read_text())
    except (OSError, ValueError):
        return None


def test_a_burst_sent_while_the_process_is_held_up_is_not_dropped_by_the_kernel() -> None:
    """Half a second of telemetry (500 datagrams) arrives while the event loop is held up (a
    start-up, a garbage collection, a busy core): the socket's receive buffer keeps all of it,
    where Linux's default (208 KiB) keeps about a fifth of that."""
    rmem_max = _rmem_max()
    if rmem_max is None or rmem_max < UDP_RECEIVE_BUFFER:
        pytest.skip(f"net.core.rmem_max is {rmem_max}: the kernel caps the buffer asked for")

    async def main() -> None:
        listen = await open_transport("udpin:127.0.0.1:0")
        port = listen.local_address[1]  # type: ignore[attr-defined]
        assert listen.receive_buffer >= UDP_RECEIVE_BUFFER  # type: ignore[attr-defined]
        frame = Encoder(1, 1).encode(Attitude(1, 0, 0, 0, 0, 0, 0))
        n = 500
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                for _ in range(n):  # the loop does not run meanwhile: nothing is read
                    s.sendto(frame, ("127.0.0.1", port))
            got = 0
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(5):
                    while got < n:
                        assert await listen.recv() == frame
                        got += 1
            assert got == n, f"{got} of {n} datagrams read: the kernel dropped the others"
        finally:
            await listen.close()

    asyncio.run(main())


class _Clock:
    """An autopilot's boot clock for a scripted peer: stamps advance by ``1 / hz`` of its own
    time per message, whatever the wall clock does."""

    def __init__(self) -> None:
        self.ms = 1000.0

    async def attitude_at(self, peer: Peer, hz: float, seconds: float, *,
                          wall_hz: float | None = None) -> None:
        """``hz`` messages per second of the autopilot's time, sent at ``wall_hz`` per wall
        second (default ``hz``: an autopilot keeping time with the wall)."""
        for i in range(int((wall_hz or hz) * seconds)):
            self.ms += 1000.0 / hz
            if i % 20 == 0:
                await peer.send(HB)
            await peer.send(Attitude(int(self.ms), 0, 0, 0, 0, 0, 0))
            await asyncio.sleep(1 / (wall_hz or hz))


def test_a_stream_under_half_its_rate_is_slow_until_it_comes_at_its_rate() -> None:
    streams = (StreamRequest(30, "ATTITUDE", 100.0),
               StreamRequest(36, "SERVO_OUTPUT_RAW", 50.0, required=False))

    async def body(link: Link, peer: Peer) -> None:
        await peer.send(HB)
        await _until(lambda: link.connected)
        clock = _Clock()
        await clock.attitude_at(peer, 20, 2.5)  # a fifth of the rate asked for
        assert [h.request.name for h in link.slow_streams()] == ["ATTITUDE"]  # the optional one is not
        assert link.rate_hz(30) == pytest.approx(20, abs=2)
        await clock.attitude_at(peer, 100, 2.5)
        assert link.slow_streams() == []

    asyncio.run(_with_link(body, streams=streams))


def test_rates_are_measured_on_the_autopilots_clock_not_the_wall_clock() -> None:
    """A lockstep SITL on a busy machine runs its simulation at half the wall clock: it sends
    250 Hz of its own time, 125 messages a wall second. That is the rate it was asked for, and
    the stream is not slow; a stream really sent at 80 Hz of its own time is measured so."""
    streams = (StreamRequest(30, "ATTITUDE", 250.0),)

    async def body(link: Link, peer: Peer) -> None:
        await peer.send(HB)
        await _until(lambda: link.connected)
        clock = _Clock()
        await clock.attitude_at(peer, 250, 2.5, wall_hz=125)
        assert link.rate_hz(30) == pytest.approx(250, rel=0.05)
        assert link.slow_streams() == []
        await clock.attitude_at(peer, 80, 2.5)  # 80 Hz on both clocks: under 40 % of the 250 asked
        assert link.rate_hz(30) == pytest.approx(80, rel=0.05)
        assert [h.request.name for h in link.slow_streams()] == ["ATTITUDE"]

    asyncio.run(_with_link(body, streams=streams))


def test_a_stream_without_a_floor_of_its_own_is_not_slow_just_over_half_its_ask() -> None:
    """No ``min_hz``: slow under :data:`SLOW_FRACTION` of the ask, and not slow again as soon as
    it is over it; a stream sent at about half the ask is not slow (an autopilot that caps a
    stream there is not asked again for ever)."""
    streams = (StreamRequest(30, "ATTITUDE", 100.0),)

    async def body(link: Link, peer: Peer) -> None:
        await peer.send(HB)
        await _until(lambda: link.connected)
        clock = _Clock()
        await clock.attitude_at(peer, 20, 2.5)
        assert link.slow_streams() != []
        await clock.attitude_at(peer, 48, 2.5)  # half the ask, as a busy machine measures it
        assert link.slow_streams() == []

    asyncio.run(_with_link(body, streams=streams))


def test_a_rate_wavering_about_its_floor_stays_slow_until_it_is_clearly_back() -> None:
    """The floor is what the consumer needs (``min_hz``), with hysteresis: once under it, the
    stream is slow until it is measured at :data:`RECOVER_FACTOR` of it; once back, a dip to just
    above the floor is not slow."""
    floor = 50.0
    streams = (StreamRequest(30, "ATTITUDE", 250.0, min_hz=floor),)
    assert streams[0].floor_hz == floor and streams[0].recover_hz == pytest.approx(RECOVER_FACTOR * floor)

    async def body(link: Link, peer: Peer) -> None:
        await peer.send(HB)
        await _until(lambda: link.connected)
        clock = _Clock()
        await clock.attitude_at(peer, 120, 2.5)  # far under the 250 asked, far over the floor
        assert link.slow_streams() == []
        await clock.attitude_at(peer, 40, 2.5)
        assert link.slow_streams() != []
        await clock.attitude_at(peer, 52, 2.5)  # over the floor, under its recovery
        assert link.slow_streams() != []
        await clock.attitude_at(peer, 70, 2.5)
        assert link.slow_streams() == []
        await clock.attitude_at(peer, 52, 2.5)  # the same 52 Hz, from above: not slow
        assert link.slow_streams() == []

    asyncio.run(_with_link(body, streams=streams))


def test_a_listener_gets_each_udp_wake_up_at_once_and_its_error_stops_the_link() -> None:
    """Over UDP a listener is called in the socket's read callback with every waiting datagram's
    messages, in order, none through the queue; an exception it raises is not lost in the event
    loop's log: ``join`` raises it (the service then stops, and systemd restarts it)."""
    async def main() -> None:
        listen = await open_transport("udpin:127.0.0.1:0")
        port = listen.local_address[1]  # type: ignore[attr-defined]
        autopilot = await open_transport(f"udpout:127.0.0.1:{port}")
        peer = Peer(autopilot)
        got: list[list[Message]] = []

        def listener(batch: list[tuple[float, Received]]) -> None:
            got.append([rx.message for _, rx in batch])
            if any(isinstance(m, Attitude) and m.time_boot_ms == 99 for m in got[-1]):
                raise RuntimeError("listener failed on purpose")

        cfg = LinkConfig(f"udpin:127.0.0.1:{port}", **FAST)  # type: ignore[arg-type]
        try:
            async with Link(cfg, listen) as link:
                link.listen(listener)
                await peer.send(HB)
                await _until(lambda: link.connected)
                for t in range(1, 6):
                    await peer.send(Attitude(t, 0.1, 0, 0, 0, 0, 0))
                await _until(lambda: sum(len(b) for b in got) >= 6)
                flat = [m for b in got for m in b]
                assert flat[0] == HB and [m.time_boot_ms for m in flat[1:]] == [1, 2, 3, 4, 5]  # type: ignore[union-attr]
                assert link.pending_messages() == [] and link.queued == 0
                await peer.send(Attitude(99, 0.1, 0, 0, 0, 0, 0))
                with pytest.raises(RuntimeError, match="on purpose"):
                    await asyncio.wait_for(link.join(), 5.0)
        finally:
            await autopilot.close()
            await listen.close()

    asyncio.run(main())


def test_a_tcp_link_reconnects_after_the_server_goes_away() -> None:
    async def main() -> None:
        server = await open_transport("tcpin:127.0.0.1:0")
        port = server.local_address[1]  # type: ignore[attr-defined]
        cfg = LinkConfig(f"tcp:127.0.0.1:{port}", **FAST)  # type: ignore[arg-type]
        async with Link(cfg) as link:
            peer = Peer(server)
            task = asyncio.create_task(peer.serve())
            await _until(lambda: any(isinstance(r.message, Heartbeat) for r in peer.received))
            await peer.send(HB)
            await _until(lambda: link.connected)
            task.cancel()
            await server.close()  # the autopilot goes away
            await _until(lambda: any(n.kind == "transport_closed" for n in _drain(link)))
            server = await open_transport(f"tcpin:127.0.0.1:{port}")  # and comes back
            peer = Peer(server)
            task = asyncio.create_task(peer.serve())
            await _until(lambda: any(isinstance(r.message, Heartbeat) for r in peer.received), timeout=15)
            task.cancel()
        await server.close()

    asyncio.run(main())


KEY = bytes(range(32))


def test_signing_signs_what_we_send_and_rejects_unsigned_and_wrongly_signed_packets() -> None:
    async def body(link: Link, peer: Peer) -> None:
        peer.parser = Parser(signing_key=KEY)  # the autopilot checks our signatures
        unsigned, wrong = Encoder(1, 1), Encoder(1, 1, signing_key=bytes(32))
        signed = Encoder(1, 1, signing_key=KEY)
        await peer.send(HB, Attitude(1, 0, 0, 0, 0, 0, 0), encoder=unsigned)
        await peer.send(HB, Attitude(2, 0, 0, 0, 0, 0, 0), encoder=wrong)
        await _until(lambda: link.parser.stats.unsigned >= 4)
        assert not link.connected and link.pending_messages() == []
        await peer.send(HB, Attitude(3, 0.5, 0, 0, 0, 0, 0), encoder=signed)
        await _until(lambda: link.connected)
        assert [rx.message for _, rx in link.pending_messages()] == [HB, Attitude(3, 0.5, 0, 0, 0, 0, 0)]
        # our heartbeats pass the autopilot's signature check
        await _until(lambda: any(isinstance(r.message, Heartbeat) for r in peer.received))
        # a replayed signed frame (same timestamp) is rejected too
        frame = signed.encode(Attitude(4, 0, 0, 0, 0, 0, 0))
        await peer.t.send(frame)
        await peer.t.send(frame)
        await _until(lambda: link.parser.stats.unsigned >= 5)
        assert [rx.message.time_boot_ms for _, rx in link.pending_messages()] == [4]  # type: ignore[union-attr]

    asyncio.run(_with_link(body, signing_key=KEY))


def test_signing_key_files(tmp_path: Path) -> None:
    hexfile = tmp_path / "hex.key"
    hexfile.write_text(KEY.hex() + "\n")
    assert load_signing_key(str(hexfile)) == KEY
    phrase = tmp_path / "phrase.key"
    phrase.write_text("correct horse battery staple\n")
    assert load_signing_key(str(phrase)) == hashlib.sha256(b"correct horse battery staple").digest()
    with pytest.raises(LinkError, match="empty"):
        (tmp_path / "empty.key").write_text("  \n")
        load_signing_key(str(tmp_path / "empty.key"))
    with pytest.raises(LinkError, match=r"missing\.key"):
        load_signing_key(str(tmp_path / "missing.key"))


def test_a_forged_frame_with_a_future_timestamp_does_not_lock_the_autopilot_out() -> None:
    parser = Parser(signing_key=KEY)
    forger = Encoder(1, 1, signing_key=bytes(32))
    forger._mav.signing.timestamp += 10**12  # far in the future
    assert parser.feed(forger.encode(HB)) == []
    real = Encoder(1, 1, signing_key=KEY)
    assert [rx.message for rx in parser.feed(real.encode(HB))] == [HB]


def test_over_a_serial_port() -> None:
    import os
    import tty

    async def main() -> None:
        master, slave = os.openpty()  # a pty stands in for the flight controller's TELEM port
        tty.setraw(master)
        enc, parser = Encoder(1, 1), Parser()
        cfg = LinkConfig(f"serial:{os.ttyname(slave)}:921600", **FAST)  # type: ignore[arg-type]
        loop = asyncio.get_running_loop()
        got: list[Received] = []

        def readable() -> None:
            for rx in parser.feed(os.read(master, 4096)):
                got.append(rx)
                if isinstance(rx.message, CommandLong):
                    os.write(master, enc.encode(CommandAck(rx.message.command, MAV_RESULT_ACCEPTED, 0, 0,
                                                           rx.system_id, rx.component_id)))

        loop.add_reader(master, readable)
        try:
            async with Link(cfg) as link:
                os.write(master, enc.encode(HB))
                await _until(lambda: link.connected)
                assert (await link.command(MAV_CMD_DO_GRIPPER, (1, 0))).ok
                await _until(lambda: any(isinstance(r.message, Heartbeat) for r in got))
        finally:
            loop.remove_reader(master)
            os.close(master)
            os.close(slave)

    asyncio.run(main())


def test_udpin_answers_the_bound_autopilot_not_whoever_sent_last() -> None:
    async def main() -> None:
        listen = await open_transport("udpin:127.0.0.1:0")
        port = listen.local_address[1]  # type: ignore[attr-defined]
        autopilot = await open_transport(f"udpout:127.0.0.1:{port}")
        intruder = await open_transport(f"udpout:127.0.0.1:{port}")
        peer, other = Peer(autopilot), Peer(intruder, system_id=9)
        tasks = [asyncio.create_task(peer.serve()), asyncio.create_task(other.serve())]
        cfg = LinkConfig(f"udpin:127.0.0.1:{port}", **FAST)  # type: ignore[arg-type]
        try:
            async with Link(cfg, listen) as link:
                await peer.send(HB)
                await _until(lambda: link.connected)
                for _ in range(5):  # another vehicle talks on the same port
                    await other.send(HB, Attitude(1, 0, 0, 0, 0, 0, 0))
                    await asyncio.sleep(0.05)
                n = len(peer.received)
                out = await link.command(MAV_CMD_DO_GRIPPER, (1, 0))
                assert out.ok  # the command went to the autopilot, and its ACK came back
                await asyncio.sleep(0.5)
                assert len(peer.received) > n
                assert not any(isinstance(r.message, CommandLong) for r in other.received)
                assert link.ignored >= 10
        finally:
            for t in tasks:
                t.cancel()
            await autopilot.close()
            await intruder.close()
            await listen.close()

    asyncio.run(main())


def test_datagrams_the_kernel_dropped_here_are_named_in_the_degraded_notice(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A burst while the service is held up, into a small receive buffer: the link is degraded
    (the sequence numbers show frames lost), and the notice says how many of them this
    machine's kernel dropped (the service read too slowly, not the radio's fault)."""
    if not Path("/proc/net/udp").exists():
        pytest.skip("no /proc/net/udp: the kernel's drops are not known here")
    monkeypatch.setattr("companion.transport.UDP_RECEIVE_BUFFER", 4096)

    async def main() -> None:
        listen = await open_transport("udpin:127.0.0.1:0")
        port = listen.local_address[1]  # type: ignore[attr-defined]
        enc = Encoder(1, 1)
        cfg = LinkConfig(f"udpin:127.0.0.1:{port}", **{**FAST, "quality_window_s": 1.0})  # type: ignore[arg-type]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            async with Link(cfg, listen) as link:
                s.sendto(enc.encode(HB), ("127.0.0.1", port))
                await _until(lambda: link.connected)
                before = listen.kernel_drops()  # type: ignore[attr-defined]
                assert before == 0
                for i in range(1000):  # the loop does not run meanwhile: nothing is read
                    s.sendto(enc.encode(Attitude(i, 0, 0, 0, 0, 0, 0)), ("127.0.0.1", port))
                dropped = listen.kernel_drops()  # type: ignore[attr-defined]
                assert dropped > 500, f"the kernel dropped only {dropped} of 1000 into 4 KiB"
                for i in range(40):  # then a clean stream, so the loss is judged
                    s.sendto(enc.encode(Attitude(1000 + i, 0, 0, 0, 0, 0, 0)), ("127.0.0.1", port))
                    await asyncio.sleep(0.01)
                await _until(lambda: link.degraded, timeout=3.0)
                notice = next(n for n in _drain(link) if n.kind == "degraded")
                # the burst's drops, and any of the clean stream's while the buffer was still full
                assert dropped <= notice.detail["kernel_dropped"] <= dropped + 40
                assert notice.detail["lost_pct"] > 40

        await listen.close()

    asyncio.run(main())


def test_a_transport_without_a_kernel_drop_count_leaves_it_out_of_the_notice() -> None:
    async def body(link: Link, peer: Peer) -> None:
        await peer.send(HB)
        await _until(lambda: link.connected)
        enc = peer.enc
        for i in range(60):
            if i % 3:  # a third lost, by sequence number
                await peer.send(Attitude(i, 0, 0, 0, 0, 0, 0))
            else:
                enc.encode(Attitude(i, 0, 0, 0, 0, 0, 0))
            await asyncio.sleep(0.01)
        await _until(lambda: link.degraded, timeout=3.0)
        notice = next(n for n in _drain(link) if n.kind == "degraded")
        assert "kernel_dropped" not in notice.detail and notice.detail["lost_pct"] > 20

    asyncio.run(_with_link(body, quality_window_s=1.0))


def test_deferred_reads_leave_the_socket_unread_until_then_and_lose_nothing(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """While reads are deferred, the datagrams wait in the kernel: the listener gets none of
    them before the deferral ends, then all of them, in order, in one wake-up; a deferral is
    capped at MAX_DEFER_S."""
    monkeypatch.setattr("companion.link.MAX_DEFER_S", 1.0)

    async def main() -> None:
        listen = await open_transport("udpin:127.0.0.1:0")
        port = listen.local_address[1]  # type: ignore[attr-defined]
        enc = Encoder(1, 1)
        cfg = LinkConfig(f"udpin:127.0.0.1:{port}", **FAST)  # type: ignore[arg-type]
        wakeups: list[tuple[float, list[int]]] = []
        loop = asyncio.get_running_loop()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            async with Link(cfg, listen) as link:
                link.listen(lambda batch: wakeups.append(
                    (loop.time(), [rx.message.time_boot_ms for _, rx in batch
                                   if isinstance(rx.message, Attitude)])))
                s.sendto(enc.encode(HB), ("127.0.0.1", port))
                await _until(lambda: link.connected)
                until = loop.time() + 0.3
                assert link.defer_reads(until)
                assert listen.deferred  # type: ignore[attr-defined]
                for i in range(20):
                    s.sendto(enc.encode(Attitude(i, 0, 0, 0, 0, 0, 0)), ("127.0.0.1", port))
                    await asyncio.sleep(0.005)
                await _until(lambda: any(w for _, w in wakeups))
                at, got = next((t, w) for t, w in wakeups if w)
                assert at >= until
                assert got == list(range(20))  # all of them, in order, at once
                assert not listen.deferred  # type: ignore[attr-defined]
                assert not link.defer_reads(loop.time() + 0.001)  # too short to be worth it
                monkeypatch.setattr("companion.link.MAX_DEFER_S", 0.05)
                wakeups.clear()
                t0 = loop.time()
                assert link.defer_reads(t0 + 60.0)
                s.sendto(enc.encode(Attitude(99, 0, 0, 0, 0, 0, 0)), ("127.0.0.1", port))
                await _until(lambda: any(w for _, w in wakeups))
                assert loop.time() - t0 < 30.0  # the cap, not the minute asked for
        await listen.close()

    asyncio.run(main())


def test_a_command_reads_the_socket_at_once_and_no_deferral_waits_on_its_ack(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A command sent while reads are deferred gets its ACK as soon as the autopilot answers
    (not after the deferral: longer here than all its attempts), and reads cannot be deferred
    while it waits for one."""
    monkeypatch.setattr("companion.link.MAX_DEFER_S", 10.0)

    async def main() -> None:
        listen = await open_transport("udpin:127.0.0.1:0")
        port = listen.local_address[1]  # type: ignore[attr-defined]
        cfg = LinkConfig(f"udpin:127.0.0.1:{port}", **FAST)  # type: ignore[arg-type]
        loop = asyncio.get_running_loop()
        peer = await open_transport(f"udpout:127.0.0.1:{port}")
        enc, parser = Encoder(1, 1), Parser()

        async def autopilot() -> None:
            while True:
                for rx in parser.feed(await peer.recv()):
                    m = rx.message
                    if isinstance(m, CommandLong):
                        await peer.send(enc.encode(CommandAck(m.command, MAV_RESULT_ACCEPTED)))

        task = asyncio.create_task(autopilot())
        try:
            async with Link(cfg, listen) as link:
                await peer.send(enc.encode(HB))
                await _until(lambda: link.connected)
                assert link.defer_reads(loop.time() + 5.0)
                t0 = loop.time()
                cmd = asyncio.create_task(link.command(MAV_CMD_DO_GRIPPER, (1, 0)))
                await asyncio.sleep(0)
                assert not link.defer_reads(loop.time() + 5.0)  # an ACK is awaited
                out = await cmd
                assert out.result is CommandResult.ACCEPTED and out.attempts == 1
                assert loop.time() - t0 < 4.0  # not the 5 s deferral
        finally:
            task.cancel()
            await peer.close()
            await listen.close()

    asyncio.run(main())
