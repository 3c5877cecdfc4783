"""The service against a PX4 with no gripper configured (``PD_GRIPPER_TYPE -1`` from boot: PX4's
payload_deliverer has no gripper and answers ``MAV_CMD_DO_GRIPPER`` FAILED at once, measured
here). A pull is detected and held; the release is refused: the service says so as a critical
error, reports the payload still held and is ready again; it never says released.

Its own PX4 (the gripper is chosen at boot), after ``test_service_px4.py``'s: PX4's GCS link
has one port for every instance. On SIH's drifting hover the detection is not certain on a
first pull (``test_service_px4.py``'s module doc): the person pulls again, up to four times,
until the service acts. Any release it tries must be refused the same way, so what is asserted
does not depend on which pull it acted on.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from companion_run import CompanionRun, Event
from px4_run import READY_S, hovering_px4, pull_until, sih_airframe

from companion.sim.px4 import Px4Sitl

_CMD_DO_GRIPPER = 211


@pytest.fixture(scope="module")
def px4(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Px4Sitl]:
    yield from hovering_px4(tmp_path_factory, "px4-no-gripper", {"PD_GRIPPER_TYPE": -1})


def test_a_px4_without_a_gripper_refuses_the_release_and_the_payload_is_reported_held(
        px4: Px4Sitl, tmp_path: Path) -> None:
    air = sih_airframe(tmp_path)
    with CompanionRun(px4.companion_connection, tmp_path / "service", airframe=air) as service:
        service.wait_state("ready", timeout_s=READY_S)
        px4.sleep_sim(5.0)  # SIH's hover settles a little more after take-off
        def refused(e: Event) -> bool:
            return bool(e["detail"].get("what") == "release failed")

        pull_until(px4, lambda: [e for e in service.events("error") if refused(e)], after_s=2.0,
                   ready=lambda: service.wait_state("ready", timeout_s=READY_S))
        err = service.wait_event("error", 10.0, refused)
        assert err["severity"] == "critical" and err["detail"]["result"] != "accepted", err
        service.wait(lambda: "release failed: payload held" in str(
            [e["detail"].get("why") for e in service.events("state")]), 10.0, "the payload reported held")
        sent = [e for e in service.events("command") if e["detail"].get("command") == _CMD_DO_GRIPPER]
        assert sent, "no release was tried"
        assert service.events("released") == []
        service.wait_state("ready", timeout_s=30.0)


def test_landing_releases_nothing(px4: Px4Sitl, tmp_path: Path) -> None:
    """NAV_LAND: PX4 lands and disarms itself; the service follows it to on_ground and sends
    no release. (Here, after the refusal, rather than beside the hold test: each lands the
    vehicle, and a PX4 taken off again after landing went on landing.)"""
    px4.command_long(_CMD_DO_GRIPPER, 1, 1)  # no gripper: refused, as the payload stays
    air = sih_airframe(tmp_path)
    with CompanionRun(px4.companion_connection, tmp_path / "service", airframe=air) as service:
        service.wait_state("ready", timeout_s=READY_S)
        px4.land()
        service.wait_state("on_ground", timeout_s=30.0)
        assert service.events("released") == []
        assert not [e for e in service.events("command") if e["detail"].get("command") == _CMD_DO_GRIPPER]
