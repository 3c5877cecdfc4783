"""The excitation flight (companion.excite) against a real ArduCopter SITL: the + quad hovering at
5 m in GUIDED (the harness is the GCS on SERIAL0), fly_excitation over SERIAL1 as the companion.

One SITL per module, booted to the hover once (~50 s); each test starts in GUIDED at the hover
point and flies at 1x."""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import hovering_quad

from companion.excite import ExcitationReport, fly_excitation
from companion.messages import Attitude, Heartbeat, LocalPositionNed, ParamValue, SetPositionTargetLocalNed
from companion.sim.ardupilot import COPTER_MODES, ArduCopterSitl
from companion.tlog import TlogRecord, read_tlog

OURS = 191  # the companion's component id
HEIGHT_M = 5.0


@pytest.fixture(scope="module")
def quad(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ArduCopterSitl]:
    yield from hovering_quad(tmp_path_factory, "sitl-excite", HEIGHT_M)


@pytest.fixture
def sitl(quad: ArduCopterSitl) -> ArduCopterSitl:
    """The quad in GUIDED at its hover point (a test before may have left it in BRAKE)."""
    if quad.mode != COPTER_MODES["GUIDED"]:
        quad.set_mode("GUIDED")
    quad.goto_z(HEIGHT_M, timeout_s=60.0)
    quad.sleep_sim(2.0)
    return quad


def _records(path: Path) -> list[TlogRecord]:
    reader = read_tlog(path)
    records = list(reader)
    assert reader.stats.corrupt == 0 and reader.stats.truncated == 0, reader.stats
    return records


def _response(records: list[TlogRecord], report: ExcitationReport, axis: str, t0: int,
              t1: int) -> list[float]:
    """The vehicle's offset from the hover point over [t0, t1) ms: metres up, or degrees of yaw."""
    _, _, z, yaw = report.hover
    out = []
    for r in records:
        m = r.received.message
        if r.received.component_id == OURS:
            continue
        if axis == "altitude" and isinstance(m, LocalPositionNed) and t0 <= m.time_boot_ms < t1:
            out.append(z - m.z)
        elif axis == "yaw" and isinstance(m, Attitude) and t0 <= m.time_boot_ms < t1:
            out.append(math.degrees(math.remainder(m.yaw - yaw, 2 * math.pi)))
    return out


def test_the_excitation_flies_on_arducopter_and_hands_guided_back(sitl: ArduCopterSitl,
                                                                   tmp_path: Path) -> None:
    events: list[str] = []
    t_wall = time.monotonic()
    report = asyncio.run(fly_excitation(sitl.companion_connection, tmp_path / "excite.tlog",
                                        on_event=events.append))
    wall_s = time.monotonic() - t_wall
    assert report.aborted is None, (events, sitl.statustexts[-5:])
    assert sitl.mode == COPTER_MODES["GUIDED"] and sitl.armed
    assert abs(report.duration_s - 67.0) < 0.1  # autopilot seconds
    assert wall_s < 67.0 + 15.0
    assert report.params_count > 1000  # ArduCopter has ~1350
    # the rates delivered during the excitation (asked: 250, 100, 250, 100, 50 Hz)
    assert report.rates_hz["ATTITUDE"] > 100 and report.rates_hz["LOCAL_POSITION_NED"] > 50
    assert report.rates_hz["HIGHRES_IMU"] > 100 and report.rates_hz["SERVO_OUTPUT_RAW"] > 50
    print(f"\nexcitation: {report.duration_s:.2f} autopilot s, {wall_s:.1f} wall s, "
          f"{report.params_count} parameters, rates {report.rates_hz}")

    records = _records(report.path)
    params = {r.received.message.param_id: r.received.message.param_value for r in records
              if isinstance(r.received.message, ParamValue)}
    assert {"PSC_POSZ_P", "ATC_ANG_YAW_P", "PSC_VELZ_P", "ATC_RAT_YAW_P", "MOT_THST_HOVER"} <= set(params)
    assert len(params) == report.params_count
    sent = [r.received.message for r in records if r.received.component_id == OURS]
    assert sum(isinstance(m, SetPositionTargetLocalNed) for m in sent) > 600  # 10 Hz and each change

    # the vehicle moved ±amplitude: by the end of each 2 s half-period it is within 3 cm / 2 deg
    for seg in report.segments:
        if seg.kind == "rest" or seg.t_end_ms - seg.t_start_ms < 1900:
            continue
        got = _response(records, report, seg.axis, seg.t_start_ms, seg.t_end_ms)
        tail = got[-max(1, len(got) // 10):]  # the last 10 % of the half-period
        tolerance = 0.03 if seg.axis == "altitude" else 2.0
        assert all(abs(v - seg.amplitude) < tolerance for v in tail), (seg, tail)
    # and is back at the hover point after each rest
    for seg in report.segments:
        if seg.kind == "rest" and seg.t_end_ms - seg.t_start_ms >= 2900:
            got = _response(records, report, seg.axis, seg.t_end_ms - 300, seg.t_end_ms)
            assert all(abs(v) < (0.03 if seg.axis == "altitude" else 1.5) for v in got), (seg, got)

    doc = json.loads((tmp_path / "excite.tlog.segments.json").read_text())
    assert doc["aborted"] is None and len(doc["segments"]) == len(report.segments) == 37
    assert {s["repetition"] for s in doc["segments"]} == {1, 2}


def test_a_gcs_switch_to_brake_aborts_and_no_target_follows(sitl: ArduCopterSitl,
                                                            tmp_path: Path) -> None:
    events: list[str] = []

    async def main() -> ExcitationReport:
        flight = asyncio.create_task(fly_excitation(sitl.companion_connection, tmp_path / "brake.tlog",
                                                    on_event=events.append))
        async with asyncio.timeout(60.0):
            while not any("half-period 1 s" in e for e in events):
                await asyncio.sleep(0.02)
        await asyncio.to_thread(sitl.set_mode, "BRAKE")  # the GCS, on SERIAL0
        return await asyncio.wait_for(flight, 30.0)

    report = asyncio.run(main())
    assert report.aborted is not None and "BRAKE" in report.aborted, events
    assert sitl.mode == COPTER_MODES["BRAKE"]  # the GCS keeps it
    assert sitl.armed and sitl.height is not None and sitl.height > 4.0

    records = _records(report.path)
    brake = next(i for i, r in enumerate(records) if isinstance(r.received.message, Heartbeat)
                 and r.received.component_id != OURS
                 and r.received.message.custom_mode == COPTER_MODES["BRAKE"])
    after = [r for r in records[brake:] if r.received.component_id == OURS
             and isinstance(r.received.message, SetPositionTargetLocalNed)]
    # at most the one whose send was under way when the BRAKE heartbeat was read (the tlog has
    # what was received as it was parsed, what was sent once the socket took it)
    assert len(after) <= 1, [r.received.message for r in after]
    assert any(isinstance(r.received.message, ParamValue) for r in records)
    doc = json.loads((tmp_path / "brake.tlog.segments.json").read_text())
    assert doc["aborted"] == report.aborted and doc["segments"][-1]["t_end_ms"] <= report.ended_ms
