"""The force observer: newtons from e_z through the loop, checked at s = 0, at high frequency and
against the force a simulation applied."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.observer import ForceObserver, SustainedForce
from companion.profile import load_profile
from companion.sim.scenarios import simulate

ROOT = Path(__file__).resolve().parent.parent
BASE = load_profile(ROOT / "airframes" / "qdrone-base.yaml")


def test_at_s_0_it_is_the_loops_static_stiffness_and_it_rolls_off_above() -> None:
    obs = ForceObserver.for_profile(BASE)
    loop = BASE.loops.altitude
    assert np.isclose(obs.static_n_per_m, loop.K_eq * BASE.mass_kg * loop.K_c)  # 10.6 N/m
    assert np.isclose(abs(obs.response(0.0)), obs.static_n_per_m, rtol=1e-6)
    # at 200 Hz the improper m s² part would be 1.6 MN/m; the roll-off keeps it below 5 % of that
    assert abs(obs.response(200.0)) < 0.05 * abs(np.polyval([BASE.mass_kg, 0, 0], 2j * np.pi * 200.0))
    # a held error: the static force, from the first sample on (the filter starts at rest there)
    f = obs.run(np.full(3000, 0.1))
    assert np.allclose(f, 0.1 * obs.static_n_per_m, rtol=1e-4)


def test_it_gives_back_the_force_a_person_applied_on_the_base() -> None:
    push = lambda t: -2.0 * np.clip((t - 2.0) / 0.3, 0, 1) * np.clip((4.0 - t) / 0.3, 0, 1)  # noqa: E731
    r = simulate(BASE, "hover", 1, duration_s=8.0, ambient_air=False, force_z=push)
    f = ForceObserver.for_profile(BASE).run(r.truth.e_z)
    t = np.arange(len(f)) / 1000.0
    plateau = (t > 2.8) & (t < 3.65)
    assert np.allclose(f[plateau], 2.0, atol=0.1)  # 2 N down, in newtons
    assert np.abs(f[t > 5.5]).max() < 0.1


def test_a_knock_is_a_spike_and_a_pull_a_plateau() -> None:
    obs = ForceObserver.for_profile(BASE)
    knock = simulate(BASE, "knock", 3, duration_s=10.0, ambient_air=False)
    pull = simulate(BASE, "sdp", 3, duration_s=10.0, ambient_air=False)
    t = np.arange(10000) * 1000.0
    rule = SustainedForce(force_n=1.0, hold_s=0.3)
    assert rule.run(t, obs.run(knock.truth.e_z)) == []
    rule.reset()
    obs.reset()
    assert len(rule.run(t, obs.run(pull.truth.e_z))) == 1


def test_gaps_restart_the_observer_and_end_a_sustained_run() -> None:
    obs = ForceObserver.for_profile(BASE)
    e = np.full(2000, 0.2)
    e[1000:1010] = np.nan
    f = obs.run(e)
    assert np.isnan(f[1000:1010]).all() and np.allclose(f[1010:], 0.2 * obs.static_n_per_m, rtol=1e-4)
    rule = SustainedForce(force_n=1.0, hold_s=0.5)
    t = np.arange(2000) * 1000.0
    fired = rule.run(t, f)
    assert fired == [500_000.0, 1_510_000.0]  # the gap ends the first run; the second holds again
