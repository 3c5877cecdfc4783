"""Faults on the link (issue #6): the service against the fake autopilot over real UDP sockets,
with the link made bad in each way the issue lists. For each: the service keeps running, releases
nothing it should not, says what happened in an event where it can know it, and recovers when the
fault ends. docs/reliability.md lists the cases and what was observed.

Already covered in tests/test_service.py, and not repeated here: the link cut and returning, the
autopilot reboot, a denied hold, a gripper that reports failure, the other flavour, MAVLink 2
signing against an unsigned intruder claiming to be the autopilot.

Each test flies its scenarios side by side in one event loop, in real time, two at a time: three
take 60-80 % of one slow core here (each flight is an autopilot, its simulator and a service), and
on a slower or busier machine the loop would no longer read the datagrams as they come, so the
flights would suffer a loss and a lag of their own. A failure's message says how late the loop
woke and what the kernel dropped (:func:`story`). Seeds with a pull late in the flight: ``sdp``
seed 4 over 14 s pulls 9.2 s in, over 22 s 16.3 s in; seed 16 over 24 s, 5.7 s in; seed 0 with
``count=2`` over 22 s, 6.0 and 13.2 s in."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
from collections.abc import Awaitable, Callable, Coroutine
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2
from test_service import BASE, HEXA, RELEASES, Flight, fly, released

from companion.link import Encoder, Link, LinkConfig
from companion.messages import (
    MAV_CMD_DO_GRIPPER,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_DO_SET_SERVO,
    MSG_ID_ATTITUDE,
    MSG_ID_HEARTBEAT,
    MSG_ID_HIGHRES_IMU,
    Attitude,
    CommandLong,
    Heartbeat,
    HighresImu,
    LocalPositionNed,
    Message,
)
from companion.service import Service
from companion.sim.faults import Faults
from companion.sim.serve import CommandPolicy, FakeAutopilot
from companion.transport import open_transport
from companion.vehicle import custom_mode

During = Callable[[FakeAutopilot, Service], Awaitable[None]]


SIDE_BY_SIDE = 2


def flights(cases: dict[str, Callable[[], Coroutine[Any, Any, Flight]]]) -> dict[str, Flight]:
    """Fly every case, :data:`SIDE_BY_SIDE` at a time; their flights by name."""
    async def in_turn() -> list[Flight]:
        makers = list(cases.values())
        out: list[Flight] = []
        for i in range(0, len(makers), SIDE_BY_SIDE):
            out += await asyncio.gather(*(make() for make in makers[i:i + SIDE_BY_SIDE]))
        return out

    return dict(zip(cases, asyncio.run(in_turn()), strict=True))


def flight(*args: Any, **kwargs: Any) -> Callable[[], Coroutine[Any, Any, Flight]]:
    """A flight to fly later: :func:`test_service.fly`'s arguments."""
    return lambda: fly(*args, **kwargs)


def opened(_: FakeAutopilot, s: Service) -> bool:
    """The service has the release acknowledged (the gripper may open before: its ACK can be lost)."""
    return "released" in s.history


def notices(f: Flight, *kinds: str) -> list[dict[str, Any]]:
    return [e["detail"] for e in f.kinds("link") if e["detail"]["notice"] in kinds]


def ran_through(name: str, f: Flight) -> None:
    """The service ran to the end of the flight (a crash would have raised out of ``fly``) and
    became ready."""
    assert f.events[-1]["kind"] == "stopped", f"{name}: no stopped event last"
    assert "ready" in f.service.history, f"{name}: never ready ({f.service.history}); {story(f)}"


def released_after_the_pull(name: str, f: Flight, within_s: float = 4.0) -> float:
    """The payload was released, acknowledged after the pull began and within ``within_s`` of
    it (generous: flights share two busy cores); the pull-to-ACK time."""
    assert released(f), f"{name}: not released; {story(f)}"
    acks = f.final_acks(MAV_CMD_DO_GRIPPER) + f.final_acks(MAV_CMD_DO_SET_SERVO)
    assert acks, f"{name}: no accepted release"
    latency = acks[0][0] - f.pull_start_monotonic()
    assert 0.0 < latency <= within_s, f"{name}: released {latency:.2f} s after the pull began"
    return latency


def story(f: Flight) -> str:
    """What happened, for a failure's message: each event (seconds from the pull's start, its
    kind and detail), what the aligner counted, the detectors' last P, the fake's faults and rates."""
    pull = f.pull_start_monotonic()
    lines = [f"{e['mono_s'] - pull:+.2f} s {e['kind']} {e['detail']}" for e in f.events]
    path = f.service.path
    lines.append(f"aligner {path.pipeline.aligner.stats}; hovering {path.hovering}; last P {path.last_p}")
    lines.append(f"fake: faults {f.fake.fault_stats}; intervals {f.fake.intervals}")
    lines.append(f"kernel dropped {f.kernel_drops} datagrams at the service's socket")
    lag = sorted(f.loop_lag_s)
    if lag:
        lines.append(f"event loop late by p50 {lag[len(lag) // 2] * 1e3:.1f} ms, "
                     f"p99 {lag[int(len(lag) * 0.99)] * 1e3:.1f} ms, max {lag[-1] * 1e3:.0f} ms")
    return "\n".join(lines)


def nothing_released(name: str, f: Flight) -> None:
    assert not f.commands(*RELEASES), f"{name}: a release was sent"
    assert not released(f) and f.fake.gripper == "closed", f"{name}: released"


async def _ready(svc: Service) -> None:
    while svc.state != "ready":
        await asyncio.sleep(0.05)


def faults_end(after_ready_s: float, latest_s: float | None = None) -> During:
    """Let the faults the fake started with go on until ``after_ready_s`` after the service is
    first ready, or ``latest_s`` after the flight began if that comes first, then end them."""
    async def during(fake: FakeAutopilot, svc: Service) -> None:
        async def ready_and_after() -> None:
            await _ready(svc)
            await asyncio.sleep(after_ready_s)

        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(latest_s):
                await ready_and_after()
        fake.set_faults(Faults())

    return during


# -- packet loss, duplicates, reordering, delay spikes ----------------------------------------------


def test_packet_loss_of_1_10_and_30_percent(tmp_path: Path) -> None:
    f = flights({
        "1%": flight(tmp_path, BASE, "sdp", 1, serve={"faults": Faults(loss=0.01, seed=3)}, stop_when=opened),
        "10%": flight(tmp_path, BASE, "sdp", 1, serve={"faults": Faults(loss=0.1, seed=3)}, stop_when=opened),
        "30% both ways": flight(tmp_path, HEXA, "sdp", 4, duration_s=22.0,
                                serve={"faults": Faults(loss=0.3, incoming=True, seed=4)}, stop_when=opened),
    })
    for name, fl in f.items():
        ran_through(name, fl)
    for name in ("1%", "10%"):
        released_after_the_pull(name, f[name])
    # 30% both ways (commands and ACKs lost too): released in every run so far; not released
    # would be safe too, but a release must follow the pull
    if released(f["30% both ways"]):
        released_after_the_pull("30% both ways", f["30% both ways"], within_s=5.0)
    # the link says so, with the loss it measured from the sequence numbers
    assert not notices(f["1%"], "degraded")
    for name, lo, hi in (("10%", 5, 30), ("30% both ways", 15, 50)):
        degraded = notices(f[name], "degraded")
        assert degraded and lo <= degraded[0]["lost_pct"] <= hi, f"{name}: {degraded}"
    stats, sent = f["10%"].service.link.parser.stats, f["10%"].fake.fault_stats
    assert stats.lost >= 0.8 * sent.lost  # the estimate sees the loss (and any the kernel adds)


def test_loss_in_bursts_duplicated_reordered_and_delayed_packets(tmp_path: Path) -> None:
    f = flights({
        "10% in bursts of 20": flight(tmp_path, HEXA, "sdp", 1,
                                      serve={"faults": Faults(loss=0.1, burst=20, seed=3)}, stop_when=opened),
        "duplicated, reordered": flight(tmp_path, BASE, "sdp", 1,
                                        serve={"faults": Faults(duplicate=0.1, reorder=0.1, seed=3)},
                                        stop_when=opened),
        "300 ms delay spikes": flight(tmp_path, BASE, "sdp", 1,
                                      serve={"faults": Faults(delay_ms=20, spike=0.02, spike_ms=300, seed=3)},
                                      stop_when=opened),
    })
    for name, fl in f.items():
        ran_through(name, fl)
        released_after_the_pull(name, fl)
    assert notices(f["10% in bursts of 20"], "degraded")
    degraded = notices(f["duplicated, reordered"], "degraded")
    assert degraded and degraded[0]["disordered_pct"] >= 5, degraded
    stats = f["duplicated, reordered"].service.link.parser.stats
    assert stats.duplicates > 100 and stats.out_of_order > 100


# -- corrupted bytes, garbage, MAVLink 1, unknown ids, truncated frames ----------------------------


def _v2_unknown(sys_id: int, seq: int) -> bytes:
    """A well-formed MAVLink 2 frame of a message id no dialect knows (its CRC extra taken as 0)."""
    payload = bytes(range(8))
    body = bytes([len(payload), 0, 0, seq, sys_id, 1]) + (0x012345).to_bytes(3, "little") + payload
    return bytes([0xFD]) + body + struct.pack("<H", mavlink2.x25crc(body + b"\x00").crc)


def write_junk(count: int = 150, every_s: float = 0.02) -> tuple[During, dict[str, int]]:
    """From a socket of its own, once the service is ready, ``count`` datagrams to the service's
    port, each: a MAVLink 1 HEARTBEAT and SYS_STATUS from system 7, a MAVLink 2 frame of an
    unknown message id, a frame with a bad CRC, the first half of a frame, random bytes."""
    sent: dict[str, int] = {}

    async def during(fake: FakeAutopilot, svc: Service) -> None:
        await _ready(svc)
        port = int(svc.config.connection.rsplit(":", 1)[1])
        mav = mavlink2.MAVLink(None, srcSystem=7, srcComponent=1)
        enc = Encoder(7, 1)
        hb = mavlink2.MAVLink_heartbeat_message(2, 12, 0x81, 0, 4, 3)
        status = mavlink2.MAVLink_sys_status_message(*([0] * 13))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for i in range(count):
                mav.seq = 2 * i % 256  # pack() alone does not number the frames
                v1_hb = hb.pack(mav, force_mavlink1=True)
                mav.seq = (2 * i + 1) % 256
                v1_status = status.pack(mav, force_mavlink1=True)
                bad = bytearray(enc.encode(Attitude(i, 0.1, 0.2, 0.3, 0, 0, 0)))
                bad[12] ^= 0x5A  # a payload byte: the CRC no longer matches
                half = enc.encode(LocalPositionNed(i, 0, 0, -1.5, 0, 0, 0))[:20]
                noise = bytes((i * 37 + k * 11) % 251 for k in range(24))
                datagram = v1_hb + _v2_unknown(7, i % 256) + v1_status + bytes(bad) + noise + half
                s.sendto(datagram, ("127.0.0.1", port))
                await asyncio.sleep(every_s)
        sent["datagrams"] = count

    return during, sent


def test_corrupted_bytes_garbage_mavlink1_unknown_ids_and_truncated_frames(tmp_path: Path) -> None:
    junk, junk_sent = write_junk()
    f = flights({
        "corrupt, garbage, PX4": flight(tmp_path, BASE, "sdp", 1,
                                        serve={"faults": Faults(corrupt=0.05, garbage=0.05, seed=3)},
                                        stop_when=opened),
        "corrupt, garbage, ArduPilot": flight(tmp_path, HEXA, "sdp", 1,
                                              serve={"faults": Faults(corrupt=0.02, garbage=0.1, seed=4)},
                                              stop_when=opened),
        "written junk": flight(tmp_path, BASE, "sdp", 4, duration_s=14.0, during=junk, stop_when=opened),
    })
    for name, fl in f.items():
        ran_through(name, fl)
        released_after_the_pull(name, fl)
        degraded = notices(fl, "degraded")
        assert degraded and degraded[0]["garbled_pct"] >= 1, f"{name}: {degraded}"
    for name in ("corrupt, garbage, PX4", "corrupt, garbage, ArduPilot"):
        stats = f[name].service.link.parser.stats
        assert stats.corrupt > 20 and stats.garbage_bytes > 1000, f"{name}: {stats}"
    assert_junk_read(f["written junk"], junk_sent["datagrams"])


def assert_junk_read(f: Flight, n: int) -> None:
    """What :func:`write_junk` wrote was read and counted: unknown ids, bad CRCs, MAVLink 1."""
    stats = f.service.link.parser.stats
    assert stats.unknown_id >= n // 2 and stats.corrupt >= n // 2, stats
    assert stats.other >= n // 2  # the MAVLink 1 SYS_STATUS frames: read, and not ours to use
    # the MAVLink 1 HEARTBEATs were read (system 7 came out of them), and ignored
    assert [(d["system_id"], d["component_id"]) for d in notices(f, "other_sender")] == [(7, 1)]
    assert f.service.link.ignored >= n // 2


# -- nothing released without a pull, whatever the link does ------------------------------------


def test_wind_pushes_and_knocks_and_hover_release_nothing_on_a_bad_link(tmp_path: Path) -> None:
    junk, junk_sent = write_junk()
    f = flights({
        "hover, 30% lost in bursts, corrupt, garbage": flight(
            tmp_path, BASE, "hover", 2,
            serve={"faults": Faults(loss=0.3, burst=10, corrupt=0.03, garbage=0.05, seed=5)}),
        "push+knock, 10% lost, duplicated, reordered, junk written": flight(
            tmp_path, HEXA, "push+knock", 2, during=junk,
            serve={"faults": Faults(loss=0.1, duplicate=0.1, reorder=0.1, seed=6)}),
        # a 1.2 s spike about every 3 s: longer than the gate's 0.5 s and the health's 1 s
        "wind 5 m/s, 1.2 s delay spikes": flight(
            tmp_path, BASE, "wind", 2,
            serve={"wind_m_s": 5.0, "faults": Faults(delay_ms=20, spike=0.0005, spike_ms=1200, seed=7)}),
    })
    for name, fl in f.items():
        ran_through(name, fl)
        nothing_released(name, fl)
    degraded = notices(f["hover, 30% lost in bursts, corrupt, garbage"], "degraded")
    assert degraded and degraded[0]["lost_pct"] >= 10, degraded
    assert_junk_read(f["push+knock, 10% lost, duplicated, reordered, junk written"], junk_sent["datagrams"])
    # a spike longer than a second: telemetry unhealthy, release disabled, then healthy again
    spiked = f["wind 5 m/s, 1.2 s delay spikes"]
    health = [e["detail"]["telemetry"] for e in spiked.kinds("health")]
    assert health[:3] == ["healthy", "unhealthy", "healthy"], health
    assert not notices(spiked, "lost")  # shorter than the 2 s of a link lost


# -- the faults end: the service recovers ----------------------------------------------------------


def released_and_clean(fake: FakeAutopilot, s: Service) -> bool:
    return opened(fake, s) and not s.link.degraded


def test_when_the_faults_end_the_link_is_clean_again_and_a_later_pull_is_released(tmp_path: Path) -> None:
    everything = Faults(loss=0.3, incoming=True, corrupt=0.03, garbage=0.05, duplicate=0.05, reorder=0.05,
                        delay_ms=10, spike=0.01, spike_ms=300, seed=8)
    # seed 4 over 22 s: the pull comes 16.3 s in; the faults end 1 s after ready (3 to 7 s in), 9 s
    # in at the latest: 30 % lost both ways can keep the service from ready that long. The streams
    # asked for while they lasted may still be at the autopilot's default rates (a lost
    # SET_MESSAGE_INTERVAL or ACK): they are asked again, every few seconds, and the service is
    # not ready until they come at half their rate at least
    f = flights({
        name: flight(tmp_path, air, "sdp", 4, duration_s=22.0, serve={"faults": everything},
                     during=faults_end(1.0, latest_s=9.0), stop_when=released_and_clean)
        for name, air in (("PX4", BASE), ("ArduPilot", HEXA))
    })
    for name, fl in f.items():
        ran_through(name, fl)
        released_after_the_pull(name, fl)
        kinds = [d["notice"] for d in notices(fl, "degraded", "clean")]
        assert kinds == ["degraded", "clean"], f"{name}: {kinds}"


# -- one stream stopping ---------------------------------------------------------------------------


def test_one_stream_stopping_disables_release_until_it_comes_back(tmp_path: Path) -> None:
    seen: dict[str, Any] = {}

    def stop(msg_id: int, seconds: float, *, unseen_mode: str | None = None) -> During:
        async def during(fake: FakeAutopilot, svc: Service) -> None:
            await _ready(svc)
            fake.stop_stream(msg_id)
            mode = fake.mode
            if unseen_mode is not None:
                fake.mode = unseen_mode  # changed while the service cannot hear it
            await asyncio.sleep(seconds - 1.0)
            seen[msg_id] = svc.gate()
            await asyncio.sleep(1.0)
            fake.mode = mode
            fake.resume_stream(msg_id)
            seen[f"{msg_id} back"] = asyncio.get_running_loop().time()

        return during

    # seed 0, count 2: pulls 6.0 and 13.2 s in; the stream stops from ready (about 2 s in) for 9 s
    f = flights({
        "HIGHRES_IMU": flight(tmp_path, BASE, "sdp", 0, duration_s=22.0, serve={"count": 2},
                           during=stop(MSG_ID_HIGHRES_IMU, 9.0), stop_when=opened),
        "HEARTBEAT": flight(tmp_path, BASE, "sdp", 0, duration_s=22.0, serve={"count": 2},
                         during=stop(MSG_ID_HEARTBEAT, 9.0, unseen_mode="AUTO.LAND"), stop_when=opened),
    })
    for name, fl in f.items():
        ran_through(name, fl)
        script = fl.fake.script
        assert script is not None
        _, second = script.interactions
        acks = fl.final_acks(MAV_CMD_DO_GRIPPER)
        assert acks and acks[0][0] > second.monotonic, f"{name}: the pull during the stop was released"
        health = [e["detail"]["telemetry"] for e in fl.kinds("health")]
        assert health[:3] == ["healthy", "unhealthy", "healthy"], f"{name}: {health}"
    assert "HIGHRES_IMU stale" in seen[MSG_ID_HIGHRES_IMU]
    missing = notices(f["HIGHRES_IMU"], "stream_missing", "stream_restored")
    assert [(d["notice"], d["stream"]) for d in missing] == [("stream_missing", "HIGHRES_IMU"),
                                                             ("stream_restored", "HIGHRES_IMU")]
    # without its HEARTBEAT the autopilot's mode is unknown: no hold may override its landing
    assert "HEARTBEAT stale (armed and mode unknown)" in seen[MSG_ID_HEARTBEAT]
    holds = f["HEARTBEAT"].commands(MAV_CMD_DO_SET_MODE)
    assert holds and all(t > seen[f"{MSG_ID_HEARTBEAT} back"] for t, _ in holds)


# -- a stream slower than asked --------------------------------------------------------------------


def test_a_stream_slower_than_asked_keeps_the_release_disabled_and_says_which(tmp_path: Path) -> None:
    """An autopilot port without the bandwidth for ATTITUDE at 250 Hz: it accepts the request
    and sends 20 Hz. The detector would see a tilt interpolated over 50 ms steps, not the signal it
    was trained on: no ready, no release, the reason said. Once the port keeps up, ready again."""
    def capped(until_s: float | None) -> During:
        async def during(fake: FakeAutopilot, svc: Service) -> None:
            fake.cap_stream(MSG_ID_ATTITUDE, 20.0)
            if until_s is not None:
                await asyncio.sleep(until_s)
                fake.cap_stream(MSG_ID_ATTITUDE, None)

        return during

    # seed 4 over 14 s: the pull comes 9.2 s in; the cap lifted 4 s in
    f = flights({
        "capped": flight(tmp_path, BASE, "sdp", 4, duration_s=14.0, during=capped(None)),
        "cap lifted": flight(tmp_path, BASE, "sdp", 4, duration_s=14.0, during=capped(4.0), stop_when=opened),
    })
    slow = f["capped"]
    assert slow.events[-1]["kind"] == "stopped" and "ready" not in slow.service.history, \
        f"capped: {slow.service.history}"
    nothing_released("capped", slow)
    health = slow.kinds("health")
    assert [e["detail"]["telemetry"] for e in health] == ["unhealthy"], health
    # the floor is what the 100 Hz detector needs, not a fraction of the 250 Hz asked
    problems = health[0]["detail"]["problems"]
    assert problems == ["ATTITUDE at 20 Hz, under the 50 Hz needed (250 asked)"], health
    assert health[0]["detail"]["streams"]["ATTITUDE"]["needed_hz"] == 50.0
    assert health[0]["detail"]["streams"]["ATTITUDE"]["rate_hz"] == pytest.approx(20.0, abs=3.0)
    # the link asked again (the request or its ACK may have been lost), every few seconds
    asked = [d for d in notices(slow, "rate_requested") if d["stream"] == "ATTITUDE"]
    assert len(asked) >= 3, asked
    lifted = f["cap lifted"]
    ran_through("cap lifted", lifted)
    released_after_the_pull("cap lifted", lifted)


# -- a second sender -------------------------------------------------------------------------------


def intruder(system_id: int, *, mode: str | None = None,
             seconds: float = 3.0) -> tuple[During, dict[str, Any]]:
    """From a socket of its own, once the service is ready, as ``system_id``/1 at 100 Hz, stamped
    on the fake's clock: HEARTBEATs (armed, in ``mode``, by default the fake's), a 2 m pull-like
    drop in LOCAL_POSITION_NED, ATTITUDE, HIGHRES_IMU at −14 m/s², and DO_GRIPPER commands to the
    companion and to the autopilot. Records what the service sent back to that socket."""
    got: dict[str, Any] = {}

    async def during(fake: FakeAutopilot, svc: Service) -> None:
        await _ready(svc)
        port = int(svc.config.connection.rsplit(":", 1)[1])
        enc = Encoder(system_id, 1)
        hb = Heartbeat(2, 12, 0x81 | 0x80, custom_mode("px4", mode or fake.mode), 4)
        grip = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.setblocking(False)
            for i in range(round(seconds * 100)):
                t = fake.time_boot_ms()
                msgs: list[Message] = [LocalPositionNed(t, 0.0, 0.0, -1.6 + 0.007 * i, 0.0, 0.0, 0.7),
                                       Attitude(t, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                                       HighresImu(t * 1000, 0.0, 0.0, -14.0, 0.0, 0.0, 0.0)]
                if i % 10 == 0:
                    msgs += [hb, CommandLong(1, 191, MAV_CMD_DO_GRIPPER, 0, grip),
                             CommandLong(1, 1, MAV_CMD_DO_GRIPPER, 0, grip)]
                for m in msgs:
                    s.sendto(enc.encode(m), ("127.0.0.1", port))
                await asyncio.sleep(0.01)
            await asyncio.sleep(0.5)
            got["answers"] = _drain(s)

    return during, got


def _drain(s: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(s.recv(65536))
        except BlockingIOError:
            return out


def test_a_second_sender_is_ignored_even_one_claiming_to_be_the_autopilot(tmp_path: Path) -> None:
    other_pull, other_pull_got = intruder(7, mode="AUTO.LAND")
    other_hover, _ = intruder(7, mode="AUTO.LAND")
    # the autopilot's own ids, its clock and its mode: before link.py checked the address, this
    # one had a payload released in a hover, and its datagrams took the service's commands
    spoof_hover, spoof_got = intruder(1)
    f = flights({
        "system 7, a pull": flight(tmp_path, BASE, "sdp", 4, duration_s=14.0, during=other_pull,
                                   stop_when=opened),
        "system 7, hover": flight(tmp_path, BASE, "hover", 2, during=other_hover),
        "as 1/1 from another address, hover": flight(tmp_path, BASE, "hover", 2, during=spoof_hover),
    })
    for name, fl in f.items():
        ran_through(name, fl)
        assert fl.service.link.ignored >= 500, name  # of its 990 messages
        assert len(fl.commands(MAV_CMD_DO_GRIPPER)) <= 1, name  # the service's own release, at most
        assert not notices(fl, "degraded"), name  # its sequence numbers are not the autopilot's
    released_after_the_pull("system 7, a pull", f["system 7, a pull"])
    for name in ("system 7, hover", "as 1/1 from another address, hover"):
        nothing_released(name, f[name])
        assert f[name].states() == ["airborne", "hover_settling", "ready"], name  # nothing it said counted
        assert not f[name].kinds("mode") and not f[name].kinds("autopilot")[1:], name  # no mode, no reboot
    senders = [(d["system_id"], d["component_id"], "address" in d) for d in
               notices(f["as 1/1 from another address, hover"], "other_sender")]
    assert senders == [(1, 1, True)]
    assert other_pull_got["answers"] == [] and spoof_got["answers"] == []  # nothing sent to them
    # The same ids from the autopilot's own address (a forged source address, a serial or TCP link,
    # or first after a link loss) cannot be told apart without MAVLink 2 signing: see
    # test_service.py's signed flight, where an unsigned intruder claiming 1/1 is dropped.


def test_the_link_takes_the_autopilot_from_its_address_only_and_again_from_a_new_one_after_a_loss() -> None:
    from test_link import FAST, HB, Peer, _until

    async def main() -> None:
        listen = await open_transport("udpin:127.0.0.1:0")
        port = listen.local_address[1]  # type: ignore[attr-defined]
        ends = [await open_transport(f"udpout:127.0.0.1:{port}") for _ in range(3)]
        autopilot, spoofer, restarted = (Peer(t) for t in ends)  # all three as system 1, component 1
        tasks = [asyncio.create_task(p.serve()) for p in (autopilot, spoofer, restarted)]
        try:
            async with Link(LinkConfig(f"udpin:127.0.0.1:{port}", **FAST), listen) as link:  # type: ignore[arg-type]
                await autopilot.send(HB)
                await _until(lambda: link.connected)
                await spoofer.send(HB, Attitude(5, 0.5, 0, 0, 0, 0, 0))
                await autopilot.send(Attitude(6, 0.0, 0, 0, 0, 0, 0))
                await _until(lambda: link.ignored >= 2)
                got = [rx.message for _, rx in link.pending_messages()]
                assert got == [HB, Attitude(6, 0.0, 0, 0, 0, 0, 0)]  # the spoofer's are not among them
                assert (await link.command(MAV_CMD_DO_GRIPPER, (1, 0))).ok
                assert not spoofer.commands() and autopilot.commands(MAV_CMD_DO_GRIPPER)
                # the autopilot restarts behind a new port: lost, then bound again at the new address
                await _until(lambda: not link.connected, timeout=3.0)
                await restarted.send(HB)
                await _until(lambda: link.connected)
                assert (await link.command(MAV_CMD_DO_GRIPPER, (1, 0))).ok
                assert restarted.commands(MAV_CMD_DO_GRIPPER)
                notes = []
                while not link.notices.empty():
                    notes.append(link.notices.get_nowait())
                other = [n.detail for n in notes if n.kind == "other_sender"]
                assert len(other) == 1 and other[0]["system_id"] == 1 and other[0]["address"]
        finally:
            for t in tasks:
                t.cancel()
            for e in ends:
                await e.close()
            await listen.close()

    asyncio.run(main())


# -- commands that go wrong ------------------------------------------------------------------------


def _policy(command: int, answer: str = "accept", from_retry: int = 0) -> dict[str, Any]:
    return {"policies": {command: CommandPolicy(answer, from_retry)}}  # type: ignore[arg-type]


def test_a_release_whose_final_ack_is_lost_is_asked_again_and_confirmed(tmp_path: Path) -> None:
    """PX4's gripper answers IN_PROGRESS, opens, and its ACCEPTED is the frame the link loses:
    the service asks again 1.5 s after the first try (opening an open gripper is harmless) and
    has the release confirmed within the 3 s deadline, instead of reporting it unknown."""
    serve = {"policies": {MAV_CMD_DO_GRIPPER: CommandPolicy(lose_final=1)}}
    fl = flights({"final ACK lost": flight(tmp_path, BASE, "sdp", 1, serve=serve, stop_when=opened)})[
        "final ACK lost"]
    ran_through("final ACK lost", fl)
    released_after_the_pull("final ACK lost", fl)
    assert _results(fl, "release") == ["in_progress", "accepted"]
    asked = [c for _, c in fl.commands(MAV_CMD_DO_GRIPPER)]
    assert len(asked) == 2 and all(c.params[1] == 0.0 for c in asked)  # both: release
    assert not [e for e in fl.kinds("error") if e["severity"] == "critical"]
    again = [e for e in fl.kinds("command") if "asking again" in str(e["detail"].get("what"))]
    assert len(again) == 1 and again[0]["severity"] == "warning"


def _back_to_ready(fake: FakeAutopilot, s: Service) -> bool:
    """After a handover that failed: ready again, and the autopilot back in its mode."""
    return s.state == "ready" and "holding" in s.history and fake.mode == "POSCTL"


def _results(f: Flight, what: str) -> list[str]:
    return [e["detail"]["result"] for e in f.kinds("ack") if e["detail"]["what"].startswith(what)]


def test_holds_and_releases_denied_failed_in_progress_for_ever_never_acknowledged_or_late(
        tmp_path: Path) -> None:
    hold, grip = MAV_CMD_DO_SET_MODE, MAV_CMD_DO_GRIPPER
    # seed 16 over 24 s: its pull 5.7 s in leaves room for three 5 s waits on IN_PROGRESS; seed 1
    # over 14 s pulls 6.7 s in, for one
    cases = {
        "release in progress for ever": (16, 24.0, _policy(grip, "in_progress")),
        "release never acknowledged": (16, 24.0, _policy(grip, "ignore")),
        "hold acknowledged on the 3rd try": (1, 12.0, _policy(hold, from_retry=2)),
        "hold in progress for ever": (1, 14.0, _policy(hold, "in_progress")),
        "hold never acknowledged": (1, 12.0, _policy(hold, "ignore")),
        "hold failed": (1, 12.0, _policy(hold, "fail")),
        "release denied": (1, 12.0, _policy(grip, "deny")),
        "release acknowledged on the 3rd try": (1, 12.0, _policy(grip, from_retry=2)),
    }
    f = flights({
        name: flight(tmp_path, BASE, "sdp", seed, duration_s=duration, serve=serve,
                     stop_when=opened if "3rd" in name else _back_to_ready)
        for name, (seed, duration, serve) in cases.items()
    })
    for name, fl in f.items():
        ran_through(name, fl)
        assert fl.kinds("detection"), f"{name}: no detection"
    # a hold that does not succeed: no release, critical, and ready again with the payload
    for name, result, sent in (("hold failed", "failed", 1), ("hold in progress for ever", "in_progress", 1),
                               ("hold never acknowledged", "timed_out", 4)):
        fl = f[name]
        nothing_released(name, fl)
        assert _results(fl, "hold") == [result], name
        assert len(fl.commands(hold)) == sent, name  # IN_PROGRESS stops the resending
        errors = [e for e in fl.kinds("error") if e["severity"] == "critical"]
        assert errors and "release aborted" in errors[0]["detail"]["what"], name
        assert fl.service.state == "ready"
    # a release that does not succeed: tried again while the deadline (3 s after the detection)
    # allows, each failure critical, the hold given back, ready. Denied: three quick tries. Never
    # acknowledged: one try (with its resends) takes the whole deadline. In progress for ever:
    # asked again after 1.5 s (its final ACK may have been lost), not a failure. Then the
    # gripper's state is unknown, which is said, never a release sent or awaited later.
    for name, result, tries, failed in (("release denied", "denied", 3, 3),
                                        ("release in progress for ever", "in_progress", 2, 0),
                                        ("release never acknowledged", "timed_out", 1, 1)):
        fl = f[name]
        assert not released(fl) and fl.fake.gripper == "closed", name
        assert _results(fl, "release") == [result] * tries, name
        failures = [e for e in fl.kinds("error") if e["detail"].get("what") == "release failed"]
        assert [e["detail"]["attempt"] for e in failures] == list(range(1, failed + 1)), name
        assert all(e["severity"] == "critical" for e in failures)
        unknown = [e for e in fl.kinds("error") if "not confirmed" in str(e["detail"].get("what"))]
        assert bool(unknown) == (result != "denied"), name
        last_grip = max(t for t, _ in fl.commands(grip))
        detected = fl.kinds("detection")[0]["mono_s"]
        assert last_grip - detected < 3.5, name  # nothing sent after the deadline
        assert _results(fl, "give control back") == ["accepted"] and fl.fake.mode == "POSCTL", name
        assert fl.service.state == "ready"
    # acknowledged only on the third transmission (confirmation 2): released, 2 s later
    for name, command in (("hold acknowledged on the 3rd try", hold),
                          ("release acknowledged on the 3rd try", grip)):
        fl = f[name]
        released_after_the_pull(name, fl, within_s=5.0)
        assert [c.confirmation for _, c in fl.commands(command)][:3] == [0, 1, 2], name
