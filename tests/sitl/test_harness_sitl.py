"""The SITL harness against the real ArduCopter: hover, a person's pull, the tlog, two instances.

One pair per module, a + quad and a hexa booted side by side on the two lowest free instances
(each boot and take-off is most of a minute of CI; the tests here only read or move their own
vehicle)."""

from __future__ import annotations

import itertools
import math
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pytest
from conftest import MAX_INSTANCES
from pymavlink.dialects.v20 import ardupilotmega

from companion.messages import Attitude, HighresImu, LocalPositionNed, ServoOutputRaw
from companion.sim.ardupilot import ArduCopterSitl, find_launcher
from companion.tlog import read_tlog_messages

pytestmark = pytest.mark.sitl

HOVER_M = 5.0
HEXA_M = 3.0


@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ArduCopterSitl, ArduCopterSitl, float]]:
    """A + quad hovering at :data:`HOVER_M` and a hexa at :data:`HEXA_M`, booted at once on the
    two lowest free instances; with the quad's boot-to-hover wall time."""
    launcher, reason = find_launcher()
    if launcher is None:
        pytest.skip(reason)
    free = [n for n in range(MAX_INSTANCES) if ArduCopterSitl.ports_free(n)][:2]
    if len(free) < 2:
        pytest.fail(f"no two free SITL instances among 0..{MAX_INSTANCES - 1}")
    folder = tmp_path_factory.mktemp("sitl-harness")
    quad = ArduCopterSitl(launcher, folder / "quad", frame="+", instance=free[0])
    hexa = ArduCopterSitl(launcher, folder / "hexa", frame="hexa", instance=free[1])
    try:
        quad.start()
        hexa.start()  # both boot at once
        hover_s = quad.hover(HOVER_M)
        hexa.hover(HEXA_M)
        yield quad, hexa, hover_s
    finally:
        hexa.close()
        quad.close()


def raised_cosine(peak: float, duration_s: float) -> Callable[[float], float]:
    """A pull that grows and fades smoothly: ``peak (1 - cos(2π t / T)) / 2`` on [0, T]."""

    def profile(t: float) -> float:
        if not 0.0 <= t <= duration_s:
            return 0.0
        return peak * 0.5 * (1.0 - math.cos(2.0 * math.pi * t / duration_s))

    return profile


def test_shove_dips_the_hover_and_it_recovers(pair: tuple[ArduCopterSitl, ArduCopterSitl, float],
                                              tmp_path: Path) -> None:
    quad, _, hover_s = pair
    print(f"boot to hover at {HOVER_M} m: {hover_s:.1f} s wall, autopilot at {quad.time_boot_ms} ms")
    assert quad.height == pytest.approx(HOVER_M, abs=0.1)

    tlog = tmp_path / "shove.tlog"
    quad.start_recording(tlog)
    quad.sleep_sim(2.0)
    # 3 m/s² at the peak, body z down: a person pulling the vehicle down for 1.5 s
    truth = quad.shove(raised_cosine(3.0, 1.5), 1.5, axis="Z")
    quad.sleep_sim(6.0)
    records = quad.stop_recording()
    assert records > 1000

    t_start, t_end = truth[0][0], truth[-1][0]
    assert t_end - t_start == 1500
    assert truth[-1][1] == 0.0
    assert max(v for _, v in truth) == pytest.approx(3.0, abs=0.05)
    steps = [b - a for (a, _), (b, _) in itertools.pairwise(truth)]
    assert 20 <= len(truth) <= 35 and max(steps) <= 150, steps  # a value every 50 ms of autopilot time

    read = read_tlog_messages(tlog)
    messages = [r.received.message for r in read if r.received.system_id == 1]
    kinds = {type(m) for m in messages}
    assert {Attitude, LocalPositionNed, HighresImu, ServoOutputRaw} <= kinds, kinds

    positions = [m for m in messages if isinstance(m, LocalPositionNed)]
    before = [p.z for p in positions if t_start - 1500 <= p.time_boot_ms < t_start]
    during = [p.z for p in positions if t_start <= p.time_boot_ms <= t_start + 4000]
    last = [p.z for p in positions if p.time_boot_ms >= positions[-1].time_boot_ms - 1000]
    assert before and during and last
    z_hover = sum(before) / len(before)
    dip = max(during) - z_hover  # NED: z grows downwards
    back = sum(last) / len(last) - z_hover
    rates = _rates(messages)
    print(f"hover z {z_hover:.3f} m, dip {dip * 100:.1f} cm, back to {back * 100:+.1f} cm; rates {rates}")
    assert 0.05 <= dip <= 0.40
    assert abs(back) <= 0.05


def _rates(messages: Sequence[object]) -> dict[str, float]:
    """Messages per second of autopilot time in a recording, by type."""
    out: dict[str, float] = {}
    for cls in (Attitude, LocalPositionNed, HighresImu, ServoOutputRaw):
        times = [_time_ms(m) for m in messages if isinstance(m, cls)]
        if len(times) > 1:
            out[cls.__name__] = round((len(times) - 1) / ((times[-1] - times[0]) / 1000.0), 1)
    return out


def _time_ms(m: object) -> float:
    """A message's autopilot time in ms (time_boot_ms, or time_usec since boot)."""
    t = getattr(m, "time_boot_ms", None)
    return float(t) if t is not None else float(getattr(m, "time_usec", 0)) / 1000.0


def test_two_instances_side_by_side(pair: tuple[ArduCopterSitl, ArduCopterSitl, float]) -> None:
    quad, hexa, _ = pair
    assert hexa.instance != quad.instance
    assert hexa.gcs_port - quad.gcs_port == 10 * (hexa.instance - quad.instance)
    assert hexa.companion_connection != quad.companion_connection
    assert quad.height == pytest.approx(HOVER_M, abs=0.1) and hexa.height == pytest.approx(HEXA_M, abs=0.1)
    assert quad.latest("HEARTBEAT").type == ardupilotmega.MAV_TYPE_QUADROTOR
    assert hexa.latest("HEARTBEAT").type == ardupilotmega.MAV_TYPE_HEXAROTOR
    assert quad.fetch_params()["FRAME_CLASS"] == 1
    assert hexa.fetch_params()["FRAME_CLASS"] == 2

    # each flies its own physics: the hexa climbs and turns, the quad stays where it was
    hexa.goto_z(4.0)
    hexa.set_yaw(90.0)
    hexa.sleep_sim(1.0)
    assert hexa.height == pytest.approx(4.0, abs=0.1)
    assert math.degrees(hexa.latest("ATTITUDE").yaw) == pytest.approx(90.0, abs=3.0)
    assert quad.height == pytest.approx(HOVER_M, abs=0.1)
    servos = hexa.latest("SERVO_OUTPUT_RAW")
    assert all(getattr(servos, f"servo{i}_raw") > 1200 for i in range(1, 7))  # six motors turn

    # the companion's port of the hexa is the hexa's
    assert _heartbeat_type(hexa.companion_connection) == ardupilotmega.MAV_TYPE_HEXAROTOR


def _heartbeat_type(connection: str, timeout_s: float = 10.0) -> int | None:
    """The vehicle type in the first autopilot HEARTBEAT at ``tcp:host:port``, None if none came."""
    _, host, port = connection.split(":")
    parser = ardupilotmega.MAVLink(None)
    parser.robust_parsing = True
    deadline = time.monotonic() + timeout_s
    with socket.create_connection((host, int(port)), timeout=timeout_s) as sock:
        while time.monotonic() < deadline:
            sock.settimeout(max(deadline - time.monotonic(), 0.01))
            try:
                data = sock.recv(65536)
            except TimeoutError:
                break
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    return int(m.type)
    return None
