"""The service against a real PX4: ``companion run`` on PX4 SITL's onboard link (its SIH
quadrotor, 1 kg), the test's harness as the GCS on PX4's GCS link, the base profile (a 1 kg PX4
quad: no PX4 SITL profile has been identified yet) and the shipped SDP model. PX4 answers the
commands, runs its gripper (payload_deliverer) and flies its own physics.

One PX4 per module, taken off to its AUTO.LOITER hover at 5 m once. The person is SIH's mass
raised by 0.4 kg in three steps 0.3 s apart, held, and let down (about 4 N: see
:meth:`companion.sim.px4.Px4Sitl.pull`). Skipped with one line where no PX4 SITL is found.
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
    states = service.states()
    assert states[-1] == "ready" and states.count("ready") == 1, states  # no flapping


def test_a_pull_is_detected_held_and_the_gripper_opened(px4: Px4Sitl, service: CompanionRun) -> None:
    """A pull in AUTO.LOITER: detected, the hold is the loiter it is already in, DO_GRIPPER is
    answered IN_PROGRESS and then ACCEPTED (PX4's gripper takes PD_GRIPPER_TO, 1 s, to say
    so), and the service says released; PX4 says nothing of its own about it."""
    truth = px4.pull(0.4)
    start_ms = truth[0][0]
    rel = service.wait_event("released", 15.0)
    det = next(e for e in service.events("detection") if e["detail"].get("acted"))
    detected_ms = det["time_boot_ms"] - start_ms
    assert detected_ms <= 1200, f"pull start → detection {detected_ms} ms"
    took = rel["time_boot_ms"] - det["time_boot_ms"]
    assert 900 <= took <= 2500, f"detection → gripper ACCEPTED {took} ms (PD_GRIPPER_TO is 1 s)"
    cmds = [e["detail"].get("what") for e in service.events("command")]
    assert "hold: already in AUTO.LOITER" in cmds, cmds
    acks = {e["detail"]["what"]: e["detail"] for e in service.events("ack")}
    assert acks["release (DO_GRIPPER)"]["result"] == "accepted", acks
    assert px4.mode == "AUTO.LOITER"


def test_landing_releases_nothing(px4: Px4Sitl, service: CompanionRun) -> None:
    """NAV_LAND: PX4 lands and disarms itself; the service follows it to on_ground and sends
    no release."""
    px4.land()
    service.wait_state("on_ground", timeout_s=30.0)
    assert service.events("released") == []
    assert not [e for e in service.events("command") if e["detail"].get("command") == _CMD_DO_GRIPPER]
