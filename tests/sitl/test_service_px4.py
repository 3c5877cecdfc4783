"""The service against a real PX4: ``companion run`` on PX4 SITL's onboard link (its SIH
quadrotor, 1 kg), the test's harness as the GCS on PX4's GCS link, the base profile with a GPS
quad's hover speed limit (:func:`px4_run.sih_airframe`) and the shipped SDP model. PX4 answers the
commands, runs its gripper (payload_deliverer) and flies its own physics.

One PX4 per module, taken off to its AUTO.LOITER hover at 5 m once (the last test lands it).
Skipped with one line where no PX4 SITL is found.

A pull is asserted only where it does not matter which pull the service acts on. SIH's hover
drifts ±0.4 m in altitude over tens of seconds (its GPS and barometer noise through EKF2), and
with the base profile (no PX4 SITL profile has been identified: docs/identify.md) the shipped
SDP, in four runs of ``bench/service_sitl.py --autopilot px4``, found all 13 pulls that came
after the first, but missed the first pull after take-off three times, and once released on the
drift 3.3 s before it. So the person pulls again, up to :data:`px4_run.PULLS` times, until the service
releases; pull start → release is measured by the bench (docs/service.md), not asserted here.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from companion_run import CompanionRun
from px4_run import READY_S, hovering_px4, pull_until, sih_airframe

from companion.sim.px4 import Px4Sitl

_CMD_DO_GRIPPER = 211
_CMD_NAV_LAND = 21
HOLD_S = 3.0  # the base profile's hold.time_s


@pytest.fixture(scope="module")
def px4(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Px4Sitl]:
    yield from hovering_px4(tmp_path_factory, "px4")


@pytest.fixture
def service(px4: Px4Sitl, tmp_path: Path) -> Iterator[CompanionRun]:
    """PX4 in its AUTO.LOITER hover, the payload grabbed; a fresh service, ready."""
    assert px4.command_long(_CMD_DO_GRIPPER, 1, 1) == 0, "the GCS could not grab the payload"
    with CompanionRun(px4.companion_connection, tmp_path / "service", airframe=sih_airframe(tmp_path)) as run:
        run.wait_state("ready", timeout_s=READY_S)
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


def test_a_reposition_hold_is_accepted_and_the_pull_released(px4: Px4Sitl, tmp_path: Path) -> None:
    """A profile whose hold is ``reposition``: on a pull the service sends DO_REPOSITION (the
    change-mode flag, no position: where the vehicle is), PX4 accepts it and holds in
    AUTO.LOITER, the gripper releases on its final ACCEPTED; after the hold the mode is the one
    before, so nothing is sent back and nothing is said changed."""
    assert px4.command_long(_CMD_DO_GRIPPER, 1, 1) == 0, "the GCS could not grab the payload"
    with CompanionRun(px4.companion_connection, tmp_path / "service",
                      airframe=sih_airframe(tmp_path, hold="reposition")) as run:
        run.wait_state("ready", timeout_s=READY_S)
        pull_until(px4, lambda: run.events("released"), after_s=1.0,
                   ready=lambda: run.wait_state("ready", timeout_s=READY_S))
        run.wait_event("released", 10.0)
        acks = {str(e["detail"]["what"]): e["detail"]["result"] for e in run.events("ack")}
        assert acks.get("hold (DO_REPOSITION)") == "accepted", acks
        assert acks.get("release (DO_GRIPPER)") == "accepted", acks
        assert px4.mode == "AUTO.LOITER"
        px4.sleep_sim(HOLD_S + 1.0)
        run.wait_state("released", timeout_s=5.0)
        said = [str(e["detail"].get("what")) for e in run.events("command")]
        assert not [w for w in said if "give control back" in w or "changed by someone else" in w], said
        assert px4.mode == "AUTO.LOITER"


def test_the_gcs_landing_the_vehicle_during_the_hold_wins(px4: Px4Sitl, service: CompanionRun) -> None:
    """A pull is released (DO_GRIPPER ACCEPTED after PX4's gripper time) and held in
    AUTO.LOITER; during the hold the ground station lands the vehicle. The service does not take
    AUTO.LOITER back from it, and says so. The person pulls again, up to four times, until the
    service releases (SIH's drift: the module doc); whichever pull it released on, the hold and
    the landing are the same."""
    px4.sleep_sim(5.0)
    # the person pulls in a thread of their own, so the ground station lands at once on the
    # release, inside the 3 s hold (on the wall clock), however slow PX4's lockstep runs
    person = threading.Thread(target=pull_until, args=(px4, lambda: service.events("released"), 1.0,
                                                       lambda: service.wait_state("ready", READY_S)),
                              daemon=True)
    person.start()
    service.wait_event("released", 120.0)
    assert px4.command_long(_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
    said = service.wait_event("command", HOLD_S + 10.0,
                              lambda e: "changed by someone else" in str(e["detail"].get("what")))
    assert "AUTO.LAND" in said["detail"]["what"] and "AUTO.LOITER not restored" in said["detail"]["what"]
    assert px4.mode == "AUTO.LAND"
    acks = [str(e["detail"].get("what")) for e in service.events("ack")]
    assert not [a for a in acks if "give control back" in a], acks
    px4.wait(lambda: not px4.armed, 60.0, "landed and disarmed")  # the landing went on to the end
    assert px4.mode == "AUTO.LAND" or not [e for e in service.events("command")
                                            if "give control back" in str(e["detail"].get("what"))]
    person.join(60.0)
