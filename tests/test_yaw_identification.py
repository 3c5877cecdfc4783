"""The base's yaw loop against the real QDrone flights (calibration.identify_yaw_loop).

A future edit of airframes/qdrone-base.yaml that contradicts the real flights fails here. The
flights lie beside the repository (shared/data/qdrone-real, as on CI); without them the tests
that need them are skipped.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.profile import load_profile
from companion.sim import simulate
from companion.sim.calibration import (
    FLIGHTS,
    YawIdentification,
    from_csv,
    from_sim,
    identify_yaw_loop,
    slowest_pole,
)

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "qdrone-real"
BASE = load_profile(Path(__file__).resolve().parent.parent / "airframes" / "qdrone-base.yaml")


@pytest.fixture(scope="module")
def real() -> YawIdentification:
    missing = [name for name, *_ in FLIGHTS if not (REAL / f"{name}.csv").is_file()]
    if missing:
        pytest.skip(f"the real QDrone flights are not at {REAL} (missing {', '.join(missing)})")
    flights = [from_csv(REAL / f"{name}.csv") for name, *_ in FLIGHTS]
    return identify_yaw_loop(flights, T_p=BASE.loops.yaw.T_p, tau=BASE.loops.yaw.tau)


def test_the_real_yaw_loop_output_is_a_pd_on_yaw_and_yaw_rate(real: YawIdentification) -> None:
    assert real.r2 > 0.95
    assert min(real.r2_flights) > 0.9
    assert all(abs(r) < 0.05 for r in real.yaw_ref)  # one fixed reference, near yaw 0
    assert len(real.decay_twists) >= 6


def test_the_shipped_yaw_gains_are_those_of_the_real_flights(real: YawIdentification) -> None:
    yaw = BASE.loops.yaw
    assert yaw.K_c == pytest.approx(real.K_c, rel=0.15)
    assert yaw.K_d == pytest.approx(real.K_d, rel=0.15)


def test_the_shipped_yaw_loop_snaps_back_after_a_twist_like_the_real_drone(real: YawIdentification) -> None:
    # the closed loop's slowest pole is the rate of the yaw's return after the let-go
    assert slowest_pole(BASE.loops.yaw) == pytest.approx(real.decay, rel=0.15)


def test_the_identification_recovers_a_known_yaw_loop_from_simulated_flights() -> None:
    flights = [from_sim(simulate(BASE, "syt", seed, duration_s=30.0, count=5), BASE) for seed in (1, 2)]
    sim = identify_yaw_loop(flights, T_p=BASE.loops.yaw.T_p, tau=BASE.loops.yaw.tau)
    yaw = BASE.loops.yaw
    assert sim.K_c == pytest.approx(yaw.K_c, rel=0.05)
    assert sim.K_d == pytest.approx(yaw.K_d, rel=0.05)
    assert sim.decay == pytest.approx(slowest_pole(yaw), rel=0.05)
