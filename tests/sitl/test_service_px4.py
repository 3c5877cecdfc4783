"""The service against a real PX4: ``companion run`` on PX4 SITL's onboard link (its SIH
quadrotor, 1 kg), the test's harness as the GCS on PX4's GCS link, the base profile (a 1 kg PX4
quad: no PX4 SITL profile has been identified yet) and the shipped SDP model. PX4 answers the
commands, runs its gripper (payload_deliverer) and flies its own physics.

One PX4 per module, taken off to its AUTO.LOITER hover at 5 m once. Skipped with one line
where no PX4 SITL is found.

No pull is asserted here: SIH's hover drifts ±0.4 m in altitude over tens of seconds (its
GPS and barometer noise through EKF2; hover declared 34 s after take-off in one recording),
and with the base profile (no PX4 SITL profile has been identified) the shipped SDP, in four
runs of ``bench/service_sitl.py --autopilot px4``, found all 13 pulls that came after the
first, but missed the first pull after take-off three times, and once released on the drift
3.3 s before it (and fired again 16 s after one). A test of it would be a coin toss; the
bench measures it (docs/service.md).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from companion_run import ROOT, CompanionRun

from companion.sim.px4 import Px4Sitl, find_launcher

BASE = ROOT / "airframes" / "qdrone-base.yaml"
_CMD_DO_GRIPPER = 211


@pytest.fixture(scope="module")
def px4(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Px4Sitl]:
    launcher, reason = find_launcher()
    if launcher is None:
        pytest.skip(reason)
    with Px4Sitl(launcher, tmp_path_factory.mktemp("px4")) as p:
        p.hover()
        yield p


@pytest.fixture
def service(px4: Px4Sitl, tmp_path: Path) -> Iterator[CompanionRun]:
    assert px4.command_long(_CMD_DO_GRIPPER, 1, 1) == 0, "the GCS could not grab the payload"
    with CompanionRun(px4.companion_connection, tmp_path / "service", airframe=BASE) as run:
        run.wait_state("ready", timeout_s=60.0)
        yield run


def test_ready_in_auto_loiter_on_what_px4_delivers(px4: Px4Sitl, service: CompanionRun) -> None:
    """PX4 sends ATTITUDE at about 220 Hz whatever is asked (250 here): under half the ask
    would have been fine, under the ask is not slow; the service is ready in AUTO.LOITER and
    ``companion health`` shows asked, delivered and needed."""
    st = service.status()
    assert st["mode"] == "AUTO.LOITER" and st["flavour"] == "px4"
    service.wait(lambda: service.status().get("healthy"), 10.0, "a healthy status")
    streams = service.status()["streams"]
    for name in ("ATTITUDE", "LOCAL_POSITION_NED", "HIGHRES_IMU"):
        s = streams[name]
        assert s["rate_hz"] >= s["needed_hz"] > 0, (name, s)
    code, out = service.health()
    assert code == 0 and "ATTITUDE: asked 250 Hz" in out, out
    px4.sleep_sim(10.0)
    # no flapping on the rates (a detection in SIH's drifting hover is another matter: the module doc)
    slow = [e for e in service.events("state") if "telemetry" in str(e["detail"].get("why"))]
    assert slow == [], slow


def test_landing_releases_nothing(px4: Px4Sitl, service: CompanionRun) -> None:
    """NAV_LAND: PX4 lands and disarms itself; the service follows it to on_ground and sends
    no release."""
    px4.land()
    service.wait_state("on_ground", timeout_s=30.0)
    assert service.events("released") == []
    assert not [e for e in service.events("command") if e["detail"].get("command") == _CMD_DO_GRIPPER]
