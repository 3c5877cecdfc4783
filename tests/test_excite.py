"""The excitation flight (companion.excite) against the fake autopilot as a real MAVLink peer over
TCP (``tcpin``, as ArduPilot SITL serves): the plan, the whole flight on the autopilot's clock,
the aborts (a mode change by someone else, a cut link) and the refusals.

The fake's motion is scripted: it reports the GUIDED targets it is sent (POSITION_TARGET_LOCAL_NED)
but does not fly them, so these tests check the protocol, the timing, the recording and the
safety logic; tests/sitl/test_excite_sitl.py checks that a real ArduCopter flies it."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import math
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest

from companion.errors import ExcitationRefused
from companion.excite import TYPE_MASK_POSITION_YAW, ExcitationReport, excitation_plan, fly_excitation
from companion.messages import (
    Attitude,
    CommandLong,
    Heartbeat,
    LocalPositionNed,
    ParamValue,
    SetPositionTargetLocalNed,
)
from companion.profile import load_profile
from companion.sim.serve import FakeAutopilot, ServeConfig
from companion.tlog import TlogRecord, read_tlog, read_tlog_messages
from companion.transport import open_transport

ROOT = Path(__file__).resolve().parent.parent
HEXA = load_profile(ROOT / "airframes" / "f550-hexa.yaml")  # ArduPilot
BASE = load_profile(ROOT / "airframes" / "qdrone-base.yaml")  # PX4
SHORT = {"half_periods_s": (0.5,), "rest_s": 1.0, "settle_s": 1.0}  # 2 passes: 1 + 2 x 2 s an axis


@contextlib.asynccontextmanager
async def serving(**config: Any) -> AsyncIterator[tuple[FakeAutopilot, str]]:
    """The fake autopilot serving TCP on a free port; yields it and the connection string."""
    server = await open_transport("tcpin:127.0.0.1:0")
    port = server.local_address[1]  # type: ignore[attr-defined]
    cfg = {"profile": HEXA, "scenario": "hover", "duration_s": 200.0, "rate_hz": 500.0, "mode": "LOITER",
           **config}
    fake = FakeAutopilot(ServeConfig(**cfg), server)
    task = asyncio.create_task(fake.run(), name="fake")
    try:
        await asyncio.wait_for(fake.hovering.wait(), 30.0)
        yield fake, f"tcp:127.0.0.1:{port}"
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await server.close()


def fly(tmp_path: Path, during: Callable[[FakeAutopilot, list[str]], Awaitable[None]] | None = None,
        serve: dict[str, Any] | None = None,
        **options: Any) -> tuple[ExcitationReport, FakeAutopilot, list[str]]:
    """Fly an excitation against a fake; ``during`` runs beside it (a pilot, a link cut)."""
    events: list[str] = []

    async def main() -> tuple[ExcitationReport, FakeAutopilot]:
        async with serving(**(serve or {})) as (fake, connection):
            flight = asyncio.create_task(fly_excitation(connection, tmp_path / "excite.tlog",
                                                        on_event=events.append, **options))
            if during is not None:
                await during(fake, events)
            return await asyncio.wait_for(flight, 120.0), fake

    report, fake = asyncio.run(main())
    return report, fake, events


def intact(path: Path) -> list[TlogRecord]:
    """Every message record of the tlog, which must have no corrupt or truncated record."""
    reader = read_tlog(path)
    records = list(reader)
    assert reader.stats.corrupt == 0 and reader.stats.truncated == 0, reader.stats
    assert records
    return records


async def until(events: list[str], text: str, timeout_s: float = 30.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not any(text in e for e in events):
            await asyncio.sleep(0.01)


# -- the plan ------------------------------------------------------------------------------------


def test_the_plan_is_doublets_then_rests_twice_per_axis_on_one_timeline() -> None:
    plan = excitation_plan(("altitude", "yaw"), 0.1, 10.0)
    assert plan[0][:5] == ("altitude", "rest", 0, 3000, 0.0)
    for a, b in itertools.pairwise(plan):
        assert a.t_end_ms == b.t_start_ms  # no gap, no overlap
    alt = [s for s in plan if s.axis == "altitude" and s.kind == "doublet"]
    assert [(s.t_end_ms - s.t_start_ms, s.amplitude) for s in alt[:6]] == [
        (500, 0.1), (500, -0.1), (1000, 0.1), (1000, -0.1), (2000, 0.1), (2000, -0.1)]
    assert [s.repetition for s in alt] == [1] * 6 + [2] * 6
    assert [s[:5] for s in alt[6:]] == [(s.axis, s.kind, s.t_start_ms + 16_000, s.t_end_ms + 16_000,
                                         s.amplitude) for s in alt[:6]]
    yaw = [s for s in plan if s.axis == "yaw" and s.kind == "step"]
    assert [s.amplitude for s in yaw[:2]] == [10.0, -10.0] and len(yaw) == 12
    rests = [s for s in plan if s.kind == "rest"][1:]
    assert {s.t_end_ms - s.t_start_ms for s in rests} == {3000}
    assert plan[-1].t_end_ms == 3000 + 4 * 16_000  # 67 s in all


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"axes": ("roll",)}, "axes"), ({"axes": ("yaw", "yaw")}, "axes"), ({"axes": ()}, "axes"),
    ({"amplitude_m": 0.0}, "amplitude_m"), ({"amplitude_deg": 90.0}, "amplitude_deg"),
    ({"half_periods_s": (0.0,)}, "half_periods_s"), ({"repeats": 0}, "repeats"),
])
def test_a_bad_plan_names_the_argument(kwargs: dict[str, Any], needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        excitation_plan(**kwargs)


def test_a_position_limit_the_doublet_itself_would_break_is_refused_before_connecting(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="max_error_m"):
        asyncio.run(fly_excitation("tcp:127.0.0.1:9", tmp_path / "x.tlog", amplitude_m=0.3, max_error_m=0.5))


# -- the whole flight ----------------------------------------------------------------------------


def test_the_whole_excitation_is_flown_recorded_and_handed_back(tmp_path: Path) -> None:
    report, fake, events = fly(tmp_path, serve={"speed": 8.0})  # 67 s of autopilot time in 8.4 s
    assert report.aborted is None, events
    assert fake.mode == "LOITER"  # switched to GUIDED and back
    assert any("LOITER → GUIDED" in e for e in events) and any("GUIDED → LOITER" in e for e in events)
    plan = excitation_plan()
    assert [s[:2] + s[4:] for s in report.segments] == [s[:2] + s[4:] for s in plan]
    # at 8x real time, with the fake in the same process, a busy machine delays the loop by
    # hundreds of ms of autopilot time: the timing itself is checked at 1x below
    assert 67.0 <= report.duration_s < 68.5
    assert report.params_count == len(fake.params) == 11
    assert report.rates_hz["ATTITUDE"] > 80 and report.rates_hz["LOCAL_POSITION_NED"] > 40  # the sim's 100/50

    # what the autopilot was sent: position + yaw targets, the doublets on z, the steps on yaw
    targets = [sp for _, sp in fake.position_targets]
    assert targets and {sp.type_mask for sp in targets} == {TYPE_MASK_POSITION_YAW}
    x, y, z, yaw = report.hover
    assert {round(sp.z - z, 3) for sp in targets} == {0.0, -0.1, 0.1}
    turns = {round(math.degrees(math.remainder(sp.yaw - yaw, 2 * math.pi)), 1) for sp in targets}
    assert turns == {0.0, 10.0, -10.0}
    assert all(abs(sp.x - x) < 1e-6 and abs(sp.y - y) < 1e-6 for sp in targets)

    # the tlog: standard records, every message both ways, the parameters first
    records = intact(report.path)
    kinds = [type(r.received.message) for r in records]
    params = [r.received.message for r in records if isinstance(r.received.message, ParamValue)]
    assert {p.param_id for p in params} >= {"PSC_POSZ_P", "ATC_ANG_YAW_P"}
    first_target = kinds.index(SetPositionTargetLocalNed)
    assert max(i for i, k in enumerate(kinds) if k is ParamValue) < first_target
    sent = [r.received.message for r in records if r.received.component_id == 191]
    assert sum(isinstance(m, SetPositionTargetLocalNed) for m in sent) == len(targets)
    assert any(isinstance(m, CommandLong) for m in sent) and any(isinstance(m, Heartbeat) for m in sent)
    assert kinds.count(Attitude) > 5000 and kinds.count(LocalPositionNed) > 2500
    stamps = [r.t_us for r in records]
    assert stamps == sorted(stamps)

    # the segments beside it, for the identifier
    doc = json.loads((tmp_path / "excite.tlog.segments.json").read_text())
    assert report.segments_path == tmp_path / "excite.tlog.segments.json"
    assert doc["aborted"] is None and doc["params_count"] == 11 and doc["axes"] == ["altitude", "yaw"]
    assert [tuple(s.values()) for s in doc["segments"]] == [tuple(s) for s in report.segments]
    assert {s["repetition"] for s in doc["segments"]} == {1, 2}


def test_already_in_guided_it_stays_in_guided_and_times_each_segment_on_the_autopilot_clock(
        tmp_path: Path) -> None:
    report, fake, events = fly(tmp_path, serve={"mode": "GUIDED"}, axes=("yaw",), **SHORT)
    assert report.aborted is None and fake.mode == "GUIDED"
    assert not any("→" in e for e in events)
    plan = excitation_plan(("yaw",), **SHORT)
    assert [s.axis for s in report.segments] == ["yaw"] * len(plan)
    # each segment's target goes out at the first ATTITUDE (100 Hz here) at or past its planned
    # start (later by a loop wake-up on a busy machine), stamped with that ATTITUDE's time_boot_ms,
    # which is the segment's recorded start
    sent = {sp.time_boot_ms: sp for _, sp in fake.position_targets}
    yaw0 = report.hover[3]
    for flown, planned in zip(report.segments, plan, strict=True):
        assert 0 <= (flown.t_start_ms - report.started_ms) - planned.t_start_ms <= 100, (flown, planned)
        turn = math.degrees(math.remainder(sent[flown.t_start_ms].yaw - yaw0, 2 * math.pi))
        assert turn == pytest.approx(flown.amplitude, abs=1e-4)
    assert 5.0 <= report.duration_s < 5.1
    stamps = sorted(sent)
    assert all(b - a <= 150 for a, b in itertools.pairwise(stamps))  # kept alive at 10 Hz


def test_px4_streams_the_hover_point_before_offboard_flies_it_and_gives_posctl_back(tmp_path: Path) -> None:
    modes: list[str] = []

    async def watch(fake: FakeAutopilot, events: list[str]) -> None:
        async with asyncio.timeout(60.0):
            while not any("hover point commanded again" in e for e in events):
                if not modes or modes[-1] != fake.mode:
                    modes.append(fake.mode)
                await asyncio.sleep(0.01)

    report, fake, events = fly(tmp_path, watch, serve={"profile": BASE, "mode": "POSCTL", "speed": 2.0},
                               **SHORT)
    assert report.aborted is None, events
    assert modes[:2] == ["POSCTL", "OFFBOARD"] and fake.mode == "POSCTL"
    assert any("POSCTL → OFFBOARD" in e for e in events) and any("OFFBOARD → POSCTL" in e for e in events)
    assert 9.0 <= report.duration_s < 9.5 and report.params_count == len(fake.params)
    # the stream ran before the switch (PX4 refuses OFFBOARD without one) and never paused 0.5 s
    switch = next(t for t, c in fake.commands if c.command == 176 and c.params[1] == 6)
    stream = [t for t, _ in fake.position_targets]
    assert switch - stream[0] >= 0.9
    assert max(b - a for a, b in itertools.pairwise(stream)) < 0.3
    assert not any("TEMPORARILY" in r for r in events)


# -- aborts --------------------------------------------------------------------------------------


def test_a_mode_change_by_someone_else_aborts_and_nothing_more_is_sent(tmp_path: Path) -> None:
    changed: list[float] = []

    async def pilot(fake: FakeAutopilot, events: list[str]) -> None:
        await until(events, "half-period")
        await asyncio.sleep(0.3)
        fake.mode = "BRAKE"  # the pilot's switch, as the next heartbeat shows it
        changed.append(asyncio.get_running_loop().time())

    report, fake, events = fly(tmp_path, pilot, serve={"speed": 2.0})
    assert report.aborted is not None and "BRAKE" in report.aborted, events
    assert fake.mode == "BRAKE"  # not taken back
    late = [sp for t, sp in fake.position_targets if t > changed[0] + 1.1]  # a heartbeat's time later
    assert late == []
    assert not [c for t, c in fake.commands if t > changed[0]]  # no DO_SET_MODE to fight the pilot
    assert report.segments and report.segments[-1].t_end_ms <= report.ended_ms
    assert report.ended_ms - report.started_ms < 10_000
    records = intact(report.path)
    assert any(isinstance(r.received.message, ParamValue) for r in records)
    assert json.loads(report.segments_path.read_text())["aborted"] == report.aborted  # type: ignore[union-attr]


def test_px4_a_pilot_taking_posctl_back_stops_the_setpoint_stream(tmp_path: Path) -> None:
    changed: list[float] = []

    async def pilot(fake: FakeAutopilot, events: list[str]) -> None:
        await until(events, "half-period")
        fake.mode = "POSCTL"
        changed.append(asyncio.get_running_loop().time())

    report, fake, events = fly(tmp_path, pilot, serve={"profile": BASE, "mode": "POSCTL", "speed": 2.0})
    assert report.aborted is not None and "POSCTL" in report.aborted, events
    assert fake.mode == "POSCTL"
    assert not [sp for t, sp in fake.position_targets if t > changed[0] + 0.6]  # a heartbeat at 2x later
    assert not [c for t, c in fake.commands if t > changed[0]]


def test_a_cut_link_aborts_and_the_hover_point_and_the_mode_are_restored_when_it_comes_back(
        tmp_path: Path) -> None:
    async def cut(fake: FakeAutopilot, events: list[str]) -> None:
        await until(events, "half-period")
        fake.cut_link(1.5)

    report, fake, events = fly(tmp_path, cut, serve={"speed": 1.0}, **SHORT)
    assert report.aborted is not None and "stale" in report.aborted, events
    assert fake.mode == "LOITER", events  # restored once the link was back
    x, y, z, yaw = report.hover
    last = fake.position_targets[-1][1]
    assert (last.x, last.y, last.z, last.yaw) == pytest.approx((x, y, z, yaw), abs=1e-5)
    assert intact(report.path)


def test_a_disarm_aborts(tmp_path: Path) -> None:
    async def disarm(fake: FakeAutopilot, events: list[str]) -> None:
        await until(events, "half-period")
        fake.armed = False

    report, fake, _ = fly(tmp_path, disarm, serve={"speed": 2.0}, **SHORT)
    assert report.aborted == "disarmed"
    assert fake.mode == "GUIDED"  # nothing sent to a disarmed vehicle


# -- refusals ------------------------------------------------------------------------------------


@pytest.mark.parametrize(("serve", "options", "needle", "mode"), [
    ({"profile": BASE, "mode": "ALTCTL"}, {}, "mode ALTCTL: expected one of POSCTL, AUTO.LOITER", "ALTCTL"),
    ({"mode": "ALT_HOLD"}, {}, "mode ALT_HOLD", "ALT_HOLD"),
    ({}, {"min_height_m": 5.0}, "below the minimum 5 m", "LOITER"),
])
def test_it_refuses_what_it_may_not_fly_and_sends_no_target(tmp_path: Path, serve: dict[str, Any],
                                                            options: dict[str, Any], needle: str,
                                                            mode: str) -> None:
    async def main() -> FakeAutopilot:
        async with serving(**serve) as (fake, connection):
            with pytest.raises(ExcitationRefused, match=needle):
                await fly_excitation(connection, tmp_path / "refused.tlog", **options)
            return fake

    fake = asyncio.run(main())
    assert not fake.position_targets
    assert fake.mode == mode
    assert read_tlog_messages(tmp_path / "refused.tlog")  # what was heard is kept
    assert not (tmp_path / "refused.tlog.segments.json").exists()



def test_a_wandering_gps_position_does_not_abort_but_a_vehicle_that_does_not_follow_does() -> None:
    """The limits are per direction: the excitation is vertical, a GPS position wanders sideways on
    its own (PX4 SITL's SIH quad: 0.79 m in 10 s at one set-point). 1.5 m sideways goes on; 0.6 m
    of height, or 2.5 m sideways, aborts and says which."""
    from companion.excite import _Flight

    def check(dx: float, dz: float) -> str | None:
        f = _Flight(None, [], ("altitude",), min_height_m=1.0, max_error_m=0.5,  # type: ignore[arg-type]
                    max_drift_m=2.0, stale_s=0.5, on_event=None)
        f.owned, f.target = True, (1.0, 2.0, -5.0)
        f._check_position(LocalPositionNed(1000, 1.0 + dx, 2.0, -5.0 + dz, 0.0, 0.0, 0.0))
        return f.abort

    assert check(1.5, 0.2) is None
    assert check(0.0, 0.6) == "height error 0.60 m beyond 0.5 m"
    assert check(2.5, 0.0) == "horizontal position error 2.50 m beyond 2 m"
